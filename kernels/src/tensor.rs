//! A small host tensor: shape, dtype and bytes that are either owned or a range of a shared
//! memory map. No autograd, no ops: models hand [`Tensor::weight_view`] to the kernels and
//! convert small tensors with [`Tensor::to_f32_vec`].
//!
//! Data is always little-endian, row-major (C order) and contiguous. Float data stays in
//! its stored dtype (a bf16 checkpoint stays bf16 in memory); computation converts to f32.

use std::fmt;
use std::sync::Arc;

use crate::dtype::{FloatDType, WeightView};
use memmap2::Mmap;

/// Element type of a [`Tensor`], as stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub const fn size_bytes(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// The safetensors spelling (`"F32"`, `"BF16"`, `"BOOL"`, …).
    pub const fn name(self) -> &'static str {
        match self {
            DType::F64 => "F64",
            DType::F32 => "F32",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::I64 => "I64",
            DType::I32 => "I32",
            DType::I16 => "I16",
            DType::I8 => "I8",
            DType::U8 => "U8",
            DType::Bool => "BOOL",
        }
    }

    /// Whether this is a floating-point dtype.
    pub const fn is_float(self) -> bool {
        matches!(self, DType::F64 | DType::F32 | DType::F16 | DType::BF16)
    }

    /// The float dtype the kernels read directly (F32, BF16, F16); `None` otherwise.
    pub const fn to_float(self) -> Option<FloatDType> {
        match self {
            DType::F32 => Some(FloatDType::F32),
            DType::BF16 => Some(FloatDType::BF16),
            DType::F16 => Some(FloatDType::F16),
            _ => None,
        }
    }
}

impl From<FloatDType> for DType {
    fn from(d: FloatDType) -> Self {
        match d {
            FloatDType::F32 => DType::F32,
            FloatDType::BF16 => DType::BF16,
            FloatDType::F16 => DType::F16,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Misuse of a tensor: a dtype the operation cannot handle or data of the wrong length.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TensorError {
    #[error("{op}: dtype {dtype} is not supported here (needs {needs})")]
    DType {
        op: &'static str,
        dtype: DType,
        needs: &'static str,
    },
    #[error("{op}: shape {shape:?} needs {expected} bytes, found {found}")]
    Length {
        op: &'static str,
        shape: Vec<usize>,
        expected: usize,
        found: usize,
    },
    #[error("{op}: the element count of shape {shape:?} overflows")]
    Overflow { op: &'static str, shape: Vec<usize> },
    #[error("reshape: {from:?} has {from_numel} elements, {to:?} has {to_numel}")]
    Reshape {
        from: Vec<usize>,
        from_numel: usize,
        to: Vec<usize>,
        to_numel: usize,
    },
}

/// Where a tensor's bytes live. Shared by every tensor that points into it.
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

/// A contiguous, row-major tensor whose bytes are a range of a shared [`Buffer`].
/// Cloning is cheap (the buffer is reference-counted).
#[derive(Clone)]
pub struct Tensor {
    shape: Vec<usize>,
    dtype: DType,
    buffer: Arc<Buffer>,
    offset: usize,
    len: usize,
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
            buffer,
            offset,
            len,
        })
    }

    /// A tensor owning `bytes` (little-endian elements of `dtype`).
    pub fn from_bytes(
        shape: Vec<usize>,
        dtype: DType,
        bytes: Vec<u8>,
    ) -> Result<Self, TensorError> {
        let len = bytes.len();
        Self::from_buffer(shape, dtype, Arc::new(Buffer::Owned(bytes)), 0, len)
    }

    pub fn from_f32(shape: Vec<usize>, data: &[f32]) -> Result<Self, TensorError> {
        let bytes = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::from_bytes(shape, DType::F32, bytes)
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
        self.len / self.dtype.size_bytes()
    }

    /// The raw little-endian bytes, in the stored dtype.
    pub fn bytes(&self) -> &[u8] {
        &self.buffer.as_slice()[self.offset..self.offset + self.len]
    }

    /// Whether the bytes are a range of a memory-mapped file (not copied).
    pub fn is_mapped(&self) -> bool {
        matches!(*self.buffer, Buffer::Mapped(_))
    }

    /// The bytes as the kernels read them, without copying. F32, BF16 and F16 only.
    pub fn weight_view(&self) -> Result<WeightView<'_>, TensorError> {
        let dtype = self.dtype.to_float().ok_or(TensorError::DType {
            op: "Tensor::weight_view",
            dtype: self.dtype,
            needs: "F32, BF16 or F16",
        })?;
        // The length is a whole number of elements by construction.
        WeightView::new(self.bytes(), dtype).map_err(|_| TensorError::Length {
            op: "Tensor::weight_view",
            shape: self.shape.clone(),
            expected: self.len,
            found: self.bytes().len(),
        })
    }

