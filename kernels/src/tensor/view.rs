//! [`View`] and [`ViewMut`]: a `rows × cols` row-major f32 region that an op reads or
//! writes — a tensor, some of its rows, or host memory the caller owns (an engine's energy
//! buffers, a preprocessed image). Building one never fails; the op that resolves it checks
//! that the data is f32, writable and where the device can reach it, and names the operand
//! when it is not.

use std::ops::Range;
use std::sync::Arc;

use super::{Storage, Tensor, TensorError};
use crate::wgpu::{Gpu, GpuIn, GpuOut, GpuTensor};
use crate::KernelError;

#[derive(Clone, Copy)]
enum Src<'a> {
    Tensor(&'a Tensor),
    Host(&'a [f32]),
}

/// A read-only `rows × cols` f32 region (see the module docs).
#[derive(Clone, Copy)]
pub struct View<'a> {
    src: Src<'a>,
    /// First element, in f32 elements from the start of the source.
    offset: usize,
    rows: usize,
    cols: usize,
}

enum SrcMut<'a> {
    Tensor(&'a mut Tensor),
    Host(&'a mut [f32]),
}

/// A writable `rows × cols` f32 region (see the module docs).
pub struct ViewMut<'a> {
    src: SrcMut<'a>,
    offset: usize,
    rows: usize,
    cols: usize,
}

fn host_dims(len: usize, cols: usize) -> Result<usize, TensorError> {
    if cols == 0 || !len.is_multiple_of(cols) {
        return Err(TensorError::Length {
            op: "View::host",
            shape: vec![len / cols.max(1), cols],
            expected: 4 * (len / cols.max(1)) * cols,
            found: 4 * len,
        });
    }
    Ok(len / cols)
}

fn sub_rows(
    rows: usize,
    cols: usize,
    offset: usize,
    r: &Range<usize>,
) -> Result<usize, TensorError> {
    if r.start > r.end || r.end > rows {
        return Err(TensorError::Rows {
            op: "View::rows",
            start: r.start,
            end: r.end,
            shape: vec![rows, cols],
        });
    }
    Ok(offset + r.start * cols)
}

fn check_reshape(rows: usize, cols: usize, new: (usize, usize)) -> Result<(), TensorError> {
    if new.0.checked_mul(new.1) != Some(rows * cols) {
        return Err(TensorError::Reshape {
            from: vec![rows, cols],
            from_numel: rows * cols,
            to: vec![new.0, new.1],
            to_numel: new.0.saturating_mul(new.1),
        });
    }
    Ok(())
}

/// An unresolvable operand of `op`.
fn bad(op: &'static str, operand: &'static str, detail: String) -> KernelError {
    KernelError::Operand {
        op,
        operand,
        detail,
    }
}

/// Why a writable view has no region in host memory.
enum NoHostRegion {
    Gpu,
    ReadOnly,
    Stale {
        start: usize,
        end: usize,
        len: usize,
    },
}

impl std::fmt::Display for NoHostRegion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            // Ops name their own remedy (`on_gpu`); this is what a host-only split says.
            NoHostRegion::Gpu => {
                f.write_str("a view of a GPU tensor, whose rows split only in host memory")
            }
            NoHostRegion::ReadOnly => {
                f.write_str("a read-only tensor (checkpoint data) where an output is needed")
            }
            NoHostRegion::Stale { start, end, len } => {
                write!(
                    f,
                    "elements {start}..{end} of a buffer of {len} (a stale view)"
                )
            }
        }
    }
}

/// A GPU tensor given to an op of a host device.
fn on_gpu(op: &'static str, operand: &'static str) -> KernelError {
    bad(
        op,
        operand,
        "a tensor in GPU memory where the op runs on the CPU (move it with Tensor::to_device)"
            .into(),
    )
}

/// Checks that a GPU tensor lives on the device the op runs on.
fn same_gpu(
    t: &GpuTensor,
    gpu: &Arc<Gpu>,
    op: &'static str,
    operand: &'static str,
) -> Result<(), KernelError> {
    if Arc::ptr_eq(&t.gpu, gpu) {
        Ok(())
    } else {
        Err(bad(op, operand, "a tensor of another GPU device".into()))
    }
}

/// The elements `offset .. offset + len` of a source of `available` elements.
fn check_range(
    op: &'static str,
    operand: &'static str,
    offset: usize,
    len: usize,
    available: usize,
) -> Result<(), KernelError> {
    if offset + len <= available {
        Ok(())
    } else {
        Err(bad(
            op,
            operand,
            format!(
                "elements {offset}..{} of a buffer of {available} (a stale view)",
                offset + len
            ),
        ))
    }
}

