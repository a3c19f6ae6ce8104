//! The small files of a checkpoint directory (`config.json`, tokenizer and statistics
//! files): reading them, and [`LoadError`], which names the file — and the key, where there
//! is one — so a user can fix the directory without reading code.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use thiserror::Error;

/// A checkpoint directory's file that cannot be read or does not say what the model needs.
#[derive(Debug, Error)]
pub enum LoadError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A JSON file that does not parse, or whose structure serde rejects.
    #[error("{}: {detail}", file.display())]
    Json { file: PathBuf, detail: String },
    /// A key with a value the model cannot take.
    #[error("{}: key `{key}`: {detail}", file.display())]
    Key {
        file: PathBuf,
        key: String,
        detail: String,
    },
    /// `unnorm_key` not in the dataset statistics, or not set while it is ambiguous.
    #[error("{}: {detail}; available keys: {}", file.display(), available.join(", "))]
    UnnormKey {
        file: PathBuf,
        detail: String,
        available: Vec<String>,
    },
    #[error("{}: tokenizer: {detail}", file.display())]
    Tokenizer { file: PathBuf, detail: String },
}

impl LoadError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        LoadError::Io {
            path: path.into(),
            source,
        }
    }

    pub fn key(
        file: impl Into<PathBuf>,
        key: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        LoadError::Key {
            file: file.into(),
            key: key.into(),
            detail: detail.into(),
        }
    }
}

/// Reads and parses a JSON file; errors name the file (and serde's key and line).
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|e| LoadError::io(path, e))?;
    parse_json(&text, path)
}

/// Parses JSON text read from `path`.
pub fn parse_json<T: DeserializeOwned>(text: &str, path: &Path) -> Result<T, LoadError> {
    serde_json::from_str(text).map_err(|e| LoadError::Json {
        file: path.to_path_buf(),
        detail: e.to_string(),
    })
}
