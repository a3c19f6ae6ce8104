//! Was it worth it: each benchmark row's measured sparse-step speedup (against `none`'s step,
//! same run) over its FLOPs reduction (dense / sparse FLOPs), with the spread of the rounds
//! as a bar and the ideal — time falling exactly with FLOPs — as the diagonal.

use plotters::prelude::*;
use plotters::series::DashedLineSeries;

use super::{draw_legend, min_max, svg, DrawResult, FONT, WIDTH};
use crate::error::ReportError;
use crate::palette;
use ecovla_core::record::{BenchRecord, BenchRow};

/// A row that has both coordinates.
fn point(row: &BenchRow) -> Option<(f64, f64)> {
    Some((row.flops_ratio?, row.speedup_sparse?)).filter(|(x, y)| x.is_finite() && y.is_finite())
}

/// The rows the chart draws, grouped by method and orchestration.
pub fn series(bench: &BenchRecord) -> Vec<(String, Vec<&BenchRow>)> {
    let mut out: Vec<(String, Vec<&BenchRow>)> = Vec::new();
    for row in bench.results.iter().filter(|r| point(r).is_some()) {
        let name = if row.method == "eap" {
            format!("eap ({})", row.orchestration)
        } else {
            row.method.clone()
        };
        match out.iter_mut().find(|(n, _)| *n == name) {
            Some((_, rows)) => rows.push(row),
            None => out.push((name, vec![row])),
        }
    }
    out
}

pub fn chart(bench: &BenchRecord) -> Result<String, ReportError> {
    svg("speedup", (WIDTH, 420), |root| draw(root, bench))
}

fn draw(root: &super::Area, bench: &BenchRecord) -> DrawResult {
    let groups = series(bench);
    let coords = groups
        .iter()
        .flat_map(|(_, rows)| rows.iter())
        .flat_map(|r| {
            let (x, y) = point(r).expect("filtered");
            [x, y]
                .into_iter()
                .chain(r.speedup_sparse_rounds.iter().copied())
        });
    let (_, hi) = min_max(coords.chain([1.0])).unwrap_or((1.0, 2.0));
    let lo = groups
        .iter()
        .flat_map(|(_, rows)| rows.iter())
        .flat_map(|r| {
            r.speedup_sparse_rounds
                .iter()
                .copied()
                .chain(point(r).map(|p| p.1))
        })
        .fold(1.0_f64, f64::min)
        .min(0.9);
    let top = hi + 0.15 * (hi - lo).max(0.2);
    let mut chart = ChartBuilder::on(root)
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(72)
        .build_cartesian_2d(lo..top, lo..top)?;
    chart
        .configure_mesh()
        .light_line_style(palette::LIGHT_GREY)
        .x_desc("FLOPs reduction: dense / sparse step FLOPs (×)")
        .y_desc("measured sparse-step speedup (×)")
        .axis_desc_style((FONT, 15))
        .label_style((FONT, 13))
        .x_label_formatter(&|v| format!("{v:.2}"))
        .y_label_formatter(&|v| format!("{v:.2}"))
        .draw()?;
    chart
        .draw_series(DashedLineSeries::new(
            [(lo, lo), (top, top)],
            8,
            5,
            palette::GREY.stroke_width(2),
        ))?
        .label("ideal: speedup = FLOPs reduction")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], palette::GREY.stroke_width(2)));
    const COLOURS: [RGBColor; 5] = [
        palette::ORANGE,
        palette::BLUISH_GREEN,
        palette::REDDISH_PURPLE,
        palette::SKY_BLUE,
        palette::BLACK,
    ];
    for (i, (name, rows)) in groups.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        chart.draw_series(rows.iter().filter_map(|r| {
            let (x, _) = point(r)?;
            let (a, b) = min_max(r.speedup_sparse_rounds.iter().copied())?;
            Some(PathElement::new([(x, a), (x, b)], colour.stroke_width(2)))
        }))?;
        chart
            .draw_series(rows.iter().map(|r| {
                let p = point(r).expect("filtered");
                EmptyElement::at(p)
                    + Circle::new((0, 0), 6, colour.filled())
                    + Text::new(format!("r = {}", r.ratio), (9, -16), (FONT, 12))
            }))?
            .label(name.as_str())
            // A square sample, so the legend adds no circle to the points' count.
            .legend(move |(x, y)| {
                Rectangle::new([(x + 3, y - 5), (x + 13, y + 5)], colour.filled())
            });
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(
        method: &str,
        orchestration: &str,
        ratio: f64,
        fr: Option<f64>,
        s: Option<f64>,
    ) -> BenchRow {
        BenchRow {
            method: method.into(),
            ratio,
            orchestration: orchestration.into(),
            dense_step_ms: Some(10.0),
            sparse_step_ms: s.map(|s| 10.0 / s),
            all_steps_ms: None,
            dense_flops: 100,
            sparse_flops: fr.map(|f| (100.0 / f) as u64),
            speedup_sparse: s,
            speedup_all: s,
            flops_ratio: fr,
            speedup_sparse_rounds: s.into_iter().collect(),
            trigger_rate: 0.1,
            i2o_delta_ms: None,
            prune_ms: None,
            action_diff_mean: None,
            action_diff_max: None,
            kept_visual_tokens: None,
        }
    }

    #[test]
    fn rows_without_a_sparse_step_are_left_out() {
        let bench = BenchRecord {
            device: "cpu (avx2+fma, 2 threads)".into(),
            adapter: "a".into(),
            threads: 2,
            steps: 10,
            rounds: 1,
            results: vec![
                row("none", "interleaved", 0.0, None, None),
                row("wanda", "interleaved", 0.25, Some(1.3), Some(1.25)),
                row("eap", "interleaved", 0.25, Some(1.3), Some(1.2)),
                row("eap", "sync", 0.25, Some(1.3), Some(1.1)),
                row("eap", "interleaved", 0.4, Some(1.6), Some(1.5)),
            ],
        };
        let s = series(&bench);
        let names: Vec<_> = s.iter().map(|(n, r)| (n.as_str(), r.len())).collect();
        assert_eq!(
            names,
            [("wanda", 1), ("eap (interleaved)", 2), ("eap (sync)", 1)]
        );
        assert!(chart(&bench).unwrap().contains("<circle"));
    }
}
