//! How much the pattern moved: the overlap (Jaccard index |A ∩ B| / |A ∪ B| of the kept
//! groups) between each update's pattern and the previous one, per block — rows: blocks,
//! columns: updates from the second on — on the viridis scale, with its colour bar.

use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use super::{column_label, svg, DrawResult, FONT, WIDTH};
use crate::error::ReportError;
use crate::palette;
use crate::pattern::{jaccard, PatternHistory};

fn viridis(v: f64) -> RGBColor {
    ViridisRGB::get_color(v.clamp(0.0, 1.0) as f32)
}

/// `[block][update − 1]`: the overlap of update `j` with update `j − 1`.
pub fn overlaps(history: &PatternHistory) -> Vec<Vec<f64>> {
    history
        .blocks
        .iter()
        .map(|b| {
            b.kept
                .windows(2)
                .map(|w| jaccard(w[0].as_deref(), w[1].as_deref(), b.groups))
                .collect()
        })
        .collect()
}

pub fn chart(history: &PatternHistory) -> Result<String, ReportError> {
    let rows = history.blocks.len();
    let height = (rows as u32 * 22).clamp(120, 1400) + 90;
    svg("pattern overlap", (WIDTH, height), |root| {
        draw(root, history)
    })
}

fn draw(root: &super::Area, history: &PatternHistory) -> DrawResult {
    let values = overlaps(history);
    let columns = history.trigger_steps.len().saturating_sub(1);
    let (main, bar) = root.split_horizontally(WIDTH - 130);
    let steps: Vec<String> = history.trigger_steps[1..]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let blocks: Vec<String> = history
        .blocks
        .iter()
        .map(|b| b.key.replace("layer", "L"))
        .collect();
    let rows = blocks.len();
    let mut chart = ChartBuilder::on(&main)
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(72)
        .build_cartesian_2d(-0.5..columns as f64 - 0.5, -0.5..rows as f64 - 0.5)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(columns.min(24))
        .x_label_formatter(&|x| column_label(&steps, *x))
        .y_labels(rows.min(40))
        .y_label_formatter(&|y| column_label(&blocks, *y))
        .x_desc("update at trigger step (overlap with the previous update)")
        .y_desc("block")
        .axis_desc_style((FONT, 14))
        .label_style((FONT, 12))
        .draw()?;
    chart.draw_series(values.iter().enumerate().flat_map(|(r, row)| {
        row.iter().enumerate().map(move |(c, &v)| {
            let (x, y) = (c as f64, r as f64);
            Rectangle::new(
                [(x - 0.5, y - 0.5), (x + 0.5, y + 0.5)],
                viridis(v).filled(),
            )
        })
    }))?;

    let mut scale = ChartBuilder::on(&bar)
        .margin_top(12)
        .margin_bottom(54)
        .margin_right(60)
        .caption("Jaccard", (FONT, 13))
        .y_label_area_size(40)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)?;
    scale
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_label_formatter(&|y| format!("{y:.1}"))
        .label_style((FONT, 12))
        .draw()?;
    const STEPS: usize = 50;
    scale.draw_series((0..STEPS).map(|i| {
        let (a, b) = (i as f64 / STEPS as f64, (i + 1) as f64 / STEPS as f64);
        Rectangle::new([(0.0, a), (1.0, b)], viridis(0.5 * (a + b)).filled())
    }))?;
    scale.draw_series([Rectangle::new(
        [(0.0, 0.0), (1.0, 1.0)],
        palette::GREY.stroke_width(1),
    )])?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pattern::BlockPatterns;

    #[test]
    fn overlap_of_consecutive_updates() {
        let h = PatternHistory {
            trigger_steps: vec![0, 5, 9],
            blocks: vec![BlockPatterns {
                key: "layer0.mlp".into(),
                groups: 4,
                kept: vec![Some(vec![0, 1]), Some(vec![1, 2]), None],
            }],
        };
        let o = overlaps(&h);
        assert_eq!(o.len(), 1);
        assert!((o[0][0] - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(o[0][1], 0.5);
        assert!(chart(&h).unwrap().starts_with("<svg"));
    }
}
