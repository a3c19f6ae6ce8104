//! Step reports and run summaries — a contract: field names are stable once
//! published; tests and downstream scripts read them.

use serde::{Deserialize, Serialize};

/// Whether a step's LLM pass ran dense or with a pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PassMode {
    Dense,
    Sparse,
}

/// Wall times of one step's stages, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StepLatency {
    /// Preprocessing and vision encoder.
    pub vision: f64,
    /// The LLM pass.
    pub backbone: f64,
    /// The action expert (and un-normalization).
    pub expert: f64,
    /// Fusion, scoring and selection on the pruning stream (0 on non-trigger steps). In
    /// `interleaved` mode this overlaps the expert; in `sync` mode it adds to `total`.
    pub prune: f64,
    /// The whole step as the control loop sees it.
    pub total: f64,
}

/// Analytic FLOPs of one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StepFlops {
    pub vision: u64,
    pub llm: u64,
    pub expert: u64,
    /// The same step with a dense LLM pass.
    pub dense_total: u64,
}

/// One control step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    pub step: u64,
    /// `s_t`; `None` at step 0.
    pub similarity: Option<f64>,
    /// `Quantile(H_t, p)`; `None` while the window is empty or for methods without trigger.
    pub threshold: Option<f64>,
    /// Whether this step ran dense to recompute the pattern.
    pub triggered: bool,
    pub mode: PassMode,
    pub latency_ms: StepLatency,
    /// Total analytic FLOPs of the step (vision + LLM + expert).
    pub flops: u64,
    pub flops_detail: StepFlops,
    /// Mean over prunable blocks of kept groups / groups in the pass that ran (1 when dense).
    pub kept_fraction: f64,
    /// Which pattern update the pass used (0: none).
    pub pattern_generation: u64,
    /// The visual tokens a token reduction kept (absent: no reduction ran).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokens: Option<TokenReport>,
}

/// What a step's visual-token reduction kept.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TokenReport {
    /// `fastv`.
    pub method: String,
    /// The first layer that ran on the kept tokens.
    pub layer: usize,
    /// Visual tokens in the input.
    pub visual: usize,
    /// Visual tokens kept.
    pub kept: usize,
    pub kept_per_camera: Vec<usize>,
    /// Each camera's visual positions in the LLM input, `[start, end)`.
    pub cameras: Vec<[usize; 2]>,
    /// The kept visual tokens' positions in the LLM input, ascending.
    pub kept_positions: Vec<usize>,
}

/// Medians of a run's latencies, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SummaryLatency {
    /// Over dense steps (trigger steps for EAP, every step for `none`).
    pub dense_median: Option<f64>,
    /// Over sparse steps.
    pub sparse_median: Option<f64>,
    pub all_median: Option<f64>,
    /// `T_prune` over trigger steps.
    pub prune_median: Option<f64>,
    /// Over trigger steps: total − (vision + backbone + expert) — the pruning cost the
    /// control loop actually paid: ≈ `T_prune` in `sync` mode, δ in `interleaved` mode.
    pub trigger_overhead_median: Option<f64>,
}

/// Medians of a run's FLOPs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SummaryFlops {
    /// A dense step.
    pub dense: u64,
    /// Over sparse steps (`None` when no step ran sparse).
    pub sparse_median: Option<u64>,
    /// Over all steps.
    #[serde(default)]
    pub all_median: Option<u64>,
}

/// The visual tokens a run's token reduction kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SummaryTokens {
    pub method: String,
    /// Visual tokens in a step's input (median).
    pub visual_median: f64,
    /// Visual tokens kept (median).
    pub kept_median: f64,
}

/// A whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub steps: usize,
    pub triggers: usize,
    pub trigger_rate: f64,
    pub latency_ms: SummaryLatency,
    pub flops: SummaryFlops,
    /// Absent when no step ran a token reduction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokens: Option<SummaryTokens>,
}

