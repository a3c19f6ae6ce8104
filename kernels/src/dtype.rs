//! Element types: [`DType`], what a tensor stores, and [`FloatDType`], the float dtypes the
//! kernels read weights in.

use std::fmt;

/// Storage dtype of a weight operand. Computation is always f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FloatDType {
    F32,
    BF16,
    F16,
}

impl FloatDType {
    /// Bytes per element.
    pub const fn size_bytes(self) -> usize {
        match self {
            FloatDType::F32 => 4,
            FloatDType::BF16 | FloatDType::F16 => 2,
        }
    }

    /// The safetensors / PyTorch spelling.
    pub const fn name(self) -> &'static str {
        match self {
            FloatDType::F32 => "F32",
            FloatDType::BF16 => "BF16",
            FloatDType::F16 => "F16",
        }
    }
}

impl std::fmt::Display for FloatDType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Element type of a tensor, as stored.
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
