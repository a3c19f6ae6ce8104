//! The errors of the traits and the engine, in one place that every module may name: a
//! policy answers [`EngineError`], a model [`ModelError`].

use std::path::PathBuf;

use ecovla_checkpoint::CheckpointError;
use ecovla_kernels::{KernelError, TensorError};
use thiserror::Error;

use crate::eap::ChannelCountMismatch;
use crate::orchestration::OrchestrationError;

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
    /// A tensor that does not fit how it is used (a shape, a dtype, host access).
    #[error(transparent)]
    Tensor(#[from] TensorError),
}

impl ModelError {
    /// Wraps a kernel error with where it happened (`layer3.attn.o_proj`).
    pub fn kernel(context: impl Into<String>) -> impl FnOnce(KernelError) -> ModelError {
        let context = context.into();
        move |source| ModelError::Kernel { context, source }
    }
}

/// What a policy call (`model::Policy`) can fail with.
#[derive(Debug, Error)]
pub enum EngineError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Orchestration(#[from] OrchestrationError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error("calibration {}: {detail}", path.display())]
    Calibration { path: PathBuf, detail: String },
    #[error("calibration does not fit the model: {0}")]
    CalibrationShape(#[from] ChannelCountMismatch),
    /// A policy implemented outside the engine — one loaded from a plugin — failed, panicked
    /// or answered malformed data (the plugin host's own error type, boxed: the traits do not
    /// depend on the host).
    #[error(transparent)]
    Plugin(Box<dyn std::error::Error + Send + Sync + 'static>),
    #[error(
        "vision features changed shape within an episode: {before:?} then {after:?} (tokens, dim)"
    )]
    FeatureShape {
        before: (usize, usize),
        after: (usize, usize),
    },
}

impl From<TensorError> for EngineError {
    fn from(e: TensorError) -> Self {
        EngineError::Model(e.into())
    }
}
