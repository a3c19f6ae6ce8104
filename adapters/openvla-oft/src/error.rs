//! The one error type of this crate. Every variant names the file (and, where there is one,
//! the key or tensor) so a user can fix the checkpoint directory without reading code.

use std::path::PathBuf;

use ecovla_checkpoint::CheckpointError;
use ecovla_core::engine::EngineError;
use ecovla_core::model::ModelError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum OftError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A JSON file that does not parse, or whose structure serde rejects.
    #[error("{}: {detail}", file.display())]
    Json { file: PathBuf, detail: String },

    /// A key with a value this adapter cannot take.
    #[error("{}: key `{key}`: {detail}", file.display())]
    Key {
        file: PathBuf,
        key: String,
        detail: String,
    },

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

    /// `unnorm_key` not in `dataset_statistics.json`, or not set while it is ambiguous.
    #[error("{}: {detail}; available keys: {}", file.display(), available.join(", "))]
    UnnormKey {
        file: PathBuf,
        detail: String,
        available: Vec<String>,
    },

    #[error("{}: tokenizer: {detail}", file.display())]
    Tokenizer { file: PathBuf, detail: String },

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
        OftError::Io {
            path: path.into(),
            source,
        }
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