impl<'a> View<'a> {
    pub(super) fn of_tensor(t: &'a Tensor, rows: usize, cols: usize) -> Self {
        View {
            src: Src::Tensor(t),
            offset: 0,
            rows,
            cols,
        }
    }

    /// Host memory the caller owns, `data.len() / cols` rows of `cols`.
    pub fn host(data: &'a [f32], cols: usize) -> Result<Self, TensorError> {
        Ok(View {
            src: Src::Host(data),
            offset: 0,
            rows: host_dims(data.len(), cols)?,
            cols,
        })
    }

    /// Rows `r` of this region.
    pub fn rows(self, r: Range<usize>) -> Result<Self, TensorError> {
        let offset = sub_rows(self.rows, self.cols, self.offset, &r)?;
        Ok(View {
            offset,
            rows: r.len(),
            ..self
        })
    }

    /// The same elements as `rows × cols` (the region is contiguous).
    pub fn reshape(self, rows: usize, cols: usize) -> Result<Self, TensorError> {
        check_reshape(self.rows, self.cols, (rows, cols))?;
        Ok(View { rows, cols, ..self })
    }

    /// `(rows, cols)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    pub fn row_count(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Elements in the region.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A host copy of the region's elements, row-major (a read-back for traces and
    /// dumps, not for hot paths; a GPU tensor's region is read back).
    pub fn to_f32_vec(self) -> Result<Vec<f32>, KernelError> {
        if let Src::Tensor(t) = self.src {
            if let Storage::Gpu(g) = t.storage() {
                let len = self.rows * self.cols;
                check_range("View::to_f32_vec", "view", self.offset, len, g.len)?;
                return g.read(self.offset..self.offset + len);
            }
        }
        Ok(self.host_f32("View::to_f32_vec", "view")?.to_vec())
    }

    /// The region's elements in host memory, for a host backend; `op` and `operand` name it
    /// in the error when its data is not f32 host memory.
    pub(crate) fn host_f32(
        self,
        op: &'static str,
        operand: &'static str,
    ) -> Result<&'a [f32], KernelError> {
        let data: &'a [f32] = match self.src {
            Src::Host(d) => d,
            Src::Tensor(t) => match t.storage() {
                Storage::F32(v) => v,
                Storage::Gpu(_) => return Err(on_gpu(op, operand)),
                Storage::Shared { .. } => {
                    let bytes = t.bytes().map_err(|e| bad(op, operand, e.to_string()))?;
                    if t.dtype() != super::DType::F32 {
                        return Err(bad(
                            op,
                            operand,
                            format!("a {} tensor where f32 data is needed", t.dtype()),
                        ));
                    }
                    if !(bytes.as_ptr() as usize).is_multiple_of(4) {
                        return Err(bad(
                            op,
                            operand,
                            "f32 data at an unaligned address (copy it with Tensor::to_f32)".into(),
                        ));
                    }
                    // SAFETY: 4-aligned, initialized bytes of whole f32 elements (the
                    // tensor's length is a whole number of elements by construction).
                    unsafe {
                        std::slice::from_raw_parts(bytes.as_ptr() as *const f32, bytes.len() / 4)
                    }
                }
            },
        };
        let end = self.offset + self.rows * self.cols;
        data.get(self.offset..end).ok_or_else(|| {
            bad(
                op,
                operand,
                format!(
                    "elements {}..{end} of a buffer of {} (a stale view)",
                    self.offset,
                    data.len()
                ),
            )
        })
    }
}

impl View<'_> {
    /// The region as a GPU operand of an op on `gpu`: a GPU tensor in place, host data
    /// uploaded for the op.
    pub(crate) fn gpu_f32(
        self,
        gpu: &Arc<Gpu>,
        op: &'static str,
        operand: &'static str,
    ) -> Result<GpuIn, KernelError> {
        let len = self.rows * self.cols;
        if let Src::Tensor(t) = self.src {
            if let Storage::Gpu(g) = t.storage() {
                same_gpu(g, gpu, op, operand)?;
                check_range(op, operand, self.offset, len, g.len)?;
                return Ok(GpuIn::region(&g.buffer, self.offset, len));
            }
        }
        GpuIn::upload(gpu, self.host_f32(op, operand)?)
    }
}

