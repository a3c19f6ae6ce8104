//! When EAP re-pruned: the trigger's similarity signal `s_t` (cosine of consecutive frames'
//! vision features) against its threshold `Quantile(H_t, p)`, a marker at every trigger
//! (dense) step, and the scene phases of a synthetic episode shaded behind.

use plotters::prelude::*;
use plotters::series::DashedLineSeries;

use super::{draw_legend, min_max, padded, step_label, svg, DrawResult, FONT, WIDTH};
use crate::error::ReportError;
use crate::palette::{self, tint};
use ecovla_core::record::{PhaseSpan, RunRecord};

/// A light background per scene kind, so the same kind looks the same wherever it recurs.
fn phase_colour(kind: &str) -> RGBColor {
    let c = match kind {
        "still" => palette::GREY,
        "slow_drift" => palette::SKY_BLUE,
        "fast_motion" => palette::ORANGE,
        "cut" => palette::REDDISH_PURPLE,
        "flicker" => palette::YELLOW,
        _ => palette::BLUISH_GREEN,
    };
    tint(c, 0.22)
}

/// Runs of consecutive steps that have a value: one polyline each, so a missing value
/// (step 0's similarity, an empty window's threshold) leaves a gap instead of a false line.
fn segments(values: impl Iterator<Item = Option<f64>>) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut open = false;
    for (t, v) in values.enumerate() {
        match v {
            Some(v) if v.is_finite() => {
                if !open {
                    out.push(Vec::new());
                    open = true;
                }
                out.last_mut().expect("pushed").push((t as f64, v));
            }
            _ => open = false,
        }
    }
    out
}

pub fn chart(run: &RunRecord) -> Result<String, ReportError> {
    svg("similarity", (WIDTH, 380), |root| draw(root, run))
}

fn draw(root: &super::Area, run: &RunRecord) -> DrawResult {
    let n = run.steps.len().max(1) as f64;
    let values = run
        .steps
        .iter()
        .flat_map(|s| s.similarity.into_iter().chain(s.threshold));
    let (lo, hi) = min_max(values).unwrap_or((0.0, 1.0));
    let y = padded(lo, hi, 0.08, 1e-4);
    let mut chart = ChartBuilder::on(root)
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(72)
        .build_cartesian_2d(-0.5..n - 0.5, y.clone())?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("control step")
        .x_label_formatter(&|x| step_label(*x))
        .y_desc("cosine similarity sₜ (unitless)")
        .axis_desc_style((FONT, 15))
        .label_style((FONT, 13))
        .y_label_formatter(&|v| format!("{v:.4}"))
        .draw()?;

    draw_phases(&mut chart, &run.episode_phases, y.clone())?;

    for (i, seg) in segments(run.steps.iter().map(|s| s.similarity))
        .into_iter()
        .enumerate()
    {
        let line = chart.draw_series(LineSeries::new(seg, palette::BLACK.stroke_width(2)))?;
        if i == 0 {
            line.label("similarity sₜ").legend(|(x, y)| {
                PathElement::new([(x, y), (x + 20, y)], palette::BLACK.stroke_width(2))
            });
        }
    }
    for (i, seg) in segments(run.steps.iter().map(|s| s.threshold))
        .into_iter()
        .enumerate()
    {
        let line = chart.draw_series(DashedLineSeries::new(
            seg,
            6,
            4,
            palette::ORANGE.stroke_width(2),
        ))?;
        if i == 0 {
            line.label("threshold Quantile(Hₜ, p)").legend(|(x, y)| {
                PathElement::new([(x, y), (x + 20, y)], palette::ORANGE.stroke_width(2))
            });
        }
    }
    // A trigger at a step without a similarity (step 0) sits on the top edge.
    let triggers: Vec<(f64, f64)> = run
        .steps
        .iter()
        .enumerate()
        .filter(|(_, s)| s.triggered)
        .map(|(t, s)| {
            let v = s.similarity.filter(|v| v.is_finite()).unwrap_or(y.end);
            (t as f64, v.clamp(y.start, y.end))
        })
        .collect();
    let count = triggers.len();
    chart
        .draw_series(
            triggers
                .into_iter()
                .map(|p| Circle::new(p, 5, palette::TRIGGER.filled())),
        )?
        .label(format!("trigger: dense step, new pattern ({count})"))
        // A square sample, so the legend adds no circle to the markers' count.
        .legend(|(x, y)| {
            Rectangle::new([(x + 5, y - 5), (x + 15, y + 5)], palette::TRIGGER.filled())
        });
    draw_legend(&mut chart, SeriesLabelPosition::LowerLeft)
}

type Chart<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

fn draw_phases(chart: &mut Chart, phases: &[PhaseSpan], y: std::ops::Range<f64>) -> DrawResult {
    chart.draw_series(phases.iter().map(|p| {
        let x0 = p.start as f64 - 0.5;
        Rectangle::new(
            [(x0, y.start), (x0 + p.steps as f64, y.end)],
            phase_colour(&p.kind).filled(),
        )
    }))?;
    chart.draw_series(phases.iter().map(|p| {
        Text::new(
            p.kind.replace('_', " "),
            (p.start as f64 - 0.2, y.end),
            (FONT, 12).into_font().color(&palette::BLACK),
        )
    }))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_split_the_line() {
        let s = segments([None, Some(1.0), Some(2.0), None, Some(3.0)].into_iter());
        assert_eq!(s, vec![vec![(1.0, 1.0), (2.0, 2.0)], vec![(4.0, 3.0)]]);
    }
}
