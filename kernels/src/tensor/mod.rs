//! [`Tensor`]: shape, dtype and storage. No autograd; ops over tensors are the functions of the
//! `ops` module, run on a [`Device`].
//!
//! Data is little-endian, row-major (C order) and contiguous. Three storages, decided here:
//! - **owned f32** — activations, results, anything an op writes: a tensor owns its elements
//!   alone, is writable through [`Tensor::view_mut`] and is copied by `clone`;
//! - **shared bytes** — checkpoint data in its stored dtype (a bf16 checkpoint stays bf16),
//!   a range of a memory map or of an owned buffer, read-only and shared by `clone`;
//! - **GPU f32** — owned f32 in a wgpu device's memory, with the semantics of owned f32
//!   (writable, copied by `clone`, on the GPU).
//!
//! The first two live in host memory, which is the CPU device's memory. Host access is
//! fallible because of the third: [`Tensor::to_host`] reads a GPU tensor back.

mod view;

use std::fmt;
use std::ops::Range;
use std::sync::Arc;

use memmap2::Mmap;

use crate::device::{Backend, Device};
pub use crate::dtype::DType;
pub use crate::error::TensorError;
use crate::stored::WeightView;
use crate::wgpu::GpuTensor;
use crate::KernelError;

pub use view::{View, ViewMut};

/// Where shared bytes live: owned by the process or a read-only memory map.
#[derive(Debug)]
pub enum Buffer {
    /// Bytes owned by the process (constructed tensors, decompressed or converted data).
    Owned(Vec<u8>),
    /// A read-only memory map of a checkpoint file.
    Mapped(Mmap),
}

impl Buffer {
    pub fn as_slice(&self) -> &[u8] {
        match self {
            Buffer::Owned(v) => v,
            Buffer::Mapped(m) => m,
        }
    }
}

#[derive(Clone)]
pub(crate) enum Storage {
    /// f32 elements owned by this tensor alone: writable, copied by `clone`.
    F32(Vec<f32>),
    /// `len` bytes of a shared buffer from `offset`: read-only, shared by `clone`.
    Shared {
        buffer: Arc<Buffer>,
        offset: usize,
        len: usize,
    },
    /// f32 elements in GPU memory, owned by this tensor alone (as `F32`).
    Gpu(GpuTensor),
}

/// A contiguous, row-major tensor (see the module docs for its two storages).
#[derive(Clone)]
pub struct Tensor {
    shape: Vec<usize>,
    dtype: DType,
    storage: Storage,
}

impl Default for Tensor {
    /// An empty f32 tensor of shape `[0]` in host memory (a workspace buffer before its
    /// first [`Tensor::resize`]).
    fn default() -> Self {
        Tensor {
            shape: vec![0],
            dtype: DType::F32,
            storage: Storage::F32(Vec::new()),
        }
    }
}

/// Number of elements of `shape`, or `None` on overflow. A 0-dim shape has one element.
pub fn checked_numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

fn byte_len(op: &'static str, shape: &[usize], dtype: DType) -> Result<usize, TensorError> {
    checked_numel(shape)
        .and_then(|n| n.checked_mul(dtype.size_bytes()))
        .ok_or_else(|| TensorError::Overflow {
            op,
            shape: shape.to_vec(),
        })
}

