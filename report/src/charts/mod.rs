//! The report's charts, one per file, each a function from the records to an SVG string drawn
//! with plotters' SVG backend. Conventions shared by all of them: 900 px wide, sans-serif
//! text the browser renders, axes labelled with their units, a legend where a chart has more
//! than one kind of mark, colours from [`crate::palette`].

pub mod latency;
pub mod overlap;
pub mod patterns;
pub mod similarity;
pub mod speedup;
pub mod tokens;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::ReportError;

pub(crate) const WIDTH: u32 = 900;
pub(crate) const FONT: &str = "sans-serif";

pub(crate) type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
pub(crate) type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Draws with `draw` on a `size` canvas with a white background; returns the SVG text.
pub(crate) fn svg(
    chart: &'static str,
    size: (u32, u32),
    draw: impl FnOnce(&Area) -> DrawResult,
) -> Result<String, ReportError> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
        let drawn = root
            .fill(&WHITE)
            .map_err(|e| e.into())
            .and_then(|()| draw(&root))
            .and_then(|()| root.present().map_err(|e| e.into()));
        drawn.map_err(|e| ReportError::Draw {
            chart,
            detail: e.to_string(),
        })?;
    }
    Ok(out)
}

/// The legend of `chart`'s labelled series, at `position`, one style for every chart.
pub(crate) fn draw_legend<'a, 'b: 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, SVGBackend<'b>, CT>,
    position: SeriesLabelPosition,
) -> DrawResult {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(crate::palette::WHITE.mix(0.9))
        .border_style(crate::palette::GREY)
        .label_font((FONT, 13))
        .draw()?;
    Ok(())
}

/// `lo..hi` widened by `pad` of its span on both sides, at least `min_span` wide.
pub(crate) fn padded(lo: f64, hi: f64, pad: f64, min_span: f64) -> std::ops::Range<f64> {
    let mid = 0.5 * (lo + hi);
    let span = (hi - lo).max(min_span);
    let half = 0.5 * span * (1.0 + 2.0 * pad);
    (mid - half)..(mid + half)
}

/// The finite minimum and maximum of `values`, or `None` when there is none.
pub(crate) fn min_max(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// Labels integer ticks `i` of a column axis with `names[i]`, and leaves the others blank.
pub(crate) fn column_label(names: &[String], x: f64) -> String {
    let i = x.round();
    if (x - i).abs() > 1e-6 || i < 0.0 {
        return String::new();
    }
    names.get(i as usize).cloned().unwrap_or_default()
}

/// A step axis's tick: integers as integers, anything between them blank.
pub(crate) fn step_label(x: f64) -> String {
    let i = x.round();
    if (x - i).abs() > 1e-6 {
        String::new()
    } else {
        format!("{i:.0}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_and_ranges() {
        let r = padded(0.0, 1.0, 0.1, 0.0);
        assert!((r.start + 0.1).abs() < 1e-12 && (r.end - 1.1).abs() < 1e-12);
        let r = padded(1.0, 1.0, 0.0, 0.5);
        assert!((r.start - 0.75).abs() < 1e-12 && (r.end - 1.25).abs() < 1e-12);
        assert_eq!(min_max([3.0, f64::NAN, -1.0]), Some((-1.0, 3.0)));
        assert_eq!(min_max([]), None);
        let names = ["a".to_string(), "b".to_string()];
        assert_eq!(column_label(&names, 1.0), "b");
        assert_eq!(column_label(&names, 0.5), "");
        assert_eq!(column_label(&names, 2.0), "");
        assert_eq!(step_label(20.0), "20");
        assert_eq!(step_label(2.5), "");
    }
}
