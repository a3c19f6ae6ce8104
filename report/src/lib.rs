//! `ecovla report`: what EAP did in a run, as one self-contained HTML page — when it
//! re-pruned (the similarity signal against its threshold, over the scene's phases), where
//! the time went (every step's stages), what it dropped (each block's kept groups over the
//! updates) and how much the pattern moved (overlap of consecutive updates), and, given a
//! benchmark, whether the speedup followed the FLOPs.
//!
//! Inputs are the files ecovla already writes: the run record (`ecovla run --json`,
//! [`ecovla_core::record::RunRecord`]), optionally its pruning dump (`--dump-pruning`) and a
//! benchmark record (`ecovla bench --json`). Charts are drawn by plotters' SVG backend
//! (`charts`), the page around them by [`page`].

pub mod charts;
pub mod error;
pub mod page;
pub mod palette;
pub mod pattern;

use std::path::Path;

use ecovla_core::record::{BenchRecord, RunRecord};

pub use error::ReportError;
pub use pattern::PatternHistory;

use page::{Section, SectionBody};

/// Everything a report is made from.
pub struct ReportInputs {
    pub run: RunRecord,
    pub patterns: Option<PatternHistory>,
    pub bench: Option<BenchRecord>,
}

fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    expected: &'static str,
) -> Result<T, ReportError> {
    let text = std::fs::read(path).map_err(|source| ReportError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&text).map_err(|e| ReportError::Format {
        path: path.to_path_buf(),
        expected,
        detail: e.to_string(),
    })
}

/// Reads the JSON `ecovla run --json` wrote.
pub fn read_run(path: &Path) -> Result<RunRecord, ReportError> {
    read_json(path, "a run record (`ecovla run --json`)")
}

/// Reads the JSON `ecovla bench --json` wrote.
pub fn read_bench(path: &Path) -> Result<BenchRecord, ReportError> {
    read_json(path, "a benchmark record (`ecovla bench --json`)")
}

impl ReportInputs {
    /// Reads a run record and, if given, its pruning dump (checked to be this run's) and a
    /// benchmark record.
    pub fn read(
        run: &Path,
        dump: Option<&Path>,
        bench: Option<&Path>,
    ) -> Result<Self, ReportError> {
        let record = read_run(run)?;
        let patterns = match dump {
            Some(d) => {
                let h = PatternHistory::read(d)?;
                h.check_belongs_to(&trigger_steps(&record), d, run)?;
                Some(h)
            }
            None => None,
        };
        let bench = bench.map(read_bench).transpose()?;
        Ok(Self {
            run: record,
            patterns,
            bench,
        })
    }

    /// The page.
    pub fn render(&self) -> Result<String, ReportError> {
        let mut sections = vec![
            Section {
                id: "triggers",
                title: "When EAP re-pruned",
                intro: "The trigger compares consecutive frames' vision features (cosine \
                        similarity s<sub>t</sub>) with a quantile of their recent history; \
                        a step whose similarity falls below it runs the LLM dense and \
                        computes a new pattern. Shaded bands are the scene phases of a \
                        synthetic episode."
                    .into(),
                body: SectionBody::Chart {
                    svg: charts::similarity::chart(&self.run)?,
                    caption: String::new(),
                },
            },
            Section {
                id: "latency",
                title: "Where the time went",
                intro: "Every step's wall time, stacked by stage; the top segment is the \
                        pruning cost the control loop waited for (T<sub>prune</sub> in sync \
                        mode, δ when I²O hides the pruning behind the action expert)."
                    .into(),
                body: SectionBody::Chart {
                    svg: charts::latency::chart(&self.run)?,
                    caption: String::new(),
                },
            },
        ];
        if let Some(svg) = charts::tokens::chart(&self.run)? {
            sections.push(Section {
                id: "tokens",
                title: "Which visual tokens were kept",
                intro: "Each camera's patch tokens (rows) at every step (columns): a filled \
                        cell is a token the token reduction kept for the LLM's later layers."
                    .into(),
                body: SectionBody::Chart {
                    svg,
                    caption: format!(
                        "<span class=\"swatch\" style=\"background:{}\"></span>kept \
                         <span class=\"swatch\" style=\"background:{}\"></span>dropped",
                        palette::hex(palette::KEPT),
                        palette::hex(palette::LIGHT_GREY)
                    ),
                },
            });
        }
        let no_dump = "Run with <code>--dump-pruning PATH</code> and pass it as \
                       <code>--dump</code> (or use <code>ecovla run --report</code>) to see \
                       the patterns.";
        match &self.patterns {
            Some(h) => {
                sections.push(Section {
                    id: "patterns",
                    title: "What EAP kept",
                    intro: format!(
                        "Each pruned block's groups (rows) at each of the {} pattern \
                         updates (columns, labelled with their trigger step).",
                        h.trigger_steps.len()
                    ),
                    body: SectionBody::Chart {
                        svg: charts::patterns::chart(h)?,
                        caption: format!(
                            "<span class=\"swatch\" style=\"background:{}\"></span>kept \
                             <span class=\"swatch\" style=\"background:{}\"></span>pruned",
                            palette::hex(palette::KEPT),
                            palette::hex(palette::LIGHT_GREY)
                        ),
                    },
                });
                sections.push(Section {
                    id: "overlap",
                    title: "How much the pattern moved",
                    intro: "The overlap (Jaccard index |A ∩ B| / |A ∪ B|) of each update's \
                            kept groups with the previous update's, per block: 1 means the \
                            update kept the same groups."
                        .into(),
                    body: if h.trigger_steps.len() >= 2 {
                        SectionBody::Chart {
                            svg: charts::overlap::chart(h)?,
                            caption: String::new(),
                        }
                    } else {
                        SectionBody::Missing("The run made only one pattern update.".into())
                    },
                });
            }
            None => {
                let why = if self.run.summary.triggers == 0 {
                    "This run made no pattern update."
                } else {
                    no_dump
                };
                for (id, title) in [
                    ("patterns", "What EAP kept"),
                    ("overlap", "How much the pattern moved"),
                ] {
                    sections.push(Section {
                        id,
                        title,
                        intro: String::new(),
                        body: SectionBody::Missing(why.into()),
                    });
                }
            }
        }
        if let Some(bench) = &self.bench {
            sections.push(Section {
                id: "speedup",
                title: "Did the speed follow the FLOPs",
                intro: format!(
                    "<code>ecovla bench</code> on {} ({} threads, {} steps × {} rounds): each \
                     method and ratio's sparse-step speedup against <code>none</code> over \
                     its FLOPs reduction; the bars span the rounds.",
                    page::escape(&bench.adapter),
                    bench.threads,
                    bench.steps,
                    bench.rounds
                ),
                body: SectionBody::Chart {
                    svg: charts::speedup::chart(bench)?,
                    caption: String::new(),
                },
            });
        }
        Ok(page::page(&self.run, &sections))
    }
}

/// The steps of `run` that triggered.
pub fn trigger_steps(run: &RunRecord) -> Vec<u64> {
    run.steps
        .iter()
        .filter(|s| s.triggered)
        .map(|s| s.step)
        .collect()
}
