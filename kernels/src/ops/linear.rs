//! GEMM ops: `y = x·Wᵀ (+ b)` with kept rows or channels, and the fused gated MLP.

use super::host_indices;
use crate::cpu::gemm::{gated_mlp as cpu_gated_mlp, gated_mlp_packed, gemm_shared_input};
use crate::cpu::gemm::{GateActivation, GemmProduct, WeightOperand};
use crate::cpu::Cpu;
use crate::device::{Backend, Device};
use crate::error::check_len;
use crate::indices::Indices;
use crate::tensor::{View, ViewMut};
use crate::weight::{GateUp, Role, Weight};
use crate::wgpu::{self as gpu, GemmWeight, Kept};
use crate::KernelError;

fn not_a_gemm_operand(w: &Weight, role: Role) -> KernelError {
    KernelError::Weight {
        name: crate::weight::Param::name(w).to_string(),
        detail: format!("a {role:?} weight is not a GEMM operand"),
    }
}

/// `y[m × n] = x[m × k] · Wᵀ (+ bias)`, overwriting `y` (`m` = rows of `x`).
///
/// For a [`Role::Linear`] weight `[N, K]`, `kept` selects output rows: `y` has one column
/// per kept row, in list order, and the bias (`N` values) is gathered with them. For a
/// [`Role::LinearTransposed`] weight (`[K, N]` as stored), `kept` selects input channels:
/// `x` holds only those, in list order. A weight packed for this device runs from its
/// panels when nothing is kept.
pub fn linear(
    device: &Device,
    x: View<'_>,
    w: &Weight,
    bias: Option<&Weight>,
    kept: Option<&Indices>,
    y: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "linear";
    match device.backend() {
        Backend::Wgpu(g) => {
            let (rows, cols) = w.dims();
            let transposed = match w.role() {
                Role::Linear => false,
                Role::LinearTransposed => true,
                role => return Err(not_a_gemm_operand(w, role)),
            };
            let gw = GemmWeight {
                w: w.gpu_form(g, OP)?,
                rows,
                cols,
                transposed,
            };
            let bias = bias.map(|b| b.gpu_values(g, OP)).transpose()?;
            let kept = kept
                .map(|k| {
                    Ok::<_, KernelError>(Kept {
                        host: k.host(),
                        device: k.gpu(g, OP)?,
                    })
                })
                .transpose()?;
            let m = x.row_count();
            let xs = x.gpu_f32(g, OP, "x")?;
            let ys = y.gpu_f32(g, OP, "y")?;
            gpu::linear(g, &xs, m, gw, bias, kept, ys)
        }
        Backend::Cpu(c) => {
            let xs = x.host_f32(OP, "x")?;
            cpu_product(OP, &c.cpu, xs, x.row_count(), w, bias, kept, y)?.run(&c.cpu);
            Ok(())
        }
    }
}

/// The CPU product of [`linear`]: from the weight's panels when it is packed for `cpu`
/// and nothing is kept, else from its stored matrix with the kept indices.
#[allow(clippy::too_many_arguments)]
fn cpu_product<'a>(
    op: &'static str,
    cpu: &Cpu,
    xs: &'a [f32],
    m: usize,
    w: &'a Weight,
    bias: Option<&'a Weight>,
    kept: Option<&'a Indices>,
    y: ViewMut<'a>,
) -> Result<GemmProduct<'a>, KernelError> {
    let ys = y.host_f32(op, "y")?;
    let bias = bias.map(|b| b.cpu_f32(op)).transpose()?;
    let kept = host_indices(kept);
    if let (Some(p), None) = (w.cpu_packed(cpu), kept) {
        return GemmProduct::packed(op, cpu, xs, m, p, bias, ys);
    }
    let mat = w.cpu_mat(op)?;
    let operand = match w.role() {
        Role::Linear => WeightOperand::RowMajor {
            w: mat,
            kept_rows: kept,
        },
        Role::LinearTransposed => WeightOperand::Transposed {
            wt: mat,
            kept_cols: kept,
        },
        role => return Err(not_a_gemm_operand(w, role)),
    };
    GemmProduct::new(op, xs, m, operand, bias, ys)
}

