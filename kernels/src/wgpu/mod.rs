//! The GPU backend: WGSL compute kernels run through wgpu (Vulkan, Metal, DX12).
//!
//! Decided here, for every kernel of this module:
//! - tensors an op writes are f32 storage buffers owned by their tensor ([`GpuTensor`]);
//!   operands are bound as whole buffers and addressed by element offsets;
//! - weights are uploaded once when a model's parameters are prepared, **in their stored
//!   dtype** (a bf16 weight is 2 bytes per element in GPU memory, read as `u32` words and
//!   converted in the shader), values (biases, gains) as f32 ([`GpuWeight`]);
//! - a kept-index list is a device buffer rebuilt when the pattern changes
//!   ([`GpuIndices`]); a pruned GEMM reads it while loading its weight tile, so it does
//!   (1 − r) of the work and never copies a weight;
//! - work is recorded into one command encoder per stage and submitted when the stage ends
//!   or the host reads a result ([`context`]);
//! - every kernel is tested through the ops against the CPU kernels on awkward shapes
//!   (`kernels/src/ops/gpu_tests/`), on any adapter wgpu finds (lavapipe on a machine
//!   without a GPU).

pub mod adapter;
pub(crate) mod attention;
mod bind_groups;
mod context;
pub(crate) mod elementwise;
pub(crate) mod gemm;
mod kernel;
pub(crate) mod norm;
pub(crate) mod patch;
mod pool;
mod reduce;
pub(crate) mod rope;
mod tensor;
pub mod testing;

use std::sync::Arc;

pub use adapter::{adapters, AdapterEntry, AdapterRequest, PowerPreference};
pub(crate) use context::Gpu;
pub use context::TransferCounts;
pub(crate) use gemm::{gated_mlp, linear, GemmWeight, Kept};
pub(crate) use reduce::channel_energy;
pub(crate) use tensor::{GpuIn, GpuOut, GpuTensor};

use crate::{FloatDType, KernelError};

/// A parameter in GPU memory: `buffer` holds its elements in `dtype`, little-endian, padded
/// to whole `u32` words.
#[derive(Clone)]
pub(crate) struct GpuWeight {
    pub(crate) gpu: Arc<Gpu>,
    pub(crate) buffer: wgpu::Buffer,
    pub(crate) dtype: FloatDType,
    pub(crate) len: usize,
}

impl GpuWeight {
    pub(crate) fn upload(
        gpu: &Arc<Gpu>,
        name: &str,
        bytes: &[u8],
        dtype: FloatDType,
    ) -> Result<GpuWeight, KernelError> {
        let buffer = gpu
            .dedicated_buffer(name, bytes.len() as u64)
            .map_err(|e| KernelError::Weight {
                name: name.to_string(),
                detail: e.to_string(),
            })?;
        gpu.upload(&buffer, 0, bytes)?;
        Ok(GpuWeight {
            gpu: gpu.clone(),
            buffer,
            dtype,
            len: bytes.len() / dtype.size_bytes(),
        })
    }

    /// The shader variant constant of the dtype.
    pub(crate) fn dtype_code(&self) -> u32 {
        match self.dtype {
            FloatDType::F32 => 0,
            FloatDType::BF16 => 1,
            FloatDType::F16 => 2,
        }
    }
}

/// A kept-index list in GPU memory (its host copy stays in [`crate::Indices`]). Owned by
/// its list alone: `clone` copies it on the GPU, so setting a clone leaves the original.
pub(crate) struct GpuIndices {
    pub(crate) gpu: Arc<Gpu>,
    pub(crate) buffer: wgpu::Buffer,
    capacity: usize,
}

impl GpuIndices {
    /// Writes `indices` (reusing the buffer when it is large enough).
    pub(crate) fn store(
        slot: &mut Option<GpuIndices>,
        gpu: &Arc<Gpu>,
        indices: &[u32],
    ) -> Result<(), KernelError> {
        let reusable = slot
            .as_ref()
            .is_some_and(|s| Arc::ptr_eq(&s.gpu, gpu) && s.capacity >= indices.len());
        if !reusable {
            *slot = Some(GpuIndices {
                gpu: gpu.clone(),
                buffer: gpu.dedicated_buffer("ecovla kept indices", 4 * indices.len() as u64)?,
                capacity: indices.len(),
            });
        }
        let s = slot.as_ref().expect("set above");
        gpu.upload(&s.buffer, 0, bytemuck::cast_slice(indices))
    }
}

impl Drop for GpuWeight {
    fn drop(&mut self) {
        self.gpu.retire(&self.buffer);
    }
}

impl Drop for GpuIndices {
    fn drop(&mut self) {
        self.gpu.retire(&self.buffer);
    }
}

impl Clone for GpuIndices {
    /// A copy in a buffer of its own. Its size was accepted when this list was made; an
    /// out-of-memory is reported by the device's next submission, as every asynchronous
    /// wgpu error is.
    fn clone(&self) -> Self {
        let buffer = self
            .gpu
            .raw_dedicated_buffer("ecovla kept indices", 4 * self.capacity as u64);
        let bytes = (4 * self.capacity as u64).max(4);
        // Recording only fails when the batch cannot be submitted, which the next
        // submission reports too.
        let _ = self.gpu.record(None, |enc, _, _| {
            enc.copy_buffer_to_buffer(&self.buffer, 0, &buffer, 0, bytes)
        });
        GpuIndices {
            gpu: self.gpu.clone(),
            buffer,
            capacity: self.capacity,
        }
    }
}
