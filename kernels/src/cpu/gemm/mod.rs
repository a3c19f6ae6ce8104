//! Packed GEMM `Y[M × N] = X[M × K] · Wᵀ (+ bias)` with f32 accumulation.
//!
//! X is f32 row-major. W is read in its stored dtype (f32, bf16, f16; any alignment) and
//! converted to f32 while its panels are packed. Structured sparsity is applied while
//! packing too, so a pruned layer never copies its weights:
//! - [`WeightOperand::RowMajor`]: W as stored by `nn.Linear` (`N × K`, row-major), with an
//!   optional list of kept output rows (gate/up/q/k/v pruning). Y has one column per kept
//!   row, in list order; the bias is gathered with the same indices.
//! - [`WeightOperand::Transposed`]: Wᵀ stored row-major `K × N` (down/o projections,
//!   transposed once at load with [`transpose`]), with an optional list of kept input
//!   channels (down/o pruning). X then holds only the kept channels, in list order.
//!
//! [`gemm_shared_input`] runs several products of one `X` (q, k and v) as one call where
//! that saves packing `X` and a fork and join per product, with the same bits.
//!
//! The instruction set is the one of the [`Cpu`] context: AVX-512F, AVX2+FMA or portable.

pub(crate) mod avx2;
pub(crate) mod avx512;
mod avx512_bf16;
mod blocking;
pub(crate) mod driver;
mod epilogue;
mod gated;
pub(crate) mod microkernel;
mod pack;
pub(crate) mod packed;
mod portable;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_bf16;
mod tile;

use crate::cpu::Cpu;
use crate::error::{check_indices, check_len};
use crate::{FloatDType, KernelError, MatRef, WeightView};

use driver::{BSource, Epilogue, Problem};
pub use epilogue::GateActivation;
pub use gated::{gated_mlp, gated_mlp_packed, mlp_block, MlpWeights};
pub use packed::{gemm_packed, PackedWeight};

/// The weight operand of [`gemm`], in one of its two storage forms.
#[derive(Clone, Copy, Debug)]
pub enum WeightOperand<'a> {
    /// `w` is `N × K` row-major; `kept_rows` selects output rows (Y has `kept.len()`
    /// columns, column `c` is row `kept[c]` of `w`). Indices may repeat or be unsorted.
    RowMajor {
        w: MatRef<'a>,
        kept_rows: Option<&'a [u32]>,
    },
    /// `wt` is Wᵀ, `K × N` row-major; `kept_cols` selects input channels (X has
    /// `kept.len()` columns, X's column `i` multiplies row `kept[i]` of `wt`).
    Transposed {
        wt: MatRef<'a>,
        kept_cols: Option<&'a [u32]>,
    },
}

impl<'a> WeightOperand<'a> {
    /// Dense row-major `N × K` weight.
    pub fn row_major(w: MatRef<'a>) -> Self {
        Self::RowMajor { w, kept_rows: None }
    }

    /// Dense transposed (`K × N`) weight.
    pub fn transposed(wt: MatRef<'a>) -> Self {
        Self::Transposed {
            wt,
            kept_cols: None,
        }
    }

