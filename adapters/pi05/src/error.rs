//! The one error type of this crate. Every variant names the file (and, where there is one,
//! the key or tensor) so a user can fix the checkpoint directory without reading code.

use std::path::PathBuf;

use ecovla_checkpoint::CheckpointError;
use ecovla_core::engine::EngineError;
use ecovla_core::model::ModelError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum Pi05Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A JSON file that does not parse.
    #[error("{}: {detail}", file.display())]
    Json { file: PathBuf, detail: String },
    /// A key that is missing or has a value this adapter cannot take.
    #[error("{}: key `{key}`: {detail}", file.display())]
    Key {
        file: PathBuf,
        key: String,
        detail: String,
    },
    /// A file of the checkpoint layout is missing.
    #[error("{}: missing {what} (looked for {looked_for})", dir.display())]
    MissingFile {
        dir: PathBuf,
        what: String,
        looked_for: String,
    },
    #[error("{}: tokenizer: {detail}", file.display())]
    Tokenizer { file: PathBuf, detail: String },
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Model(#[from] ModelError),
}

impl Pi05Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Pi05Error::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn key(
        file: impl Into<PathBuf>,
        key: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        Pi05Error::Key {
            file: file.into(),
            key: key.into(),
            detail: detail.into(),
        }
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
