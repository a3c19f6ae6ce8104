//! The one error type of this crate. Every variant names the file (and, where there is one,
//! the entry or key) so a user can fix the release directory without reading code.

use std::path::PathBuf;

use ecovla_checkpoint::CheckpointError;
use ecovla_core::config::ConfigError;
use ecovla_core::{EngineError, ModelError};
use ecovla_nn::LoadError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum CogactError {
    /// A small file of the release (I/O, JSON, a key, the `unnorm_key`, the tokenizer).
    #[error(transparent)]
    Load(#[from] LoadError),

    /// A file of the release layout is missing.
    #[error("{}: missing {what} (expected {expected})", dir.display())]
    MissingFile {
        dir: PathBuf,
        what: String,
        expected: String,
    },

    /// An entry of the checkpoint that is missing, of an unexpected kind, or that disagrees
    /// with another entry.
    #[error("{}: entry `{entry}`: {detail}", file.display())]
    Entry {
        file: PathBuf,
        entry: String,
        detail: String,
    },

    /// A `[model]` setting this adapter needs or cannot take.
    #[error("config key `{key}`: {detail}")]
    Setting { key: String, detail: String },

    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),

    #[error(transparent)]
    Config(#[from] ConfigError),

    #[error(transparent)]
    Model(#[from] ModelError),
}

impl CogactError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        LoadError::io(path, source).into()
    }

    pub(crate) fn entry(
        file: impl Into<PathBuf>,
        entry: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        CogactError::Entry {
            file: file.into(),
            entry: entry.into(),
            detail: detail.into(),
        }
    }
}

impl From<CogactError> for ModelError {
    fn from(e: CogactError) -> Self {
        match e {
            CogactError::Checkpoint(c) => ModelError::Checkpoint(c),
            CogactError::Model(m) => m,
            other => ModelError::Unsupported {
                what: "CogACT checkpoint".into(),
                detail: other.to_string(),
            },
        }
    }
}

impl From<CogactError> for EngineError {
    fn from(e: CogactError) -> Self {
        match e {
            CogactError::Config(c) => EngineError::Config(c),
            other => EngineError::Model(other.into()),
        }
    }
}