    /// The driver's view of it, after checking the matrix and the kept indices.
    pub(crate) fn source(self, op: &'static str) -> Result<BSource<'a>, KernelError> {
        Ok(match self {
            Self::RowMajor { w, kept_rows } => {
                check_mat(op, "w", &w)?;
                if let Some(kept) = kept_rows {
                    check_indices(op, kept, w.rows)?;
                }
                BSource::Rows { w, kept: kept_rows }
            }
            Self::Transposed { wt, kept_cols } => {
                check_mat(op, "wt", &wt)?;
                if let Some(kept) = kept_cols {
                    check_indices(op, kept, wt.rows)?;
                }
                BSource::KRows {
                    wt,
                    kept: kept_cols,
                }
            }
        })
    }

    /// `(k, n)`: columns X must have and columns Y will have.
    pub fn dims(&self) -> (usize, usize) {
        match *self {
            Self::RowMajor { w, kept_rows } => (w.cols, kept_rows.map_or(w.rows, <[u32]>::len)),
            Self::Transposed { wt, kept_cols } => {
                (kept_cols.map_or(wt.rows, <[u32]>::len), wt.cols)
            }
        }
    }
}

/// Checks that a `MatRef` (whose fields are public) is self-consistent.
pub(crate) fn check_mat(
    op: &'static str,
    name: &'static str,
    w: &MatRef<'_>,
) -> Result<(), KernelError> {
    let need = w
        .rows
        .checked_mul(w.cols)
        .ok_or_else(|| KernelError::Shape {
            op,
            detail: format!("`{name}` shape {}×{} overflows", w.rows, w.cols),
        })?;
    check_len(op, name, need, w.data.len())
}

/// Validated shapes of a gated MLP: `(k, c)` = (hidden size, output channels).
pub(crate) fn check_gated(
    op: &'static str,
    x: &[f32],
    m: usize,
    gate: &MatRef<'_>,
    up: &MatRef<'_>,
    kept: Option<&[u32]>,
) -> Result<(usize, usize), KernelError> {
    check_mat(op, "gate", gate)?;
    check_mat(op, "up", up)?;
    if gate.rows != up.rows || gate.cols != up.cols {
        return Err(KernelError::Shape {
            op,
            detail: format!(
                "gate is {}×{} but up is {}×{}",
                gate.rows, gate.cols, up.rows, up.cols
            ),
        });
    }
    if let Some(kept) = kept {
        check_indices(op, kept, gate.rows)?;
    }
    let k = gate.cols;
    check_len(op, "x", checked_area(op, m, k)?, x.len())?;
    Ok((k, kept.map_or(gate.rows, <[u32]>::len)))
}

/// `rows · cols`, or a shape error on overflow.
pub(crate) fn checked_area(
    op: &'static str,
    rows: usize,
    cols: usize,
) -> Result<usize, KernelError> {
    rows.checked_mul(cols).ok_or_else(|| KernelError::Shape {
        op,
        detail: format!("{rows}×{cols} overflows"),
    })
}

/// `y[m × n] = x[m × k] · Wᵀ (+ bias)`, overwriting `y`.
///
/// `(k, n)` are [`WeightOperand::dims`]. `bias`, when given, has one entry per stored
/// output feature (`w.rows` for `RowMajor`, gathered through `kept_rows`; `wt.cols` for
/// `Transposed`). Every length and kept index is checked; nothing panics on bad shapes.
pub fn gemm(
    cpu: &Cpu,
    x: &[f32],
    m: usize,
    w: WeightOperand<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    GemmProduct::new("gemm", x, m, w, bias, y)?.run(cpu);
    Ok(())
}

/// A product's bias: one value per stored output feature (`entries`), gathered through
/// `kept` where output rows are kept.
struct ProductBias<'a> {
    values: &'a [f32],
    entries: usize,
    kept: Option<&'a [u32]>,
}

/// One product `y = x · Wᵀ (+ bias)`, checked, for [`gemm_shared_input`].
pub struct GemmProduct<'a> {
    prob: Problem<'a>,
    y: &'a mut [f32],
}

impl<'a> GemmProduct<'a> {
    /// The product [`gemm`] computes, its lengths and kept indices checked (errors name
    /// `op`).
    pub fn new(
        op: &'static str,
        x: &'a [f32],
        m: usize,
        w: WeightOperand<'a>,
        bias: Option<&'a [f32]>,
        y: &'a mut [f32],
    ) -> Result<Self, KernelError> {
        let (k, n) = w.dims();
        let b = w.source(op)?;
        let (full_n, bias_kept) = match w {
            WeightOperand::RowMajor { w, kept_rows } => (w.rows, kept_rows),
            WeightOperand::Transposed { wt, .. } => (wt.cols, None),
        };
        let bias = bias.map(|values| ProductBias {
            values,
            entries: full_n,
            kept: bias_kept,
        });
        Self::checked(op, x, m, (k, n), b, bias, y)
    }

