//! What can go wrong making a report: every error names the file and what was expected.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ReportError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not {expected}: {detail}")]
    Format {
        path: PathBuf,
        expected: &'static str,
        detail: String,
    },
    #[error("{dump} is not the pruning dump of the run in {run}: {detail}")]
    Mismatch {
        dump: PathBuf,
        run: PathBuf,
        detail: String,
    },
    #[error("drawing the {chart} chart: {detail}")]
    Draw { chart: &'static str, detail: String },
    #[error("writing {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}
