//! Weights in their stored dtype, as the CPU kernels read them: [`WeightView`] (elements)
//! and [`MatRef`] (a row-major matrix). Little-endian bytes, any alignment, so
//! memory-mapped checkpoint data is used in place.

use crate::dtype::FloatDType;
use crate::error::{check_len, KernelError};

/// Read-only elements in their stored dtype: little-endian bytes, any alignment.
#[derive(Clone, Copy, Debug)]
pub struct WeightView<'a> {
    bytes: &'a [u8],
    dtype: FloatDType,
}

impl<'a> WeightView<'a> {
    /// Wraps raw little-endian bytes; the length must be a whole number of elements.
    pub fn new(bytes: &'a [u8], dtype: FloatDType) -> Result<Self, KernelError> {
        if !bytes.len().is_multiple_of(dtype.size_bytes()) {
            return Err(KernelError::Shape {
                op: "WeightView::new",
                detail: format!(
                    "{} bytes is not a whole number of {} elements",
                    bytes.len(),
                    dtype
                ),
            });
        }
        Ok(Self { bytes, dtype })
    }

    /// Views an f32 slice.
    pub fn from_f32(data: &'a [f32]) -> Self {
        // SAFETY: f32 has no padding and any byte pattern is a valid u8.
        let bytes = unsafe {
            std::slice::from_raw_parts(data.as_ptr() as *const u8, std::mem::size_of_val(data))
        };
        Self {
            bytes,
            dtype: FloatDType::F32,
        }
    }

    /// Views a bf16 slice.
    pub fn from_bf16(data: &'a [half::bf16]) -> Self {
        // SAFETY: bf16 is a plain u16.
        let bytes = unsafe {
            std::slice::from_raw_parts(data.as_ptr() as *const u8, std::mem::size_of_val(data))
        };
        Self {
            bytes,
            dtype: FloatDType::BF16,
        }
    }

    /// Views an f16 slice.
    pub fn from_f16(data: &'a [half::f16]) -> Self {
        // SAFETY: f16 is a plain u16.
        let bytes = unsafe {
            std::slice::from_raw_parts(data.as_ptr() as *const u8, std::mem::size_of_val(data))
        };
        Self {
            bytes,
            dtype: FloatDType::F16,
        }
    }

    pub fn dtype(&self) -> FloatDType {
        self.dtype
    }

    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.bytes.len() / self.dtype.size_bytes()
    }

    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// Element `i` converted to f32. Scalar path, for references and edge handling.
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        match self.dtype {
            FloatDType::F32 => {
                let b = &self.bytes[4 * i..4 * i + 4];
                f32::from_le_bytes([b[0], b[1], b[2], b[3]])
            }
            FloatDType::BF16 => {
                let b = &self.bytes[2 * i..2 * i + 2];
                half::bf16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()
            }
            FloatDType::F16 => {
                let b = &self.bytes[2 * i..2 * i + 2];
                half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()
            }
        }
    }

    /// Converts elements `[start, start + out.len())` to f32 into `out`.
    pub fn read_into(&self, start: usize, out: &mut [f32]) {
        let n = out.len();
        match self.dtype {
            FloatDType::F32 => {
                let src = &self.bytes[4 * start..4 * (start + n)];
                for (o, b) in out.iter_mut().zip(src.chunks_exact(4)) {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
            FloatDType::BF16 => {
                let src = &self.bytes[2 * start..2 * (start + n)];
                for (o, b) in out.iter_mut().zip(src.chunks_exact(2)) {
                    *o = f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16);
                }
            }
            FloatDType::F16 => {
                let src = &self.bytes[2 * start..2 * (start + n)];
                for (o, b) in out.iter_mut().zip(src.chunks_exact(2)) {
                    *o = half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32();
                }
            }
        }
    }

    /// All elements as a new f32 vector (tests, small tensors).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.len()];
        self.read_into(0, &mut v);
        v
    }
}

/// A row-major `rows × cols` matrix in its stored dtype.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a> {
    pub data: WeightView<'a>,
    pub rows: usize,
    pub cols: usize,
}

impl<'a> MatRef<'a> {
    pub fn new(data: WeightView<'a>, rows: usize, cols: usize) -> Result<Self, KernelError> {
        check_len("MatRef::new", "data", rows * cols, data.len())?;
        Ok(Self { data, rows, cols })
    }

    /// A row-major f32 matrix.
    pub fn f32(data: &'a [f32], rows: usize, cols: usize) -> Result<Self, KernelError> {
        Self::new(WeightView::from_f32(data), rows, cols)
    }
}
