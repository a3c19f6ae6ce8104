//! Tensors and operands in GPU memory.
//!
//! - [`GpuTensor`]: the storage of an f32 tensor on a wgpu device — a pooled storage buffer
//!   owned by that tensor alone (`clone` copies it on the GPU; dropping it hands the buffer
//!   back to the pool), `len` elements valid out of `capacity` (the buffer's size class),
//!   so a workspace tensor resized down and up keeps its buffer.
//! - [`GpuIn`] / [`GpuOut`]: an op's operand resolved to a buffer and an element offset.
//!   Kernels bind whole buffers and take offsets as parameters (storage-binding offsets
//!   would need 256-byte alignment, rows of a tensor do not have it). An operand in host
//!   memory (an engine's buffer, a tensor of the CPU) is uploaded for the op, and a host
//!   output is read back when the op finishes ([`GpuOut::finish`]): correct, but a
//!   transfer per op — the models keep their activations on the device.

use std::sync::Arc;

use super::context::Gpu;
use super::pool::PooledBuffer;
use crate::KernelError;

pub(crate) struct GpuTensor {
    pub(crate) gpu: Arc<Gpu>,
    pub(crate) buffer: PooledBuffer,
    pub(crate) len: usize,
    capacity: usize,
}

impl GpuTensor {
    /// `len` zeros.
    pub(crate) fn zeros(gpu: &Arc<Gpu>, len: usize) -> Result<GpuTensor, KernelError> {
        let buffer = gpu.storage_buffer("ecovla tensor", 4 * len as u64)?;
        let capacity = buffer.size() as usize / 4;
        Ok(GpuTensor {
            gpu: gpu.clone(),
            buffer,
            len,
            capacity,
        })
    }

    /// `len` elements whose values the caller writes before reading any.
    fn uninit(gpu: &Arc<Gpu>, len: usize) -> GpuTensor {
        let buffer = gpu.pooled_buffer("ecovla tensor", 4 * len as u64);
        let capacity = buffer.size() as usize / 4;
        GpuTensor {
            gpu: gpu.clone(),
            buffer,
            len,
            capacity,
        }
    }

    /// A copy of `data`.
    pub(crate) fn from_host(gpu: &Arc<Gpu>, data: &[f32]) -> Result<GpuTensor, KernelError> {
        let t = Self::zeros(gpu, data.len())?;
        gpu.upload(&t.buffer, 0, bytemuck::cast_slice(data))?;
        Ok(t)
    }

    /// `len` elements: the first `min(len, self.len)` keep their values, the rest are zero.
    pub(crate) fn resize(&mut self, len: usize) -> Result<(), KernelError> {
        if len > self.capacity {
            let grown = GpuTensor::zeros(&self.gpu, len)?;
            self.copy_into(&grown.buffer, self.len)?;
            *self = grown;
        } else if len > self.len {
            let (from, to) = (4 * self.len as u64, 4 * len as u64);
            self.gpu.record(None, |enc, _, _| {
                enc.clear_buffer(&self.buffer, from, Some(to - from))
            })?;
        }
        self.len = len;
        Ok(())
    }

    fn copy_into(&self, dst: &wgpu::Buffer, elements: usize) -> Result<(), KernelError> {
        if elements == 0 {
            return Ok(());
        }
        self.gpu.record(None, |enc, _, _| {
            enc.copy_buffer_to_buffer(&self.buffer, 0, dst, 0, 4 * elements as u64)
        })
    }