/// The bytes of an f32 slice (always valid: f32 has no padding, any byte is a valid u8).
fn f32_bytes(v: &[f32]) -> &[u8] {
    // SAFETY: reinterpreting initialized f32s as bytes of the same total size.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

impl Tensor {
    /// A tensor over `len` bytes of `buffer` starting at `offset`; checks that the range
    /// lies inside the buffer and matches `shape` and `dtype`.
    pub fn from_buffer(
        shape: Vec<usize>,
        dtype: DType,
        buffer: Arc<Buffer>,
        offset: usize,
        len: usize,
    ) -> Result<Self, TensorError> {
        let expected = byte_len("Tensor::from_buffer", &shape, dtype)?;
        let available = buffer.as_slice().len().saturating_sub(offset);
        if expected != len || len > available {
            return Err(TensorError::Length {
                op: "Tensor::from_buffer",
                shape,
                expected,
                found: len.min(available),
            });
        }
        Ok(Self {
            shape,
            dtype,
            storage: Storage::Shared {
                buffer,
                offset,
                len,
            },
        })
    }

    /// A read-only tensor owning `bytes` (little-endian elements of `dtype`).
    pub fn from_bytes(
        shape: Vec<usize>,
        dtype: DType,
        bytes: Vec<u8>,
    ) -> Result<Self, TensorError> {
        let len = bytes.len();
        Self::from_buffer(shape, dtype, Arc::new(Buffer::Owned(bytes)), 0, len)
    }

    /// An owned f32 tensor holding a copy of `data`.
    pub fn from_f32(shape: Vec<usize>, data: &[f32]) -> Result<Self, TensorError> {
        Self::from_vec(shape, data.to_vec())
    }

    /// An owned f32 tensor taking `data`.
    pub fn from_vec(shape: Vec<usize>, data: Vec<f32>) -> Result<Self, TensorError> {
        let expected = byte_len("Tensor::from_vec", &shape, DType::F32)?;
        if expected != 4 * data.len() {
            return Err(TensorError::Length {
                op: "Tensor::from_vec",
                shape,
                expected,
                found: 4 * data.len(),
            });
        }
        Ok(Self {
            shape,
            dtype: DType::F32,
            storage: Storage::F32(data),
        })
    }

    pub fn from_bf16(shape: Vec<usize>, data: &[half::bf16]) -> Result<Self, TensorError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::from_bytes(shape, DType::BF16, bytes)
    }

    pub fn from_f16(shape: Vec<usize>, data: &[half::f16]) -> Result<Self, TensorError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::from_bytes(shape, DType::F16, bytes)
    }

    pub fn from_i64(shape: Vec<usize>, data: &[i64]) -> Result<Self, TensorError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::from_bytes(shape, DType::I64, bytes)
    }

    /// An f32 tensor of zeros on `device`.
    pub fn zeros(device: &Device, shape: &[usize]) -> Result<Tensor, TensorError> {
        let mut t = Tensor::default();
        t.resize(device, shape)?;
        Ok(t)
    }

    /// Makes this an f32 tensor of `shape` on `device`, keeping its allocation when it can
    /// (a workspace buffer reused from call to call): elements it already held keep their
    /// values, new ones are zero. A read-only or non-f32 tensor is replaced by zeros.
    pub fn resize(&mut self, device: &Device, shape: &[usize]) -> Result<(), TensorError> {
        let n = byte_len("Tensor::resize", shape, DType::F32)? / 4;
        match (device.backend(), &mut self.storage) {
            (Backend::Cpu(_), Storage::F32(v)) => v.resize(n, 0.0),
            (Backend::Wgpu(g), Storage::Gpu(t)) if Arc::ptr_eq(g, &t.gpu) => {
                t.resize(n).map_err(|e| device_error("Tensor::resize", e))?
            }
            (Backend::Cpu(_), _) => {
                let mut v = if self.dtype == DType::F32
                    && !matches!(self.storage, Storage::Shared { .. })
                {
                    self.to_f32_vec()?
                } else {
                    Vec::new()
                };
                v.resize(n, 0.0);
                self.storage = Storage::F32(v);
            }
            (Backend::Wgpu(g), _) => {
                let t = match &self.storage {
                    Storage::F32(v) if !v.is_empty() => {
                        GpuTensor::from_host(g, v).and_then(|mut t| {
                            t.resize(n)?;
                            Ok(t)
                        })
                    }
                    _ => GpuTensor::zeros(g, n),
                }
                .map_err(|e| device_error("Tensor::resize", e))?;
                self.storage = Storage::Gpu(t);
            }
        }
        self.dtype = DType::F32;
        self.shape.clear();
        self.shape.extend_from_slice(shape);
        Ok(())
    }

    /// This tensor where `device` can use it: host tensors are already where the CPU can
    /// use them (a clone: shared bytes are shared, owned f32 copied); a GPU gets an f32
    /// copy in its memory; a GPU tensor going to the CPU is read back.
    pub fn to_device(&self, device: &Device) -> Result<Tensor, TensorError> {
        match (device.backend(), &self.storage) {
            (Backend::Cpu(_), Storage::Gpu(_)) => self.to_host(),
            (Backend::Cpu(_), _) => Ok(self.clone()),
            (Backend::Wgpu(g), Storage::Gpu(t)) if Arc::ptr_eq(g, &t.gpu) => Ok(self.clone()),
            (Backend::Wgpu(g), _) => {
                let data = self.to_f32_vec()?;
                let t = GpuTensor::from_host(g, &data)
                    .map_err(|e| device_error("Tensor::to_device", e))?;
                Ok(Tensor {
                    shape: self.shape.clone(),
                    dtype: DType::F32,
                    storage: Storage::Gpu(t),
                })
            }
        }
    }

    /// This tensor's data in host memory (what dumps and reports read): a GPU tensor is
    /// read back, a host one cloned.
    pub fn to_host(&self) -> Result<Tensor, TensorError> {
        match &self.storage {
            Storage::Gpu(t) => Ok(Tensor {
                shape: self.shape.clone(),
                dtype: DType::F32,
                storage: Storage::F32(
                    t.read(0..t.len)
                        .map_err(|e| device_error("Tensor::to_host", e))?,
                ),
            }),
            _ => Ok(self.clone()),
        }
    }

    /// Whether the elements are in GPU memory.
    pub fn is_on_gpu(&self) -> bool {
        matches!(self.storage, Storage::Gpu(_))
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Number of dimensions (0 for a scalar).
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        match &self.storage {
            Storage::F32(v) => v.len(),
            Storage::Shared { len, .. } => len / self.dtype.size_bytes(),
            Storage::Gpu(t) => t.len,
        }
    }

    /// Whether the bytes are a range of a memory-mapped file (not copied).
    pub fn is_mapped(&self) -> bool {
        matches!(&self.storage, Storage::Shared { buffer, .. } if matches!(**buffer, Buffer::Mapped(_)))
    }

    /// Whether ops may write it ([`Tensor::view_mut`]): an owned f32 tensor.
    pub fn is_writable(&self) -> bool {
        matches!(self.storage, Storage::F32(_) | Storage::Gpu(_))
    }

    pub(crate) fn storage(&self) -> &Storage {
        &self.storage
    }

    pub(crate) fn storage_mut(&mut self) -> &mut Storage {
        &mut self.storage
    }

    /// The raw little-endian bytes, in the stored dtype (host memory; a GPU tensor is an
    /// error: read it back with [`Tensor::to_host`]).
    pub fn bytes(&self) -> Result<&[u8], TensorError> {
        Ok(match &self.storage {
            Storage::Gpu(_) => {
                return Err(TensorError::Device {
                    op: "Tensor::bytes",
                    detail: "the tensor is in GPU memory (read it back with Tensor::to_host)"
                        .into(),
                })
            }
            Storage::F32(v) => f32_bytes(v),
            Storage::Shared {
                buffer,
                offset,
                len,
            } => &buffer.as_slice()[*offset..*offset + *len],
        })
    }

    /// The bytes as the kernels read them, without copying. F32, BF16 and F16 only.
    pub fn weight_view(&self) -> Result<WeightView<'_>, TensorError> {
        let dtype = self.dtype.to_float().ok_or(TensorError::DType {
            op: "Tensor::weight_view",
            dtype: self.dtype,
            needs: "F32, BF16 or F16",
        })?;
        let bytes = self.bytes()?;
        // The length is a whole number of elements by construction.
        WeightView::new(bytes, dtype).map_err(|_| TensorError::Length {
            op: "Tensor::weight_view",
            shape: self.shape.clone(),
            expected: self.numel() * dtype.size_bytes(),
            found: bytes.len(),
        })
    }

    /// All elements converted to f32 (any dtype; integers and bools by value, which is
    /// exact for integers up to 2^24 in magnitude).
    pub fn to_f32_vec(&self) -> Result<Vec<f32>, TensorError> {
        match &self.storage {
            Storage::F32(v) => return Ok(v.clone()),
            Storage::Gpu(t) => {
                return t
                    .read(0..t.len)
                    .map_err(|e| device_error("Tensor::to_f32_vec", e))
            }
            Storage::Shared { .. } => {}
        }
        let b = self.bytes()?;
        Ok(match self.dtype {
            DType::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::BF16 => b
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::F16 => b
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            DType::I64 | DType::I32 | DType::I16 | DType::I8 | DType::U8 | DType::Bool => {
                Self::int_values(b, self.dtype).map(|v| v as f32).collect()
            }
        })
    }

    /// All elements of an integer or bool tensor as i64; an error for float dtypes.
    pub fn to_i64_vec(&self) -> Result<Vec<i64>, TensorError> {
        if self.dtype.is_float() {
            return Err(TensorError::DType {
                op: "Tensor::to_i64_vec",
                dtype: self.dtype,
                needs: "an integer or bool dtype",
            });
        }
        Ok(Self::int_values(self.bytes()?, self.dtype).collect())
    }

    /// Integer elements; float dtypes yield nothing (callers check the dtype first).
    fn int_values(bytes: &[u8], dtype: DType) -> impl Iterator<Item = i64> + '_ {
        bytes
            .chunks_exact(dtype.size_bytes())
            .map(move |c| match dtype {
                DType::I64 => i64::from_le_bytes(c.try_into().unwrap_or([0; 8])),
                DType::I32 => i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64,
                DType::I16 => i16::from_le_bytes([c[0], c[1]]) as i64,
                DType::I8 => c[0] as i8 as i64,
                DType::U8 => c[0] as i64,
                DType::Bool => (c[0] != 0) as i64,
                DType::F64 | DType::F32 | DType::F16 | DType::BF16 => 0,
            })
    }

    /// An owned f32 copy of this tensor (same shape).
    pub fn to_f32(&self) -> Result<Tensor, TensorError> {
        Ok(Tensor {
            shape: self.shape.clone(),
            dtype: DType::F32,
            storage: Storage::F32(self.to_f32_vec()?),
        })
    }

    /// The same elements under another shape with the same element count (shared bytes
    /// are not copied; owned f32 is, as by `clone`).
    pub fn reshape(&self, shape: Vec<usize>) -> Result<Tensor, TensorError> {
        self.clone().into_shape(shape)
    }

    /// [`Tensor::reshape`] without a copy.
    pub fn into_shape(mut self, shape: Vec<usize>) -> Result<Tensor, TensorError> {
        let to_numel = checked_numel(&shape).ok_or_else(|| TensorError::Overflow {
            op: "Tensor::reshape",
            shape: shape.clone(),
        })?;
        if to_numel != self.numel() {
            return Err(TensorError::Reshape {
                from: self.shape.clone(),
                from_numel: self.numel(),
                to: shape,
                to_numel,
            });
        }
        self.shape = shape;
        Ok(self)
    }

    /// Rows `rows` of the first dimension as a tensor of their own: shared bytes are not
    /// copied (a third of a fused qkv weight is a range of the same memory map).
    pub fn narrow_rows(&self, rows: Range<usize>) -> Result<Tensor, TensorError> {
        let first = self.shape.first().copied().unwrap_or(1);
        if rows.start > rows.end || rows.end > first || self.shape.is_empty() {
            return Err(TensorError::Rows {
                op: "Tensor::narrow_rows",
                start: rows.start,
                end: rows.end,
                shape: self.shape.clone(),
            });
        }
        let per_row = self.shape[1..].iter().product::<usize>();
        let mut shape = self.shape.clone();
        shape[0] = rows.len();
        let storage = match &self.storage {
            Storage::F32(v) => Storage::F32(v[rows.start * per_row..rows.end * per_row].to_vec()),
            Storage::Gpu(t) => Storage::Gpu(
                t.slice(rows.start * per_row..rows.end * per_row)
                    .map_err(|e| device_error("Tensor::narrow_rows", e))?,
            ),
            Storage::Shared { buffer, offset, .. } => {
                let row_bytes = per_row * self.dtype.size_bytes();
                Storage::Shared {
                    buffer: buffer.clone(),
                    offset: offset + rows.start * row_bytes,
                    len: rows.len() * row_bytes,
                }
            }
        };
        Ok(Tensor {
            shape,
            dtype: self.dtype,
            storage,
        })
    }

    /// The whole tensor as a `rows × cols` f32 region: `cols` is the last dimension, `rows`
    /// the product of the others (a vector is one row). Its f32 data is checked by the op
    /// that reads it.
    pub fn view(&self) -> View<'_> {
        let (rows, cols) = matrix_dims(&self.shape);
        View::of_tensor(self, rows, cols)
    }

    /// [`Tensor::view`], writable (an op fails on a read-only tensor).
    pub fn view_mut(&mut self) -> ViewMut<'_> {
        let (rows, cols) = matrix_dims(&self.shape);
        ViewMut::of_tensor(self, rows, cols)
    }

    /// Rows `rows` of [`Tensor::view`].
    pub fn rows(&self, rows: Range<usize>) -> Result<View<'_>, TensorError> {
        self.view().rows(rows)
    }

    /// Rows `rows` of [`Tensor::view_mut`].
    pub fn rows_mut(&mut self, rows: Range<usize>) -> Result<ViewMut<'_>, TensorError> {
        self.view_mut().rows(rows)
    }
}

/// A GPU failure while moving or resizing a tensor.
fn device_error(op: &'static str, e: KernelError) -> TensorError {
    TensorError::Device {
        op,
        detail: e.to_string(),
    }
}

/// `(rows, cols)` of a shape read as a matrix over its last dimension.
fn matrix_dims(shape: &[usize]) -> (usize, usize) {
    match shape.split_last() {
        None => (1, 1),
        Some((&cols, lead)) => (lead.iter().product(), cols),
    }
}

impl fmt::Debug for Tensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Tensor")
            .field("shape", &self.shape)
            .field("dtype", &self.dtype)
            .field("mapped", &self.is_mapped())
            .field("writable", &self.is_writable())
            .finish()
    }
}

#[cfg(test)]
mod tests;
