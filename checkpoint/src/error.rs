//! The one error type of checkpoint loading. Every variant names the file and, where there
//! is one, the tensor, with what was expected and what was found.

use std::fmt;
use std::path::PathBuf;

use ecovla_kernels::tensor::TensorError;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{}: {} tensor(s) missing: {}", file.display(), names.len(), names.join(", "))]
    MissingTensors { file: PathBuf, names: Vec<String> },

    #[error("{}: tensor `{tensor}`: expected shape {expected:?}, found {found:?}", file.display())]
    ShapeMismatch {
        file: PathBuf,
        tensor: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    #[error("{}: tensor `{tensor}`: unsupported dtype {dtype}", file.display())]
    UnsupportedDType {
        file: PathBuf,
        tensor: String,
        dtype: String,
    },

    #[error("{}: truncated: {what} needs {expected} bytes, the file has {found}", file.display())]
    Truncated {
        file: PathBuf,
        what: String,
        expected: u64,
        found: u64,
    },

    #[error("{}: corrupt header: {detail}", file.display())]
    CorruptHeader { file: PathBuf, detail: String },

    #[error(
        "{}: {what} needs {requested} bytes of memory, which would take this load over its \
         {cap}-byte cap ({used} bytes already taken); if the file is genuine, raise the cap \
         with {}",
        file.display(),
        crate::budget::MEMORY_CAP_ENV
    )]
    MemoryCap {
        file: PathBuf,
        what: String,
        requested: u64,
        used: u64,
        cap: u64,
    },

    #[error(
        "{} = `{value}` is not a memory size (bytes, or a number with K, M, G or T)",
        crate::budget::MEMORY_CAP_ENV
    )]
    BadMemoryCap { value: String },

    /// A tensor file could not be written.
    #[error("cannot write {}: {detail}", file.display())]
    Write { file: PathBuf, detail: String },

    #[error("{}: corrupt shard index: {detail}", file.display())]
    CorruptIndex { file: PathBuf, detail: String },

    #[error(
        "{}: the index maps tensor `{tensor}` to shard {}, which does not exist",
        index.display(),
        shard.display()
    )]
    MissingShard {
        index: PathBuf,
        shard: PathBuf,
        tensor: String,
    },

    #[error(
        "{}: the index maps tensor `{tensor}` to {}, but that shard does not contain it",
        index.display(),
        shard.display()
    )]
    TensorNotInShard {
        index: PathBuf,
        shard: PathBuf,
        tensor: String,
    },

    #[error(
        "{}: tensor `{tensor}`: data range {start}..{end} lies outside the {limit} bytes available",
        file.display()
    )]
    DataOutOfRange {
        file: PathBuf,
        tensor: String,
        start: u64,
        end: u64,
        limit: u64,
    },

    #[error("{}: tensor `{tensor}`: {source}", file.display())]
    BadTensor {
        file: PathBuf,
        tensor: String,
        #[source]
        source: TensorError,
    },

    #[error(
        "{}: {entry} at byte {offset}: unsupported pickle opcode {name} (0x{opcode:02x})",
        file.display()
    )]
    UnsupportedPickleOpcode {
        file: PathBuf,
        entry: String,
        offset: u64,
        opcode: u8,
        name: &'static str,
    },

    #[error(
        "{}: {entry} at byte {offset}: pickle global `{module}.{name}` is not allowed \
         (only tensor and dict rebuilding is)",
        file.display()
    )]
    DisallowedPickleGlobal {
        file: PathBuf,
        entry: String,
        offset: u64,
        module: String,
        name: String,
    },

    #[error("{}: {entry} at byte {offset}: malformed pickle: {detail}", file.display())]
    MalformedPickle {
        file: PathBuf,
        entry: String,
        offset: u64,
        detail: String,
    },

    #[error("{}: not a readable torch.save archive: {detail}", file.display())]
    CorruptArchive { file: PathBuf, detail: String },

    #[error("{}: unsupported format: {detail}", file.display())]
    UnsupportedFormat { file: PathBuf, detail: String },

    #[error("tensor name `{name}` occurs twice: from {first} and from {second}")]
    DuplicateTensor {
        name: String,
        first: TensorOrigin,
        second: TensorOrigin,
    },

    #[error("{}: no checkpoint files (model.safetensors.index.json, model.safetensors or *.safetensors)", dir.display())]
    NoCheckpointFiles { dir: PathBuf },
}

/// Where a tensor came from: the file and the name stored in it (before remapping).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorOrigin {
    pub file: PathBuf,
    pub stored_name: String,
}

impl fmt::Display for TensorOrigin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (`{}`)", self.file.display(), self.stored_name)
    }
}

impl CheckpointError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        CheckpointError::Io {
            path: path.into(),
            source,
        }
    }
}
