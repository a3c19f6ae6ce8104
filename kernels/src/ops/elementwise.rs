//! Elementwise ops and ops that move rows: activations, residual adds, copies, fills, the
//! column concatenation of feature sets, and the token-embedding gather.

use crate::cpu::activation::{activate as cpu_activate, Activation};
use crate::cpu::elementwise as cpu;
use crate::device::{Backend, Device};
use crate::tensor::{View, ViewMut};
use crate::weight::Weight;
use crate::wgpu::elementwise as gpu;
use crate::wgpu::GpuIn;
use crate::KernelError;

/// `x = act(x)`, in place.
pub fn activate(device: &Device, act: Activation, x: ViewMut<'_>) -> Result<(), KernelError> {
    match device.backend() {
        Backend::Wgpu(g) => gpu::activate(g, act, x.gpu_f32(g, "activate", "x")?),
        Backend::Cpu(c) => {
            cpu_activate(&c.cpu, act, x.host_f32("activate", "x")?);
            Ok(())
        }
    }
}

/// `x += y` (a residual).
pub fn add(device: &Device, x: ViewMut<'_>, y: View<'_>) -> Result<(), KernelError> {
    const OP: &str = "add";
    match device.backend() {
        Backend::Wgpu(g) => {
            let xs = x.gpu_f32(g, OP, "x")?;
            gpu::add(g, xs, &y.gpu_f32(g, OP, "y")?)
        }
        Backend::Cpu(_) => cpu::add(x.host_f32(OP, "x")?, y.host_f32(OP, "y")?),
    }
}

/// `x[r, c] += scale[c] · y[r, c]` (LayerScale on a residual branch; `scale` has one value
/// per column).
pub fn add_scaled(
    device: &Device,
    x: ViewMut<'_>,
    y: View<'_>,
    scale: &Weight,
) -> Result<(), KernelError> {
    const OP: &str = "add_scaled";
    match device.backend() {
        Backend::Wgpu(g) => {
            let s = GpuIn::of_weight(scale.gpu_values(g, OP)?);
            if s.len != x.cols() {
                return Err(KernelError::Length {
                    op: OP,
                    operand: "scale",
                    expected: x.cols(),
                    found: s.len,
                });
            }
            let xs = x.gpu_f32(g, OP, "x")?;
            gpu::add_scaled(g, xs, &y.gpu_f32(g, OP, "y")?, &s)
        }
        Backend::Cpu(_) => {
            let s = scale.cpu_f32(OP)?;
            if s.len() != x.cols() {
                return Err(KernelError::Length {
                    op: OP,
                    operand: "scale",
                    expected: x.cols(),
                    found: s.len(),
                });
            }
            cpu::add_scaled(x.host_f32(OP, "x")?, y.host_f32(OP, "y")?, s)
        }
    }
}

/// `x += w`, elementwise over the same number of values (a position embedding).
pub fn add_values(device: &Device, x: ViewMut<'_>, w: &Weight) -> Result<(), KernelError> {
    const OP: &str = "add_values";
    match device.backend() {
        Backend::Wgpu(g) => {
            let xs = x.gpu_f32(g, OP, "x")?;
            gpu::add(g, xs, &GpuIn::of_weight(w.gpu_values(g, OP)?))
        }
        Backend::Cpu(_) => cpu::add(x.host_f32(OP, "x")?, w.cpu_f32(OP)?),
    }
}

/// `y += alpha · x`.
pub fn axpy(device: &Device, alpha: f32, x: View<'_>, y: ViewMut<'_>) -> Result<(), KernelError> {
    const OP: &str = "axpy";
    match device.backend() {
        Backend::Wgpu(g) => {
            let xs = x.gpu_f32(g, OP, "x")?;
            gpu::axpy(g, alpha, &xs, y.gpu_f32(g, OP, "y")?)
        }
        Backend::Cpu(_) => cpu::axpy(alpha, x.host_f32(OP, "x")?, y.host_f32(OP, "y")?),
    }
}

/// `x = alpha · x`.
pub fn scale(device: &Device, x: ViewMut<'_>, alpha: f32) -> Result<(), KernelError> {
    match device.backend() {
        Backend::Wgpu(g) => gpu::scale(g, x.gpu_f32(g, "scale", "x")?, alpha),
        Backend::Cpu(_) => {
            cpu::scale(x.host_f32("scale", "x")?, alpha);
            Ok(())
        }
    }
}

/// `dst = src` (same number of elements).
pub fn copy(device: &Device, src: View<'_>, dst: ViewMut<'_>) -> Result<(), KernelError> {
    const OP: &str = "copy";
    match device.backend() {
        Backend::Wgpu(g) => {
            let s = src.gpu_f32(g, OP, "src")?;
            gpu::copy(g, &s, dst.gpu_f32(g, OP, "dst")?)
        }
        Backend::Cpu(_) => cpu::copy(src.host_f32(OP, "src")?, dst.host_f32(OP, "dst")?),
    }
}

