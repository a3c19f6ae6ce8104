//! The HTML page: a header with the run's headline numbers, one `<section class="chart">`
//! per chart (each holding exactly one inline SVG), and the run's setup as tables. One file
//! with no external resource and no script, so it opens the same from a disk, a CI artefact
//! or an e-mail.

use std::fmt::Write as _;

use ecovla_core::record::RunRecord;

/// Escapes text for HTML element content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A chart section, or the note that stands in for one whose input was not given.
pub struct Section {
    pub id: &'static str,
    pub title: &'static str,
    /// What the chart shows and how to read it (HTML).
    pub intro: String,
    pub body: SectionBody,
}

pub enum SectionBody {
    /// The SVG and an HTML legend or caption below it (may be empty).
    Chart { svg: String, caption: String },
    /// Why there is no chart (HTML).
    Missing(String),
}

const STYLE: &str = "\
body{font-family:sans-serif;margin:24px auto;max-width:960px;color:#222;line-height:1.4}\
h1{font-size:1.5em;margin-bottom:4px}h2{font-size:1.2em;margin:28px 0 6px}\
section{border-top:1px solid #ddd;padding-top:4px}\
figure{margin:8px 0}figure svg{max-width:100%;height:auto;display:block}\
figcaption{font-size:.9em;color:#444}\
table{border-collapse:collapse;font-size:.9em;margin:6px 0 14px}\
td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}\
th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}\
.swatch{display:inline-block;width:12px;height:12px;border:1px solid #888;\
margin:0 4px -2px 10px}.missing{color:#666;font-style:italic}\
.headline td{border:none;padding:2px 14px 2px 0}";

fn ms(v: Option<f64>) -> String {
    v.map_or("–".into(), |v| format!("{v:.2} ms"))
}

/// The whole page.
pub fn page(run: &RunRecord, sections: &[Section]) -> String {
    let mut h = String::new();
    let title = format!(
        "ecovla report — {} · {} · {}",
        run.adapter, run.method, run.orchestration
    );
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <title>{}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n",
        escape(&title)
    );
    let _ = writeln!(h, "<header>\n<h1>{}</h1>", escape(&title));
    let s = &run.summary;
    let rows = [
        (
            "model",
            format!("{} — {}", run.model.adapter, run.model.description),
        ),
        ("episode", run.episode.clone()),
        (
            "device",
            if run.device.is_empty() {
                format!("{} threads", run.threads)
            } else {
                run.device.clone()
            },
        ),
        (
            "steps · triggers",
            format!(
                "{} · {} ({:.1} %)",
                s.steps,
                s.triggers,
                100.0 * s.trigger_rate
            ),
        ),
        (
            "median step: dense · sparse · all",
            format!(
                "{} · {} · {}",
                ms(s.latency_ms.dense_median),
                ms(s.latency_ms.sparse_median),
                ms(s.latency_ms.all_median)
            ),
        ),
        (
            "median T_prune · paid by the loop",
            format!(
                "{} · {}",
                ms(s.latency_ms.prune_median),
                ms(s.latency_ms.trigger_overhead_median)
            ),
        ),
        (
            "GFLOPs: dense step · sparse step",
            format!(
                "{:.3} · {}",
                s.flops.dense as f64 / 1e9,
                s.flops
                    .sparse_median
                    .map_or("–".into(), |f| format!("{:.3}", f as f64 / 1e9))
            ),
        ),
    ];
    h.push_str("<table class=\"headline\">\n");
    for (k, v) in rows {
        let _ = writeln!(h, "<tr><td>{}</td><td>{}</td></tr>", escape(k), escape(&v));
    }
    h.push_str("</table>\n</header>\n");

    for section in sections {
        let _ = write!(
            h,
            "<section class=\"chart\" id=\"{}\">\n<h2>{}</h2>\n<p>{}</p>\n",
            section.id,
            escape(section.title),
            section.intro
        );
        match &section.body {
            SectionBody::Chart { svg, caption } => {
                let _ = write!(h, "<figure>\n{svg}\n");
                if !caption.is_empty() {
                    let _ = writeln!(h, "<figcaption>{caption}</figcaption>");
                }
                h.push_str("</figure>\n");
            }
            SectionBody::Missing(why) => {
                let _ = writeln!(h, "<p class=\"missing\">{why}</p>");
            }
        }
        h.push_str("</section>\n");
    }
    setup(&mut h, run);
    h.push_str("</body>\n</html>\n");
    h
}

/// The model summary and the resolved config as tables.
fn setup(h: &mut String, run: &RunRecord) {
    h.push_str("<section id=\"setup\">\n<h2>Setup</h2>\n<h3>Model</h3>\n<table>\n");
    let m = &run.model;
    let mut rows = vec![
        ("adapter".to_string(), m.adapter.clone()),
        ("description".to_string(), m.description.clone()),
    ];
    rows.extend(m.dims.iter().map(|(k, v)| (k.clone(), v.to_string())));
    rows.push(("prunable blocks".into(), m.prunable_blocks.to_string()));
    rows.push(("prunable groups".into(), m.prunable_groups.to_string()));
    for (k, v) in rows {
        let _ = writeln!(h, "<tr><th>{}</th><td>{}</td></tr>", escape(&k), escape(&v));
    }
    h.push_str("</table>\n<h3>Config</h3>\n");
    match &run.config {
        Some(config) => {
            let mut flat = Vec::new();
            flatten("", config, &mut flat);
            h.push_str("<table>\n<tr><th>key</th><th>value</th></tr>\n");
            for (k, v) in flat {
                let _ = writeln!(h, "<tr><td>{}</td><td>{}</td></tr>", escape(&k), escape(&v));
            }
            h.push_str("</table>\n");
        }
        None => h.push_str(
            "<p class=\"missing\">This run's JSON was written before runs recorded their \
             config.</p>\n",
        ),
    }
    h.push_str("</section>\n");
}

/// `{"a": {"b": 1}}` → `a.b = 1`, arrays and scalars as JSON text, keys sorted.
pub fn flatten(prefix: &str, value: &serde_json::Value, out: &mut Vec<(String, String)>) {
    match value {
        serde_json::Value::Object(map) if !map.is_empty() => {
            for (k, v) in map {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        serde_json::Value::String(s) => out.push((prefix.to_string(), s.clone())),
        serde_json::Value::Null => out.push((prefix.to_string(), "–".into())),
        other => out.push((prefix.to_string(), other.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_and_flattening() {
        assert_eq!(
            escape("<a href=\"x\">&'"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;"
        );
        let v: serde_json::Value =
            serde_json::from_str(r#"{"model":{"adapter":"x","seed":0},"r":[1,2],"n":null}"#)
                .unwrap();
        let mut flat = Vec::new();
        flatten("", &v, &mut flat);
        let flat: Vec<(&str, &str)> = flat.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
        assert_eq!(
            flat,
            [
                ("model.adapter", "x"),
                ("model.seed", "0"),
                ("n", "–"),
                ("r", "[1,2]")
            ]
        );
    }
}
