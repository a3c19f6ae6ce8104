//! The one error type of this crate. Every variant names the file (and, where there is one,
//! the key or tensor) so a user can fix the checkpoint directory without reading code.

use std::path::PathBuf;

use ecovla_checkpoint::CheckpointError;
use ecovla_core::{EngineError, ModelError};
use ecovla_nn::LoadError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum OftError {
    /// A file of the directory that cannot be read or says something unusable (I/O, JSON,
    /// a key, the `unnorm_key`, the tokenizer).
    #[error(transparent)]
    Load(#[from] LoadError),

    /// A file of the checkpoint layout is missing.
    #[error("{}: missing {what} (expected a file matching `{pattern}`)", dir.display())]
    MissingFile {
        dir: PathBuf,
        what: String,
        pattern: String,
    },

    /// A checkpoint variant this adapter does not implement.
    #[error("{}: unsupported OpenVLA-OFT variant: {variant} ({detail})", file.display())]
    UnsupportedVariant {
        file: PathBuf,
        variant: String,
        detail: String,
    },

    /// Two parts of the checkpoint disagree on a dimension.
    #[error("inconsistent checkpoint: {what}: {a_name} has {a}, {b_name} has {b}")]
    Inconsistent {
        what: String,
        a_name: String,
        a: usize,
        b_name: String,
        b: usize,
    },

    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),

    #[error(transparent)]
    Model(#[from] ModelError),
}

impl OftError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        LoadError::io(path, source).into()
    }
}

impl From<OftError> for ModelError {
    fn from(e: OftError) -> Self {
        match e {
            OftError::Checkpoint(c) => ModelError::Checkpoint(c),
            OftError::Model(m) => m,
            OftError::UnsupportedVariant {
                file,
                variant,
                detail,
            } => ModelError::Unsupported {
                what: format!("OpenVLA-OFT variant `{variant}`"),
                detail: format!("{}: {detail}", file.display()),
            },
            other => ModelError::Unsupported {
                what: "OpenVLA-OFT checkpoint".into(),
                detail: other.to_string(),
            },
        }
    }
}

impl From<OftError> for EngineError {
    fn from(e: OftError) -> Self {
        EngineError::Model(e.into())
    }
}