    /// All elements converted to f32 (any dtype; integers and bools by value, which is
    /// exact for integers up to 2^24 in magnitude).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let b = self.bytes();
        match self.dtype {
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
                self.int_values().map(|v| v as f32).collect()
            }
        }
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
        Ok(self.int_values().collect())
    }

    /// Integer elements; float dtypes yield nothing (callers check the dtype first).
    fn int_values(&self) -> impl Iterator<Item = i64> + '_ {
        let size = self.dtype.size_bytes();
        let dtype = self.dtype;
        self.bytes().chunks_exact(size).map(move |c| match dtype {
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
    pub fn to_f32(&self) -> Tensor {
        let bytes = self
            .to_f32_vec()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        Tensor {
            shape: self.shape.clone(),
            dtype: DType::F32,
            buffer: Arc::new(Buffer::Owned(bytes)),
            offset: 0,
            len: self.numel() * 4,
        }
    }

    /// The same bytes under another shape with the same element count (no copy).
    pub fn reshape(&self, shape: Vec<usize>) -> Result<Tensor, TensorError> {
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
        Ok(Tensor {
            shape,
            ..self.clone()
        })
    }
}

impl fmt::Debug for Tensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Tensor")
            .field("shape", &self.shape)
            .field("dtype", &self.dtype)
            .field("mapped", &self.is_mapped())
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip_and_view() {
        let t = Tensor::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        assert_eq!(t.shape(), &[2, 3]);
        assert_eq!(t.numel(), 6);
        assert_eq!(t.bytes().len(), 24);
        let v = t.weight_view().unwrap();
        assert_eq!(v.dtype(), FloatDType::F32);
        assert_eq!(v.get(4), 5.0);
        assert_eq!(t.to_f32_vec(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn bf16_stays_bf16() {
        let data: Vec<half::bf16> = [1.5f32, -2.0, 0.25]
            .iter()
            .map(|&x| half::bf16::from_f32(x))
            .collect();
        let t = Tensor::from_bf16(vec![3], &data).unwrap();
        assert_eq!(t.dtype(), DType::BF16);
        assert_eq!(t.bytes().len(), 6);
        assert_eq!(t.weight_view().unwrap().to_f32_vec(), vec![1.5, -2.0, 0.25]);
        let up = t.to_f32();
        assert_eq!(up.dtype(), DType::F32);
        assert_eq!(up.to_f32_vec(), vec![1.5, -2.0, 0.25]);
    }

    #[test]
    fn integers_convert_and_refuse_weight_view() {
        let t = Tensor::from_i64(vec![3], &[7, -2, 1 << 40]).unwrap();
        assert_eq!(t.to_i64_vec().unwrap(), vec![7, -2, 1 << 40]);
        assert_eq!(t.to_f32_vec()[1], -2.0);
        assert!(matches!(
            t.weight_view(),
            Err(TensorError::DType {
                dtype: DType::I64,
                ..
            })
        ));
        let f = Tensor::from_f32(vec![1], &[1.0]).unwrap();
        assert!(f.to_i64_vec().is_err());
    }

    #[test]
    fn length_and_reshape_errors() {
        assert!(matches!(
            Tensor::from_f32(vec![2, 2], &[1.0, 2.0, 3.0]),
            Err(TensorError::Length {
                expected: 16,
                found: 12,
                ..
            })
        ));
        assert!(matches!(
            Tensor::from_bytes(vec![usize::MAX, 2], DType::F32, vec![]),
            Err(TensorError::Overflow { .. })
        ));
        let t = Tensor::from_f32(vec![2, 3], &[0.0; 6]).unwrap();
        assert_eq!(t.reshape(vec![3, 2]).unwrap().shape(), &[3, 2]);
        assert!(matches!(
            t.reshape(vec![4]),
            Err(TensorError::Reshape { .. })
        ));
    }

    #[test]
    fn scalar_has_one_element() {
        let t = Tensor::from_f32(vec![], &[1.5]).unwrap();
        assert_eq!(t.rank(), 0);
        assert_eq!(t.numel(), 1);
    }

    #[test]
    fn buffer_range_is_checked() {
        let buf = Arc::new(Buffer::Owned(vec![0u8; 8]));
        assert!(Tensor::from_buffer(vec![2], DType::F32, buf.clone(), 0, 8).is_ok());
        assert!(Tensor::from_buffer(vec![2], DType::F32, buf.clone(), 4, 8).is_err());
        assert!(Tensor::from_buffer(vec![2], DType::F32, buf, usize::MAX, 8).is_err());
    }
}
