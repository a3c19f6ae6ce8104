//! The device-neutral ops: what models and the engine call. Each takes the [`Device`](crate::Device) to run
//! on, reads [`View`](crate::View)s and [`Weight`](crate::Weight)s, and writes [`ViewMut`](crate::ViewMut)s whose shapes the caller has
//! set (a workspace [`Tensor`] is [`Tensor::resize`]d once per shape and reused); each
//! dispatches to the device's backend (today the CPU kernels of [`crate::cpu`]) and returns
//! a [`KernelError`](crate::KernelError) naming the op and the operand when shapes, dtypes or devices do not fit.
//!
//! Conventions, decided once here:
//! - activations are f32, row-major, one token per row (`rows × features`); a tensor's
//!   last dimension is its columns;
//! - a kept-index list ([`Indices`](crate::Indices)) selects output rows of a [`Role::Linear`] weight
//!   (gate/up/q/k/v pruning) or input channels of a [`Role::LinearTransposed`] one
//!   (down/o pruning), gathered while packing — a pruned op never copies its weight;
//! - an op that can accumulate channel energies for EAP (`ε_k += Σ_j X[j,k]²` over its
//!   output) takes them as an optional [`ViewMut`](crate::ViewMut) and **adds** to it.
//!
//! The plain parameter types of the ops ([`Mask`], [`KvHeads`], [`Activation`],
//! [`GateActivation`], [`PatchGrid`]) are data shared with every backend.
//!
//! [`Tensor`]: crate::Tensor
//! [`Tensor::resize`]: crate::Tensor::resize
//! [`Role::Linear`]: crate::Role::Linear
//! [`Role::LinearTransposed`]: crate::Role::LinearTransposed

mod attention;
mod elementwise;
mod linear;
mod norm;
mod patch;
mod reduce;
mod rope;
mod sampler;

pub use attention::{
    attention, attention_with_prefix, AttentionParams, Heads, KvCache, ReceivedAttention,
};
pub use elementwise::{
    activate, add, add_scaled, add_values, axpy, concat_cols, copy, copy_values, embedding, fill,
    scale, scatter_rows, select_rows,
};
pub use linear::{gated_mlp, linear, linear_shared_input, LinearProduct};
pub use norm::{ada_rms_norm, gated_residual_add, layer_norm, modulate, rms_norm, Gain};
pub use patch::patch_embed;
pub use reduce::{channel_energy, token_cosine};
pub use rope::{apply_rope, Rope};
pub use sampler::{cfg_combine, ddim_step, DdimCoefficients};

pub use crate::cpu::activation::Activation;
pub use crate::cpu::attention::{KvHeads, Mask};
pub use crate::cpu::gemm::GateActivation;
pub use crate::cpu::patch_embed::PatchGrid;

use crate::indices::Indices;

#[cfg(test)]
mod gpu_tests;
#[cfg(test)]
mod tests;

/// The kept indices in host memory (a host backend reads them in place).
fn host_indices(kept: Option<&Indices>) -> Option<&[u32]> {
    kept.map(Indices::host)
}
