use thiserror::Error;

use crate::checkpoint::CheckpointError;
use ecovla_kernels::KernelError;

/// What can go wrong inside a model: loading, an input it cannot take, a kernel refusing
/// a shape.
#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("kernel error in {context}: {source}")]
    Kernel {
        context: String,
        #[source]
        source: KernelError,
    },
    /// An observation or config value the model cannot take.
    #[error("invalid input `{what}`: expected {expected}, found {found}")]
    Input {
        what: String,
        expected: String,
        found: String,
    },
    /// A checkpoint variant or feature this adapter does not implement.
    #[error("unsupported {what}: {detail}")]
    Unsupported { what: String, detail: String },
}

impl ModelError {
    /// Wraps a kernel error with where it happened (`layer3.attn.o_proj`).
    pub fn kernel(context: impl Into<String>) -> impl FnOnce(KernelError) -> ModelError {
        let context = context.into();
        move |source| ModelError::Kernel { context, source }
    }
}
