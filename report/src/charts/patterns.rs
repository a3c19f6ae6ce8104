//! What EAP dropped: for every pruned block a map of its groups (rows: MLP channel groups or
//! attention heads, group 0 at the bottom) over the pattern updates (columns, labelled with
//! their trigger step); a cell is filled where the group was kept. The panels are stacked
//! with one x mapping, so an update is one column through all of them.

use plotters::prelude::*;

use super::{column_label, svg, DrawResult, FONT, WIDTH};
use crate::error::ReportError;
use crate::palette;
use crate::pattern::PatternHistory;

const CAPTION_PX: u32 = 22;
const X_LABELS_PX: u32 = 30;

/// Plot rows of a panel: one pixel or more per group, within readable bounds.
fn plot_height(groups: usize) -> u32 {
    (groups as u32).clamp(48, 176)
}

fn panel_height(groups: usize) -> u32 {
    CAPTION_PX + plot_height(groups) + X_LABELS_PX + 8
}

/// Ascending indices as half-open runs `[first, last + 1)`.
pub(crate) fn runs(sorted: &[u32]) -> Vec<(u32, u32)> {
    let mut out: Vec<(u32, u32)> = Vec::new();
    for &g in sorted {
        match out.last_mut() {
            Some((_, end)) if *end == g => *end = g + 1,
            _ => out.push((g, g + 1)),
        }
    }
    out
}

/// `layer3.mlp` → `layer 3 · MLP`.
pub(crate) fn block_title(key: &str) -> String {
    let (layer, kind) = key.split_once('.').unwrap_or((key, ""));
    let layer = layer
        .strip_prefix("layer")
        .map_or(layer.to_string(), |l| format!("layer {l}"));
    let kind = match kind {
        "mlp" => "MLP channel groups",
        "attn" => "attention heads",
        other => other,
    };
    format!("{layer} · {kind}")
}

pub fn chart(history: &PatternHistory) -> Result<String, ReportError> {
    let height: u32 = history.blocks.iter().map(|b| panel_height(b.groups)).sum();
    svg("pattern maps", (WIDTH, height.max(1)), |root| {
        let mut rest = root.clone();
        for block in &history.blocks {
            let (panel, below) = rest.split_vertically(panel_height(block.groups));
            let kept_now = block
                .kept
                .last()
                .map_or(block.groups, |k| k.as_ref().map_or(block.groups, Vec::len));
            let title = format!(
                "{} ({} groups; {} kept at the last update)",
                block_title(&block.key),
                block.groups,
                kept_now
            );
            let map = KeptMap {
                title: &title,
                rows: "group",
                size: block.groups,
                kept: &block.kept,
            };
            draw_panel(&panel, &map, &history.trigger_steps)?;
            rest = below;
        }
        Ok(())
    })
}

/// One panel: what was kept of `size` rows (groups, tokens) in each column.
pub(crate) struct KeptMap<'a> {
    pub title: &'a str,
    /// The y axis' name.
    pub rows: &'a str,
    pub size: usize,
    /// Per column: the kept rows ascending (`None`: all).
    pub kept: &'a [Option<Vec<u32>>],
}

/// The height of a [`KeptMap`] panel of `size` rows.
pub(crate) fn kept_map_height(size: usize) -> u32 {
    panel_height(size)
}

pub(crate) fn draw_panel(area: &super::Area, map: &KeptMap<'_>, steps: &[u64]) -> DrawResult {
    let columns = steps.len();
    let names: Vec<String> = steps.iter().map(|s| s.to_string()).collect();
    let mut chart = ChartBuilder::on(area)
        .margin_left(12)
        .margin_right(12)
        .margin_top(4)
        .caption(map.title, (FONT, 14))
        .x_label_area_size(X_LABELS_PX)
        .y_label_area_size(72)
        .build_cartesian_2d(-0.5..columns as f64 - 0.5, 0.0..map.size as f64)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(columns.min(24))
        .x_label_formatter(&|x| column_label(&names, *x))
        .y_labels(3)
        .y_label_formatter(&|y| format!("{y:.0}"))
        .y_desc(map.rows)
        .axis_desc_style((FONT, 13))
        .label_style((FONT, 12))
        .draw()?;
    let g = map.size as f64;
    chart.draw_series((0..columns).map(|j| {
        let x = j as f64;
        Rectangle::new(
            [(x - 0.45, 0.0), (x + 0.45, g)],
            palette::LIGHT_GREY.filled(),
        )
    }))?;
    let all: Vec<u32> = (0..map.size as u32).collect();
    chart.draw_series(map.kept.iter().enumerate().flat_map(|(j, kept)| {
        let x = j as f64;
        runs(kept.as_deref().unwrap_or(&all))
            .into_iter()
            .map(move |(a, b)| {
                Rectangle::new(
                    [(x - 0.45, a as f64), (x + 0.45, b as f64)],
                    palette::KEPT.filled(),
                )
            })
    }))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_groups_become_runs() {
        assert_eq!(runs(&[0, 1, 2, 5, 7, 8]), [(0, 3), (5, 6), (7, 9)]);
        assert_eq!(runs(&[]), []);
        assert_eq!(block_title("layer3.mlp"), "layer 3 · MLP channel groups");
        assert_eq!(block_title("layer0.attn"), "layer 0 · attention heads");
    }
}
