//! Which visual tokens a token reduction kept: for every camera a map of its patch tokens
//! (rows, patch 0 at the bottom) over the steps (columns); a cell is filled where the
//! token was kept. Drawn with the pattern maps' panel, so both read the same way.

use super::patterns::{draw_panel, kept_map_height, KeptMap};
use super::{svg, WIDTH};
use crate::error::ReportError;
use ecovla_core::record::RunRecord;

/// One camera's patch count and, per reduced step, its kept patches (relative to the
/// camera's first position).
type CameraKept = (usize, Vec<Option<Vec<u32>>>);

/// Every camera's [`CameraKept`], with the steps that ran a reduction.
fn per_camera(run: &RunRecord) -> (Vec<u64>, Vec<CameraKept>) {
    let reduced: Vec<_> = run
        .steps
        .iter()
        .filter_map(|s| s.tokens.as_ref().map(|t| (s.step, t)))
        .collect();
    let steps = reduced.iter().map(|(s, _)| *s).collect();
    let Some((_, first)) = reduced.first() else {
        return (steps, Vec::new());
    };
    let cameras = first
        .cameras
        .iter()
        .enumerate()
        .map(|(c, &[start, end])| {
            let kept = reduced
                .iter()
                .map(|(_, t)| {
                    let range = t.cameras.get(c).copied().unwrap_or([start, end]);
                    Some(
                        t.kept_positions
                            .iter()
                            .filter(|&&p| (range[0]..range[1]).contains(&p))
                            .map(|&p| (p - range[0]) as u32)
                            .collect(),
                    )
                })
                .collect();
            (end - start, kept)
        })
        .collect();
    (steps, cameras)
}

/// `None` when no step ran a token reduction.
pub fn chart(run: &RunRecord) -> Result<Option<String>, ReportError> {
    let (steps, cameras) = per_camera(run);
    if cameras.is_empty() {
        return Ok(None);
    }
    let height: u32 = cameras.iter().map(|(n, _)| kept_map_height(*n)).sum();
    let method = run
        .steps
        .iter()
        .find_map(|s| s.tokens.as_ref())
        .map_or("", |t| t.method.as_str());
    let svg = svg("kept visual tokens", (WIDTH, height), |root| {
        let mut rest = root.clone();
        for (c, (size, kept)) in cameras.iter().enumerate() {
            let (panel, below) = rest.split_vertically(kept_map_height(*size));
            let last = kept.last().and_then(Option::as_ref).map_or(*size, Vec::len);
            let title = format!(
                "camera {c} · {method} ({size} patch tokens; {last} kept at the last step)"
            );
            let map = KeptMap {
                title: &title,
                rows: "patch",
                size: *size,
                kept,
            };
            draw_panel(&panel, &map, &steps)?;
            rest = below;
        }
        Ok(())
    })?;
    Ok(Some(svg))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ecovla_core::report::{RunSummary, StepReport, TokenReport};

    fn step(i: u64, tokens: Option<TokenReport>) -> StepReport {
        let mut s: StepReport = serde_json::from_value(serde_json::json!({
            "step": i, "similarity": null, "threshold": null, "triggered": false,
            "mode": "dense",
            "latency_ms": {"vision": 1.0, "backbone": 1.0, "expert": 1.0, "prune": 0.0, "total": 3.0},
            "flops": 1, "flops_detail": {"vision": 0, "llm": 1, "expert": 0, "dense_total": 2},
            "kept_fraction": 1.0, "pattern_generation": 0
        }))
        .unwrap();
        s.tokens = tokens;
        s
    }

    fn tokens(kept: Vec<usize>) -> TokenReport {
        TokenReport {
            method: "fastv".into(),
            layer: 2,
            visual: 8,
            kept: kept.len(),
            kept_per_camera: vec![],
            cameras: vec![[1, 5], [5, 9]],
            kept_positions: kept,
        }
    }

    fn run(steps: Vec<StepReport>) -> RunRecord {
        let summary = RunSummary::from_steps(&steps);
        serde_json::from_value(serde_json::json!({
            "adapter": "a", "method": "none", "orchestration": "interleaved", "threads": 1,
            "episode": "synthetic",
            "model": {"adapter": "a", "description": "", "dims": [], "prunable_blocks": 0,
                      "prunable_groups": 0},
            "steps": steps, "summary": summary
        }))
        .unwrap()
    }

    #[test]
    fn kept_positions_become_per_camera_patch_indices() {
        let r = run(vec![
            step(0, Some(tokens(vec![1, 4, 6, 7]))),
            step(1, Some(tokens(vec![2, 3, 5, 8]))),
        ]);
        let (steps, cams) = per_camera(&r);
        assert_eq!(steps, vec![0, 1]);
        assert_eq!(cams.len(), 2);
        assert_eq!(cams[0], (4, vec![Some(vec![0, 3]), Some(vec![1, 2])]));
        assert_eq!(cams[1], (4, vec![Some(vec![1, 2]), Some(vec![0, 3])]));
        assert!(chart(&r).unwrap().unwrap().contains("<svg"));
    }

    #[test]
    fn a_run_without_token_reduction_has_no_chart() {
        assert!(chart(&run(vec![step(0, None)])).unwrap().is_none());
    }
}
