use thiserror::Error;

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
    /// A forced instruction set is not available on this machine.
    #[error("instruction set {0} is not supported on this CPU")]
    UnsupportedIsa(Isa),
}

use crate::Isa;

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

/// Checks that every kept index is `< dim`.
pub(crate) fn check_indices(op: &'static str, kept: &[u32], dim: usize) -> Result<(), KernelError> {
    match kept.iter().find(|&&i| i as usize >= dim) {
        Some(&index) => Err(KernelError::IndexOutOfRange { op, index, dim }),
        None => Ok(()),
    }
}
