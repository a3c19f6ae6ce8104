//! Numeric kernels for ecovla.
//!
//! This crate knows shapes and memory layouts, nothing about models. Everything above it
//! (`ecovla-core`, the adapters) calls these kernels; a future wgpu backend sits beside
//! [`cpu`] behind the same operations (DESIGN §7).
//!
//! Conventions, decided once here:
//! - Activations are `f32`, row-major, one token per row (`M × K`).
//! - Weights are read in their stored dtype through [`WeightView`] (f32, bf16, f16 as
//!   little-endian bytes, no alignment required, so memory-mapped checkpoint data is used
//!   in place) and converted to f32 while packing.
//! - Kept-index lists (`&[u32]`) select output rows (gate/up/q/k/v) or input channels
//!   (down/o); they are gathered while packing, never copied into a new weight.
//! - Shape mismatches are returned as [`KernelError`], never a panic.

pub mod cpu;
mod dtype;
mod error;
mod isa;
pub mod tensor;

pub use dtype::{FloatDType, MatRef, WeightView};
pub use error::KernelError;
pub use isa::Isa;
pub use tensor::{DType, Tensor, TensorError};
