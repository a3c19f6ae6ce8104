//! Tensors, devices and numeric ops for ecovla.
//!
//! This crate knows shapes, memory layouts and devices, nothing about models. Everything
//! above it — the building blocks, the adapters, the engine — computes through:
//! - a [`Device`] (where tensors live and ops run; the CPU today, one enum variant per
//!   backend — see [`device`] for why an enum);
//! - [`Tensor`]s (owned f32 activations, or shared checkpoint bytes in their stored dtype)
//!   and [`View`]/[`ViewMut`] regions of them;
//! - [`Weight`]s and [`GateUp`] pairs, loaded once and prepared once per device
//!   ([`Param::prepare`]);
//! - [`Indices`], the kept rows or channels of a pruning pattern, built once per pattern;
//! - the device-neutral [`ops`].
//!
//! [`cpu`] is the CPU backend (runtime SIMD dispatch over AVX-512F / AVX2+FMA / portable,
//! a thread pool, copy-free structured sparsity); its kernels take raw slices and are what
//! the ops dispatch to, what the kernel benchmark times and what the kernel tests check
//! against naive references. Models never call it directly.
//!
//! Shape, dtype and device mismatches are returned as [`KernelError`], never a panic.

mod compute;
pub mod cpu;
pub mod device;
mod dtype;
mod error;
mod indices;
mod isa;
pub mod ops;
mod stored;
pub mod tensor;
mod weight;
pub mod wgpu;

pub use compute::Compute;
pub use device::Device;
pub use dtype::{DType, FloatDType};
pub use error::{KernelError, TensorError};
pub use indices::Indices;
pub use isa::Isa;
pub use stored::{MatRef, WeightView};
pub use tensor::{Tensor, View, ViewMut};
pub use weight::{GateUp, Packing, Param, Role, Weight};
