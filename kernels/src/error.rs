use thiserror::Error;

/// Misuse of a tensor: a dtype the operation cannot handle, data of the wrong length, a
/// shape that does not fit.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TensorError {
    #[error("{op}: dtype {dtype} is not supported here (needs {needs})")]
    DType {
        op: &'static str,
        dtype: crate::dtype::DType,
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
    #[error("{op}: {detail}")]
    Device { op: &'static str, detail: String },
    #[error("{op}: rows {start}..{end} of a tensor of shape {shape:?}")]
    Rows {
        op: &'static str,
        start: usize,
        end: usize,
        shape: Vec<usize>,
    },
}

/// An operand did not have the shape or length a kernel needs.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum KernelError {
    /// A buffer's length differs from what its declared shape requires.
    #[error("{op}: operand `{operand}` has {found} elements, expected {expected}")]
    Length {
        op: &'static str,
        operand: &'static str,
        expected: usize,
        found: usize,
    },
    /// Two operands disagree on a dimension, or a parameter is out of range.
    #[error("{op}: {detail}")]
    Shape { op: &'static str, detail: String },
    /// A kept-index list names an index outside the dimension it selects from.
    #[error("{op}: kept index {index} is out of range for a dimension of {dim}")]
    IndexOutOfRange {
        op: &'static str,
        index: u32,
        dim: usize,
    },
    /// A forced instruction set this CPU (or device) cannot run.
    #[error("instruction set {isa} {reason}; isa = \"auto\" picks the best this CPU has")]
    UnsupportedIsa { isa: Isa, reason: String },
    /// A compute precision this CPU or device cannot run (see [`Compute`]).
    #[error("compute = \"{compute}\" {reason}; compute = \"f32\" runs everywhere")]
    UnsupportedCompute { compute: Compute, reason: String },
    /// A view or tensor an op cannot use as that operand (not f32, read-only, elsewhere).
    #[error("{op}: operand `{operand}`: {detail}")]
    Operand {
        op: &'static str,
        operand: &'static str,
        detail: String,
    },
    /// A parameter whose dtype, shape or role does not fit how it is used.
    #[error("weight `{name}`: {detail}")]
    Weight { name: String, detail: String },
    /// A parameter read on a device it was not prepared for.
    #[error("{op}: weight `{name}` is not prepared for {device} (prepare the model's parameters once after loading)")]
    NotPrepared {
        op: &'static str,
        name: String,
        device: String,
    },
    /// No GPU adapter matched the request.
    #[error("wanted {wanted}; wgpu found: {found}")]
    NoAdapter { wanted: String, found: String },
    /// The GPU reported an error (validation, out of memory, a lost device), or a limit of
    /// the adapter was exceeded.
    #[error("{op} on the GPU: {detail}")]
    Gpu { op: &'static str, detail: String },
    #[error(transparent)]
    Tensor(#[from] TensorError),
}

use crate::{Compute, Isa};

/// Checks that `found == expected` for the named operand.
pub(crate) fn check_len(
    op: &'static str,
    operand: &'static str,
    expected: usize,
    found: usize,
) -> Result<(), KernelError> {
    if expected == found {
        Ok(())
    } else {
        Err(KernelError::Length {
            op,
            operand,
            expected,
            found,
        })
    }
}

/// Checks that every row of a row move lies inside the `total`-element, `cols`-wide
/// operand it indexes (`what`: `source` or `output`), naming the first that does not.
pub(crate) fn check_rows(
    op: &'static str,
    rows: &[usize],
    total: usize,
    cols: usize,
    what: &str,
) -> Result<(), KernelError> {
    let n = total.checked_div(cols).unwrap_or(0);
    match rows.iter().find(|&&r| r >= n) {
        Some(&r) => Err(KernelError::Shape {
            op,
            detail: format!("row {r} of a {n}-row {what}"),
        }),
        None => Ok(()),
    }
}

/// Checks that every kept index is `< dim`.
pub(crate) fn check_indices(op: &'static str, kept: &[u32], dim: usize) -> Result<(), KernelError> {
    match kept.iter().find(|&&i| i as usize >= dim) {
        Some(&index) => Err(KernelError::IndexOutOfRange { op, index, dim }),
        None => Ok(()),
    }
}