    /// `y[m × n] = x[m × k] · B (+ bias)` once the lengths check.
    fn checked(
        op: &'static str,
        x: &'a [f32],
        m: usize,
        (k, n): (usize, usize),
        b: driver::BSource<'a>,
        bias: Option<ProductBias<'a>>,
        y: &'a mut [f32],
    ) -> Result<Self, KernelError> {
        check_len(op, "x", checked_area(op, m, k)?, x.len())?;
        check_len(op, "y", checked_area(op, m, n)?, y.len())?;
        if let Some(b) = &bias {
            check_len(op, "bias", b.entries, b.values.len())?;
        }
        let epi = Epilogue::Store {
            bias: bias.as_ref().map(|b| b.values),
            bias_kept: bias.and_then(|b| b.kept),
        };
        let prob = Problem {
            x,
            m,
            k,
            b,
            ncols: n,
            epi,
        };
        Ok(Self { prob, y })
    }

    /// Computes the product on `cpu`'s threads.
    pub fn run(self, cpu: &Cpu) {
        driver::execute(cpu, &self.prob, self.y);
    }
}

/// Several products of one input `x` (the q, k and v projections of an attention layer),
/// bit for bit what [`gemm`] gives for each. Where the threads would split each product's
/// panels over an A packed once, all of them run as one call: A is packed once for all,
/// and one fork and join splits the panels of every product (see
/// `driver::execute_shared_input`).
pub fn gemm_shared_input(cpu: &Cpu, products: Vec<GemmProduct<'_>>) -> Result<(), KernelError> {
    const OP: &str = "gemm_shared_input";
    if let Some(first) = products.first() {
        let (x, m) = (first.prob.x, first.prob.m);
        if let Some(i) = products
            .iter()
            .position(|p| p.prob.m != m || !std::ptr::eq(p.prob.x, x))
        {
            return Err(KernelError::Shape {
                op: OP,
                detail: format!("product {i} reads another input than product 0"),
            });
        }
    }
    if products.len() == 1 {
        products.into_iter().for_each(|p| p.run(cpu));
        return Ok(());
    }
    let (probs, ys): (Vec<_>, Vec<_>) = products.into_iter().map(|p| (p.prob, p.y)).unzip();
    driver::execute_shared_input(cpu, &probs, ys);
    Ok(())
}

/// A row-major matrix that owns its elements, in their stored dtype.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OwnedMat {
    pub dtype: FloatDType,
    pub rows: usize,
    pub cols: usize,
    /// Little-endian elements, `rows · cols · dtype.size_bytes()` bytes.
    pub bytes: Vec<u8>,
}

impl OwnedMat {
    /// Borrows it as a [`MatRef`].
    pub fn as_mat(&self) -> MatRef<'_> {
        MatRef {
            data: WeightView::new(&self.bytes, self.dtype)
                .expect("OwnedMat holds whole elements by construction"),
            rows: self.rows,
            cols: self.cols,
        }
    }
}

/// Transposes `w` (`rows × cols`) into an owned `cols × rows` matrix of the same dtype,
/// without converting elements: what loaders do once for the down/o projections so that
/// [`WeightOperand::Transposed`] can gather kept input channels as contiguous rows.
pub fn transpose(w: MatRef<'_>) -> Result<OwnedMat, KernelError> {
    check_mat("transpose", "w", &w)?;
    let sz = w.data.dtype().size_bytes();
    let src = w.data.bytes();
    let (r, c) = (w.rows, w.cols);
    let mut bytes = vec![0u8; src.len()];
    // 32 × 32 element blocks keep both the read and the write side in cache.
    const B: usize = 32;
    for i0 in (0..r).step_by(B) {
        for j0 in (0..c).step_by(B) {
            for i in i0..(i0 + B).min(r) {
                for j in j0..(j0 + B).min(c) {
                    let s = (i * c + j) * sz;
                    let d = (j * r + i) * sz;
                    bytes[d..d + sz].copy_from_slice(&src[s..s + sz]);
                }
            }
        }
    }
    Ok(OwnedMat {
        dtype: w.data.dtype(),
        rows: c,
        cols: r,
        bytes,
    })
}
