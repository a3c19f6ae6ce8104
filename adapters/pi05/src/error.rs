//! The one error type of this crate. Every variant names the file (and, where there is one,
//! the key or tensor) so a user can fix the checkpoint directory without reading code.

use std::path::PathBuf;

use ecovla_checkpoint::CheckpointError;
use ecovla_core::{EngineError, ModelError};
use ecovla_nn::LoadError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum Pi05Error {
    /// A file of the directory that cannot be read or says something unusable (I/O, JSON,
    /// a key, the tokenizer).
    #[error(transparent)]
    Load(#[from] LoadError),
    /// A file of the checkpoint layout is missing.
    #[error("{}: missing {what} (looked for {looked_for})", dir.display())]
    MissingFile {
        dir: PathBuf,
        what: String,
        looked_for: String,
    },
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Model(#[from] ModelError),
}

impl Pi05Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        LoadError::io(path, source).into()
    }

    pub(crate) fn key(
        file: impl Into<PathBuf>,
        key: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        LoadError::key(file, key, detail).into()
    }
}

impl From<ecovla_kernels::TensorError> for Pi05Error {
    fn from(e: ecovla_kernels::TensorError) -> Self {
        Pi05Error::Model(e.into())
    }
}

impl From<Pi05Error> for ModelError {
    fn from(e: Pi05Error) -> Self {
        match e {
            Pi05Error::Checkpoint(c) => ModelError::Checkpoint(c),
            Pi05Error::Model(m) => m,
            other => ModelError::Unsupported {
                what: "π0.5 checkpoint".into(),
                detail: other.to_string(),
            },
        }
    }
}

impl From<Pi05Error> for EngineError {
    fn from(e: Pi05Error) -> Self {
        EngineError::Model(e.into())
    }
}