/// `dst = w` (learned tokens copied into rows of a sequence).
pub fn copy_values(device: &Device, w: &Weight, dst: ViewMut<'_>) -> Result<(), KernelError> {
    const OP: &str = "copy_values";
    match device.backend() {
        Backend::Wgpu(g) => {
            let s = GpuIn::of_weight(w.gpu_values(g, OP)?);
            gpu::copy(g, &s, dst.gpu_f32(g, OP, "dst")?)
        }
        Backend::Cpu(_) => cpu::copy(w.cpu_f32(OP)?, dst.host_f32(OP, "dst")?),
    }
}

/// Row `i` of `out` is row `rows[i]` of `src` (the same width): a sequence shortened to
/// the tokens it keeps.
pub fn select_rows(
    device: &Device,
    src: View<'_>,
    rows: &[usize],
    out: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "select_rows";
    let cols = same_width(OP, &src, &out)?;
    match device.backend() {
        Backend::Wgpu(g) => {
            let s = src.gpu_f32(g, OP, "src")?;
            gpu::select_rows(g, &s, cols, rows, out.gpu_f32(g, OP, "out")?)
        }
        Backend::Cpu(_) => cpu::select_rows(
            src.host_f32(OP, "src")?,
            cols,
            rows,
            out.host_f32(OP, "out")?,
        ),
    }
}

/// Row `rows[i]` of `out` becomes row `i` of `src` (the same width); the other rows keep
/// their values: the recomputed tokens' keys and values written into a whole sequence's.
pub fn scatter_rows(
    device: &Device,
    src: View<'_>,
    rows: &[usize],
    out: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "scatter_rows";
    let cols = same_width(OP, &src, &out)?;
    match device.backend() {
        Backend::Wgpu(g) => {
            let s = src.gpu_f32(g, OP, "src")?;
            gpu::scatter_rows(g, &s, cols, rows, out.gpu_f32(g, OP, "out")?)
        }
        Backend::Cpu(_) => cpu::scatter_rows(
            src.host_f32(OP, "src")?,
            cols,
            rows,
            out.host_f32(OP, "out")?,
        ),
    }
}

/// The common width of a row move's source and output.
fn same_width(op: &'static str, src: &View<'_>, out: &ViewMut<'_>) -> Result<usize, KernelError> {
    if src.cols() != out.cols() {
        return Err(KernelError::Shape {
            op,
            detail: format!(
                "{} source columns, {} output columns",
                src.cols(),
                out.cols()
            ),
        });
    }
    Ok(src.cols())
}

/// Every element of `x` set to `value`.
pub fn fill(device: &Device, x: ViewMut<'_>, value: f32) -> Result<(), KernelError> {
    match device.backend() {
        Backend::Wgpu(g) => gpu::fill(g, x.gpu_f32(g, "fill", "x")?, value),
        Backend::Cpu(_) => {
            x.host_f32("fill", "x")?.fill(value);
            Ok(())
        }
    }
}

/// Row `r` of `out` is row `r` of every part side by side (`torch.cat(parts, dim=-1)`);
/// the parts have `out`'s row count.
pub fn concat_cols(
    device: &Device,
    parts: &[View<'_>],
    out: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "concat_cols";
    match device.backend() {
        Backend::Wgpu(g) => {
            let rows = out.row_count();
            let mut resolved = Vec::with_capacity(parts.len());
            for p in parts {
                if p.row_count() != rows {
                    return Err(KernelError::Shape {
                        op: OP,
                        detail: format!("a part of {} rows for an output of {rows}", p.row_count()),
                    });
                }
                resolved.push((p.gpu_f32(g, OP, "part")?, p.cols()));
            }
            gpu::concat_cols(g, &resolved, out.gpu_f32(g, OP, "out")?)
        }
        Backend::Cpu(_) => {
            let rows = out.row_count();
            let mut host = Vec::with_capacity(parts.len());
            for p in parts {
                if p.row_count() != rows {
                    return Err(KernelError::Shape {
                        op: OP,
                        detail: format!("a part of {} rows for an output of {rows}", p.row_count()),
                    });
                }
                host.push((p.host_f32(OP, "part")?, p.cols()));
            }
            cpu::concat_cols(&host, out.host_f32(OP, "out")?)
        }
    }
}

/// Row `i` of `out` is row `ids[i]` of the [`Role::Table`](crate::Role::Table) `table`,
/// converted to f32 and multiplied by `scale` when given. An id outside the table is an
/// error naming it.
pub fn embedding(
    device: &Device,
    table: &Weight,
    ids: &[i64],
    scale: Option<f32>,
    out: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "embedding";
    match device.backend() {
        Backend::Wgpu(g) => {
            let (_, cols) = table.dims();
            let t = table.gpu_form(g, OP)?;
            gpu::embedding(g, t, cols, ids, scale, out.gpu_f32(g, OP, "out")?)
        }
        Backend::Cpu(_) => {
            let (_, cols) = table.dims();
            cpu::gather_rows(
                table.cpu_view(OP)?,
                cols,
                ids,
                scale,
                out.host_f32(OP, "out")?,
            )
        }
    }
}
