//! Where the time went: every step's wall time stacked by stage — vision, LLM backbone,
//! action expert, and the pruning cost the control loop paid (total − the three stages:
//! `T_prune` in `sync` mode, δ in `interleaved` mode) — with dense steps outlined and the
//! dense and sparse medians drawn across. In `interleaved` mode `T_prune` itself ran on the
//! pruning stream, overlapping the expert, and is marked at its own height.

use plotters::prelude::*;
use plotters::series::DashedLineSeries;

use super::{draw_legend, step_label, svg, DrawResult, FONT, WIDTH};
use crate::error::ReportError;
use crate::palette;
use ecovla_core::record::RunRecord;
use ecovla_core::report::PassMode;

/// The stages bottom to top: name, colour, and the segment of a step it covers.
const STAGES: [(&str, RGBColor); 4] = [
    ("vision", palette::SKY_BLUE),
    ("LLM backbone", palette::ORANGE),
    ("action expert", palette::BLUISH_GREEN),
    ("pruning paid by the loop", palette::REDDISH_PURPLE),
];

/// `[vision, backbone, expert, paid]` of a step, in ms; the four add up to its total.
fn stage_ms(l: &ecovla_core::report::StepLatency) -> [f64; 4] {
    let body = l.vision + l.backbone + l.expert;
    [l.vision, l.backbone, l.expert, (l.total - body).max(0.0)]
}

pub fn chart(run: &RunRecord) -> Result<String, ReportError> {
    svg("latency", (WIDTH, 440), |root| draw(root, run))
}

fn draw(root: &super::Area, run: &RunRecord) -> DrawResult {
    let n = run.steps.len().max(1) as f64;
    let interleaved = run.orchestration == "interleaved";
    let top = run
        .steps
        .iter()
        .map(|s| {
            let stacked: f64 = stage_ms(&s.latency_ms).iter().sum();
            if interleaved {
                stacked.max(s.latency_ms.prune)
            } else {
                stacked
            }
        })
        .fold(0.0_f64, f64::max);
    // Headroom above the tallest bar for the legend.
    let y_max = if top > 0.0 { top * 1.75 } else { 1.0 };
    let mut chart = ChartBuilder::on(root)
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(72)
        .build_cartesian_2d(-0.5..n - 0.5, 0.0..y_max)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(palette::LIGHT_GREY)
        .x_desc("control step")
        .x_label_formatter(&|x| step_label(*x))
        .y_desc("wall time per step (ms)")
        .y_label_formatter(&|v| {
            if y_max >= 20.0 {
                format!("{v:.0}")
            } else {
                format!("{v:.1}")
            }
        })
        .axis_desc_style((FONT, 15))
        .label_style((FONT, 13))
        .draw()?;

    for (k, (name, colour)) in STAGES.iter().enumerate() {
        let bars = run.steps.iter().enumerate().filter_map(move |(t, s)| {
            let ms = stage_ms(&s.latency_ms);
            let y0: f64 = ms[..k].iter().sum();
            let y1 = y0 + ms[k];
            (ms[k] > 0.0).then(|| {
                let x = t as f64;
                Rectangle::new([(x - 0.4, y0), (x + 0.4, y1)], colour.filled())
            })
        });
        let colour = *colour;
        chart
            .draw_series(bars)?
            .label(*name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 16, y + 5)], colour.filled()));
    }
    chart
        .draw_series(
            run.steps
                .iter()
                .enumerate()
                .filter(|(_, s)| s.mode == PassMode::Dense)
                .map(|(t, s)| {
                    let x = t as f64;
                    let h: f64 = stage_ms(&s.latency_ms).iter().sum();
                    Rectangle::new(
                        [(x - 0.46, 0.0), (x + 0.46, h)],
                        palette::BLACK.stroke_width(2),
                    )
                }),
        )?
        .label("dense step (outlined); the rest ran sparse")
        .legend(|(x, y)| {
            Rectangle::new(
                [(x, y - 5), (x + 16, y + 5)],
                palette::BLACK.stroke_width(2),
            )
        });
    if interleaved {
        chart
            .draw_series(
                run.steps
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| s.triggered && s.latency_ms.prune > 0.0)
                    .map(|(t, s)| {
                        Cross::new(
                            (t as f64, s.latency_ms.prune),
                            5,
                            palette::BLACK.stroke_width(2),
                        )
                    }),
            )?
            .label("T_prune on the pruning stream (overlaps the expert)")
            .legend(|(x, y)| Cross::new((x + 8, y), 5, palette::BLACK.stroke_width(2)));
    }
    let medians = [
        ("dense", run.summary.latency_ms.dense_median, palette::BLACK),
        (
            "sparse",
            run.summary.latency_ms.sparse_median,
            palette::GREY,
        ),
    ];
    for (name, median, colour) in medians {
        let Some(m) = median else { continue };
        chart
            .draw_series(DashedLineSeries::new(
                [(-0.5, m), (n - 0.5, m)],
                8,
                5,
                colour.stroke_width(2),
            ))?
            .label(format!("median {name} step: {m:.1} ms"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ecovla_core::report::StepLatency;

    #[test]
    fn stages_add_up_to_the_total() {
        let l = StepLatency {
            vision: 1.0,
            backbone: 2.0,
            expert: 3.0,
            prune: 4.0,
            total: 6.5,
        };
        assert_eq!(stage_ms(&l), [1.0, 2.0, 3.0, 0.5]);
        let l = StepLatency { total: 5.0, ..l };
        assert_eq!(stage_ms(&l)[3], 0.0);
    }
}