    /// Elements `range` in host memory (after the work recorded so far).
    pub(crate) fn read(&self, range: std::ops::Range<usize>) -> Result<Vec<f32>, KernelError> {
        let bytes =
            self.gpu
                .download(&self.buffer, 4 * range.start as u64, 4 * range.len() as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// A new tensor holding elements `range` of this one.
    pub(crate) fn slice(&self, range: std::ops::Range<usize>) -> Result<GpuTensor, KernelError> {
        let out = GpuTensor::uninit(&self.gpu, range.len());
        if !range.is_empty() {
            self.gpu.record(None, |enc, _, _| {
                enc.copy_buffer_to_buffer(
                    &self.buffer,
                    4 * range.start as u64,
                    &out.buffer,
                    0,
                    4 * range.len() as u64,
                )
            })?;
        }
        Ok(out)
    }
}

impl Clone for GpuTensor {
    /// A copy on the same device. Its size was accepted when this tensor was made, so the
    /// allocation is not checked again; an out-of-memory is reported by the device's next
    /// submission, as every asynchronous wgpu error is.
    fn clone(&self) -> Self {
        let out = GpuTensor::uninit(&self.gpu, self.len);
        // Recording only fails when the batch cannot be submitted, which the next
        // submission reports too.
        let _ = self.copy_into(&out.buffer, self.len);
        out
    }
}

/// A read operand: `buffer` from element `offset`, `len` elements.
pub(crate) struct GpuIn {
    pub(crate) buffer: wgpu::Buffer,
    pub(crate) offset: usize,
    pub(crate) len: usize,
    /// The pooled buffer of an uploaded host operand, handed back when the operand drops.
    _upload: Option<PooledBuffer>,
}

impl GpuIn {
    /// A parameter's elements (a values weight is f32 on the GPU).
    pub(crate) fn of_weight(w: &super::GpuWeight) -> GpuIn {
        GpuIn::region(&w.buffer, 0, w.len)
    }

    /// Elements `offset..offset + len` of a buffer someone else owns.
    pub(crate) fn region(buffer: &wgpu::Buffer, offset: usize, len: usize) -> GpuIn {
        GpuIn {
            buffer: buffer.clone(),
            offset,
            len,
            _upload: None,
        }
    }

    /// A copy of host `data` in a pooled buffer (its words past `data` are stale).
    pub(crate) fn upload(gpu: &Gpu, data: &[f32]) -> Result<GpuIn, KernelError> {
        let label = "ecovla host operand";
        let bytes = 4 * data.len() as u64;
        let pooled = if data.is_empty() {
            gpu.storage_buffer(label, bytes)?
        } else {
            let pooled = gpu.checked_pooled_buffer(label, bytes)?;
            gpu.upload(&pooled, 0, bytemuck::cast_slice(data))?;
            pooled
        };
        Ok(GpuIn {
            buffer: (*pooled).clone(),
            offset: 0,
            len: data.len(),
            _upload: Some(pooled),
        })
    }
}

/// A written operand; a host one is uploaded first (ops may accumulate into it) and read
/// back by [`GpuOut::finish`].
pub(crate) struct GpuOut<'a> {
    pub(crate) buffer: wgpu::Buffer,
    pub(crate) offset: usize,
    pub(crate) len: usize,
    host: Option<(&'a mut [f32], GpuIn)>,
}

impl<'a> GpuOut<'a> {
    pub(crate) fn device(buffer: wgpu::Buffer, offset: usize, len: usize) -> GpuOut<'a> {
        GpuOut {
            buffer,
            offset,
            len,
            host: None,
        }
    }

    pub(crate) fn host(gpu: &Gpu, data: &'a mut [f32]) -> Result<GpuOut<'a>, KernelError> {
        let uploaded = GpuIn::upload(gpu, data)?;
        Ok(GpuOut {
            buffer: uploaded.buffer.clone(),
            offset: 0,
            len: uploaded.len,
            host: Some((data, uploaded)),
        })
    }

    /// The written region as the input of a following op.
    pub(crate) fn as_input(&self) -> GpuIn {
        GpuIn::region(&self.buffer, self.offset, self.len)
    }

    /// Completes the op: a host output receives the result.
    pub(crate) fn finish(self, gpu: &Gpu) -> Result<(), KernelError> {
        if let Some((host, _uploaded)) = self.host {
            let bytes = gpu.download(&self.buffer, 0, 4 * self.len as u64)?;
            host.copy_from_slice(&bytemuck::pod_collect_to_vec::<u8, f32>(&bytes));
        }
        Ok(())
    }
}