impl<'a> ViewMut<'a> {
    /// The region as a written GPU operand of an op on `gpu`: a GPU tensor in place; host
    /// memory is uploaded and read back by [`GpuOut::finish`].
    pub(crate) fn gpu_f32(
        self,
        gpu: &Arc<Gpu>,
        op: &'static str,
        operand: &'static str,
    ) -> Result<GpuOut<'a>, KernelError> {
        let (offset, len) = (self.offset, self.rows * self.cols);
        if let SrcMut::Tensor(t) = &self.src {
            if let Storage::Gpu(g) = t.storage() {
                same_gpu(g, gpu, op, operand)?;
                check_range(op, operand, offset, len, g.len)?;
                return Ok(GpuOut::device(g.buffer.clone(), offset, len));
            }
        }
        GpuOut::host(gpu, self.host_f32(op, operand)?)
    }
}

impl<'a> ViewMut<'a> {
    pub(super) fn of_tensor(t: &'a mut Tensor, rows: usize, cols: usize) -> Self {
        ViewMut {
            src: SrcMut::Tensor(t),
            offset: 0,
            rows,
            cols,
        }
    }

    /// Host memory the caller owns, `data.len() / cols` rows of `cols`.
    pub fn host(data: &'a mut [f32], cols: usize) -> Result<Self, TensorError> {
        let rows = host_dims(data.len(), cols)?;
        Ok(ViewMut {
            src: SrcMut::Host(data),
            offset: 0,
            rows,
            cols,
        })
    }

    /// Rows `r` of this region.
    pub fn rows(self, r: Range<usize>) -> Result<Self, TensorError> {
        let offset = sub_rows(self.rows, self.cols, self.offset, &r)?;
        Ok(ViewMut {
            offset,
            rows: r.len(),
            ..self
        })
    }

    /// The same elements as `rows × cols` (the region is contiguous).
    pub fn reshape(self, rows: usize, cols: usize) -> Result<Self, TensorError> {
        check_reshape(self.rows, self.cols, (rows, cols))?;
        Ok(ViewMut { rows, cols, ..self })
    }

    /// Rows `..row` and rows `row..` of this region as two views that can be written at
    /// the same time (by two threads, as `slice::split_at_mut` gives). Host memory only:
    /// the halves are host views, so a view of a GPU tensor or of read-only checkpoint
    /// data is an error that says so.
    pub fn split_rows_at(self, row: usize) -> Result<(Self, Self), TensorError> {
        const OP: &str = "ViewMut::split_rows_at";
        let (rows, cols) = (self.rows, self.cols);
        if row > rows {
            return Err(TensorError::Rows {
                op: OP,
                start: row,
                end: row,
                shape: vec![rows, cols],
            });
        }
        let region = self.host_region().map_err(|e| TensorError::Device {
            op: OP,
            detail: e.to_string(),
        })?;
        let (top, bottom) = region.split_at_mut(row * cols);
        let host = |d: &'a mut [f32], rows: usize| ViewMut {
            src: SrcMut::Host(d),
            offset: 0,
            rows,
            cols,
        };
        Ok((host(top, row), host(bottom, rows - row)))
    }

    /// A shorter-lived view of the same region (to pass it to an op and keep this one).
    pub fn reborrow(&mut self) -> ViewMut<'_> {
        ViewMut {
            src: match &mut self.src {
                SrcMut::Tensor(t) => SrcMut::Tensor(t),
                SrcMut::Host(d) => SrcMut::Host(d),
            },
            offset: self.offset,
            rows: self.rows,
            cols: self.cols,
        }
    }

    /// The region, read-only.
    pub fn as_view(&self) -> View<'_> {
        View {
            src: match &self.src {
                SrcMut::Tensor(t) => Src::Tensor(t),
                SrcMut::Host(d) => Src::Host(d),
            },
            offset: self.offset,
            rows: self.rows,
            cols: self.cols,
        }
    }

    /// `(rows, cols)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    pub fn row_count(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The region's elements in host memory, writable, for a host backend.
    pub(crate) fn host_f32(
        self,
        op: &'static str,
        operand: &'static str,
    ) -> Result<&'a mut [f32], KernelError> {
        self.host_region().map_err(|e| match e {
            NoHostRegion::Gpu => on_gpu(op, operand),
            e => bad(op, operand, e.to_string()),
        })
    }

    /// The region's elements in host memory, or why it has none.
    fn host_region(self) -> Result<&'a mut [f32], NoHostRegion> {
        let data: &'a mut [f32] = match self.src {
            SrcMut::Host(d) => d,
            SrcMut::Tensor(t) => match t.storage_mut() {
                Storage::F32(v) => v,
                Storage::Gpu(_) => return Err(NoHostRegion::Gpu),
                Storage::Shared { .. } => return Err(NoHostRegion::ReadOnly),
            },
        };
        let (start, end, len) = (self.offset, self.offset + self.rows * self.cols, data.len());
        data.get_mut(start..end)
            .ok_or(NoHostRegion::Stale { start, end, len })
    }
}
