//! Fused gated MLP: `H = act(X · W_gateᵀ) ⊙ (X · W_upᵀ)`, dense or on a kept channel list.
//!
//! Gate and up are computed in one pass of the packed GEMM: each B micro-panel carries
//! `nr/2` channels of gate rows next to the same `nr/2` channels of up rows (see
//! `driver::BSource::Gated`), so a microkernel tile holds both products of the same
//! tokens and channels, and the activation and the product are applied to that tile as
//! soon as its last depth block is done, while it is still in L1 ([`super::epilogue`]).

use super::driver::{self, BSource, Epilogue, Problem};
use super::epilogue::GateActivation;
use super::packed::{gated_problem, PackedWeight};
use super::{check_gated, check_mat, checked_area, gemm, WeightOperand};
use crate::cpu::Cpu;
use crate::error::check_len;
use crate::{KernelError, MatRef};

/// `h[m × c'] = act(x · gateᵀ) ⊙ (x · upᵀ)`, overwriting `h`.
///
/// `gate` and `up` are `C × K` row-major (nn.Linear layout, any stored dtype), `x` is
/// `m × K`. With `kept`, `h` has one column per kept channel (rows of gate and up), in list
/// order; otherwise `c' = C`. When `energies` is given (length `c'`), the per-channel
/// energies `Σ_j h[j, c]²` are **added** to it (so a caller can sum over passes).
#[allow(clippy::too_many_arguments)]
pub fn gated_mlp(
    cpu: &Cpu,
    x: &[f32],
    m: usize,
    gate: MatRef<'_>,
    up: MatRef<'_>,
    kept: Option<&[u32]>,
    act: GateActivation,
    h: &mut [f32],
    energies: Option<&mut [f32]>,
) -> Result<(), KernelError> {
    const OP: &str = "gated_mlp";
    let (k, c) = check_gated(OP, x, m, &gate, &up, kept)?;
    check_len(OP, "h", checked_area(OP, m, c)?, h.len())?;
    if let Some(e) = energies.as_deref() {
        check_len(OP, "energies", c, e.len())?;
    }
    let prob = Problem {
        x,
        m,
        k,
        b: BSource::Gated { gate, up, kept },
        ncols: c,
        epi: Epilogue::Gated { act },
    };
    driver::execute(cpu, &prob, h);
    add_channel_energies(h, c, energies);
    Ok(())
}

/// [`gated_mlp`] on gate/up packed at load ([`PackedWeight::pack_gated`]): `h` is
/// `m × C'` for the `C'` channels it was packed with; same results as [`gated_mlp`].
pub fn gated_mlp_packed(
    cpu: &Cpu,
    x: &[f32],
    m: usize,
    w: &PackedWeight,
    act: GateActivation,
    h: &mut [f32],
    energies: Option<&mut [f32]>,
) -> Result<(), KernelError> {
    const OP: &str = "gated_mlp_packed";
    let prob = gated_problem(OP, cpu, x, m, w, act)?;
    let c = w.n();
    check_len(OP, "h", checked_area(OP, m, c)?, h.len())?;
    if let Some(e) = energies.as_deref() {
        check_len(OP, "energies", c, e.len())?;
    }
    driver::execute(cpu, &prob, h);
    add_channel_energies(h, c, energies);
    Ok(())
}

/// `energies[c] += Σ_j h[j, c]²` over the rows of `h` (`c` columns).
fn add_channel_energies(h: &[f32], c: usize, energies: Option<&mut [f32]>) {
    if let Some(e) = energies {
        if c > 0 {
            for row in h.chunks_exact(c) {
                for (ek, &v) in e.iter_mut().zip(row) {
                    *ek += v * v;
                }
            }
        }
    }
}

/// The three projections of a gated MLP block.
#[derive(Clone, Copy, Debug)]
pub struct MlpWeights<'a> {
    /// `C × D` row-major (nn.Linear layout).
    pub gate: MatRef<'a>,
    /// `C × D` row-major.
    pub up: MatRef<'a>,
    /// The down projection transposed once at load: `C × D` row-major
    /// (see [`transpose`](crate::cpu::gemm::transpose)), so kept channels are its rows.
    pub down_t: MatRef<'a>,
}

/// A whole MLP block `y[m × D] = down(act(x·gateᵀ) ⊙ (x·upᵀ))` on the channels in `kept`
/// (all of them when `None`): the gated part, then the down projection with the same kept
/// list as its input channels. `h` is resized to `m × c'` and holds the gated activations
/// afterwards (reuse it across calls to avoid allocating). `energies` as in [`gated_mlp`].
#[allow(clippy::too_many_arguments)]
pub fn mlp_block(
    cpu: &Cpu,
    x: &[f32],
    m: usize,
    w: &MlpWeights<'_>,
    kept: Option<&[u32]>,
    act: GateActivation,
    h: &mut Vec<f32>,
    y: &mut [f32],
    energies: Option<&mut [f32]>,
) -> Result<(), KernelError> {
    const OP: &str = "mlp_block";
    let (_, c) = check_gated(OP, x, m, &w.gate, &w.up, kept)?;
    check_mat(OP, "down_t", &w.down_t)?;
    if w.down_t.rows != w.gate.rows {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!(
                "down_t has {} rows but gate has {} channels",
                w.down_t.rows, w.gate.rows
            ),
        });
    }
    check_len(OP, "y", checked_area(OP, m, w.down_t.cols)?, y.len())?;
    h.resize(checked_area(OP, m, c)?, 0.0);
    gated_mlp(cpu, x, m, w.gate, w.up, kept, act, h, energies)?;
    let down = WeightOperand::Transposed {
        wt: w.down_t,
        kept_cols: kept,
    };
    gemm(cpu, h, m, down, None, y)
}