impl RunSummary {
    pub fn from_steps(steps: &[StepReport]) -> Self {
        let triggers = steps.iter().filter(|s| s.triggered).count();
        let lat = |pred: &dyn Fn(&StepReport) -> bool, f: &dyn Fn(&StepReport) -> f64| {
            median_f64(steps.iter().filter(|s| pred(s)).map(f).collect())
        };
        let total = |s: &StepReport| s.latency_ms.total;
        let sparse_flops: Vec<u64> = steps
            .iter()
            .filter(|s| s.mode == PassMode::Sparse)
            .map(|s| s.flops)
            .collect();
        Self {
            steps: steps.len(),
            triggers,
            trigger_rate: if steps.is_empty() {
                0.0
            } else {
                triggers as f64 / steps.len() as f64
            },
            latency_ms: SummaryLatency {
                dense_median: lat(&|s| s.mode == PassMode::Dense, &total),
                sparse_median: lat(&|s| s.mode == PassMode::Sparse, &total),
                all_median: lat(&|_| true, &total),
                prune_median: lat(&|s| s.triggered, &|s| s.latency_ms.prune),
                trigger_overhead_median: lat(&|s| s.triggered, &|s| {
                    let l = &s.latency_ms;
                    (l.total - l.vision - l.backbone - l.expert).max(0.0)
                }),
            },
            flops: SummaryFlops {
                dense: median_u64(steps.iter().map(|s| s.flops_detail.dense_total).collect())
                    .unwrap_or(0),
                sparse_median: median_u64(sparse_flops),
                all_median: median_u64(steps.iter().map(|s| s.flops).collect()),
            },
            tokens: {
                let reduced: Vec<&TokenReport> =
                    steps.iter().filter_map(|s| s.tokens.as_ref()).collect();
                let med = |f: &dyn Fn(&TokenReport) -> usize| {
                    median_f64(reduced.iter().map(|t| f(t) as f64).collect())
                };
                reduced.first().map(|t| SummaryTokens {
                    method: t.method.clone(),
                    visual_median: med(&|t| t.visual).unwrap_or(0.0),
                    kept_median: med(&|t| t.kept).unwrap_or(0.0),
                })
            },
        }
    }
}

/// The median (mean of the two middle values for an even count); `None` when empty.
pub fn median_f64(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

fn median_u64(mut v: Vec<u64>) -> Option<u64> {
    if v.is_empty() {
        return None;
    }
    v.sort_unstable();
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(i: u64, triggered: bool, total: f64, flops: u64) -> StepReport {
        StepReport {
            step: i,
            similarity: None,
            threshold: None,
            triggered,
            mode: if triggered {
                PassMode::Dense
            } else {
                PassMode::Sparse
            },
            latency_ms: StepLatency {
                vision: 1.0,
                backbone: 2.0,
                expert: 3.0,
                prune: if triggered { 0.5 } else { 0.0 },
                total,
            },
            flops,
            flops_detail: StepFlops {
                dense_total: 100,
                ..Default::default()
            },
            kept_fraction: 1.0,
            pattern_generation: 0,
            tokens: None,
        }
    }

    #[test]
    fn summary_medians_by_mode() {
        let steps = [
            step(0, true, 6.5, 100),
            step(1, false, 4.0, 60),
            step(2, false, 5.0, 70),
            step(3, true, 6.1, 100),
            step(4, false, 4.5, 62),
        ];
        let s = RunSummary::from_steps(&steps);
        assert_eq!(s.steps, 5);
        assert_eq!(s.triggers, 2);
        assert!((s.trigger_rate - 0.4).abs() < 1e-12);
        assert_eq!(s.latency_ms.dense_median, Some(6.3));
        assert_eq!(s.latency_ms.sparse_median, Some(4.5));
        assert_eq!(s.latency_ms.all_median, Some(5.0));
        assert_eq!(s.latency_ms.prune_median, Some(0.5));
        let overhead = s.latency_ms.trigger_overhead_median.unwrap();
        assert!((overhead - 0.3).abs() < 1e-9, "{overhead}");
        assert_eq!(s.flops.dense, 100);
        assert_eq!(s.flops.sparse_median, Some(62));
        let json = serde_json::to_value(&s).unwrap();
        for key in ["steps", "triggers", "trigger_rate", "latency_ms", "flops"] {
            assert!(json.get(key).is_some(), "{key}");
        }
        assert!(json["latency_ms"].get("dense_median").is_some());
        assert!(json["flops"].get("sparse_median").is_some());
    }

    #[test]
    fn step_report_serializes_the_contract_fields() {
        let json = serde_json::to_value(step(3, false, 4.0, 60)).unwrap();
        for key in [
            "step",
            "similarity",
            "threshold",
            "triggered",
            "mode",
            "latency_ms",
            "flops",
            "kept_fraction",
        ] {
            assert!(json.get(key).is_some(), "{key}");
        }
        assert_eq!(json["mode"], "sparse");
        for key in ["vision", "backbone", "expert", "prune", "total"] {
            assert!(json["latency_ms"].get(key).is_some(), "{key}");
        }
    }

    #[test]
    fn empty_run_has_no_medians() {
        let s = RunSummary::from_steps(&[]);
        assert_eq!(s.trigger_rate, 0.0);
        assert_eq!(s.latency_ms.all_median, None);
    }
}