/// One product of [`linear_shared_input`]: `y = x·Wᵀ (+ bias)` on the kept rows or
/// channels, as [`linear`] takes them.
pub struct LinearProduct<'a> {
    pub w: &'a Weight,
    pub bias: Option<&'a Weight>,
    pub kept: Option<&'a Indices>,
    pub y: ViewMut<'a>,
}

/// [`linear`] of several weights over one `x`: an attention layer's q, k and v. The
/// results are bit for bit those of one `linear` each. On the CPU, where the threads split
/// the products' panels, `x` is packed once for all of them and one fork and join splits
/// every product's panels (`cpu::gemm_shared_input`); on a GPU they run one after another.
pub fn linear_shared_input(
    device: &Device,
    x: View<'_>,
    products: Vec<LinearProduct<'_>>,
) -> Result<(), KernelError> {
    const OP: &str = "linear_shared_input";
    match device.backend() {
        Backend::Wgpu(_) => products
            .into_iter()
            .try_for_each(|p| linear(device, x, p.w, p.bias, p.kept, p.y)),
        Backend::Cpu(c) => {
            let cpu = &c.cpu;
            let (xs, m) = (x.host_f32(OP, "x")?, x.row_count());
            // An error names the weight it is about: the products share one op name.
            let products = products
                .into_iter()
                .map(|p| {
                    cpu_product(OP, cpu, xs, m, p.w, p.bias, p.kept, p.y).map_err(|e| match e {
                        KernelError::Weight { .. } => e,
                        e => KernelError::Weight {
                            name: crate::weight::Param::name(p.w).to_string(),
                            detail: e.to_string(),
                        },
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            gemm_shared_input(cpu, products)
        }
    }
}

/// `h[m × c'] = act(x · gateᵀ) ⊙ (x · upᵀ)` on the kept channels (all when `None`),
/// overwriting `h`; with `energy` (`c'` values), also `energy[c] += Σ_j h[j, c]²`.
pub fn gated_mlp(
    device: &Device,
    x: View<'_>,
    w: &GateUp,
    act: GateActivation,
    kept: Option<&Indices>,
    h: ViewMut<'_>,
    energy: Option<ViewMut<'_>>,
) -> Result<(), KernelError> {
    const OP: &str = "gated_mlp";
    match device.backend() {
        Backend::Wgpu(g) => {
            let kept = kept
                .map(|k| {
                    Ok::<_, KernelError>(Kept {
                        host: k.host(),
                        device: k.gpu(g, OP)?,
                    })
                })
                .transpose()?;
            let m = x.row_count();
            let xs = x.gpu_f32(g, OP, "x")?;
            let hs = h.gpu_f32(g, OP, "h")?;
            let (gate, up) = (w.gate().gpu_form(g, OP)?, w.up().gpu_form(g, OP)?);
            gpu::gated_mlp(g, &xs, m, gate, up, w.dims(), kept, act, &hs)?;
            if let Some(e) = energy {
                let es = e.gpu_f32(g, OP, "energy")?;
                check_len(OP, "energy", hs.len / m.max(1), es.len)?;
                gpu::channel_energy(g, &hs.as_input(), m, &es)?;
                es.finish(g)?;
            }
            hs.finish(g)
        }
        Backend::Cpu(c) => {
            let cpu = &c.cpu;
            let m = x.row_count();
            let xs = x.host_f32(OP, "x")?;
            let hs = h.host_f32(OP, "h")?;
            let e = energy.map(|e| e.host_f32(OP, "energy")).transpose()?;
            let kept = host_indices(kept);
            match (w.cpu_packed(cpu), kept) {
                (Some(p), None) => gated_mlp_packed(cpu, xs, m, p, act, hs, e),
                _ => cpu_gated_mlp(
                    cpu,
                    xs,
                    m,
                    w.gate().cpu_mat(OP)?,
                    w.up().cpu_mat(OP)?,
                    kept,
                    act,
                    hs,
                    e,
                ),
            }
        }
    }
}
