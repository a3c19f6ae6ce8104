//! Norms and the adaLN helpers on the GPU (`shaders/norm.wgsl`, `shaders/modulate.wgsl`).
//!
//! Every function checks its operands as the CPU kernel of `cpu::norm` does, in the same
//! order and with the same errors, before anything is recorded.

use std::sync::Arc;

use super::kernel::{Access, KernelSpec, Params};
use super::{Gpu, GpuIn, GpuOut, GpuWeight};
use crate::error::check_len;
use crate::KernelError;

static NORM: KernelSpec = KernelSpec {
    name: "norm",
    source: include_str!("shaders/norm.wgsl"),
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};

static MODULATE: KernelSpec = KernelSpec {
    name: "modulate",
    source: include_str!("shaders/modulate.wgsl"),
    buffers: &[Access::ReadWrite, Access::Read, Access::Read],
};

/// Threads of one workgroup in every kernel of this module.
const WG: usize = 256;

/// The per-channel gain of an RMSNorm, in GPU memory.
#[derive(Clone, Copy)]
pub(crate) enum RmsGain<'a> {
    None,
    Mul(&'a GpuWeight),
    OnePlus(&'a GpuWeight),
}

/// A per-channel operand of the norm kernel: a buffer, the element offset and the shader's
/// dtype code (0 f32, 1 bf16, 2 f16).
struct Channel<'a> {
    buffer: &'a wgpu::Buffer,
    offset: usize,
    dtype: u32,
}

impl<'a> Channel<'a> {
    fn weight(w: &'a GpuWeight) -> Self {
        Channel {
            buffer: &w.buffer,
            offset: 0,
            dtype: w.dtype_code(),
        }
    }

    fn values(v: &'a GpuIn) -> Self {
        Channel {
            buffer: &v.buffer,
            offset: v.offset,
            dtype: 0,
        }
    }
}

/// `rows` of a `len`-element buffer of rows of `dim`, with the CPU's errors.
fn rows_of(op: &'static str, len: usize, dim: usize) -> Result<usize, KernelError> {
    if dim == 0 {
        return Err(KernelError::Shape {
            op,
            detail: "dim must be positive".into(),
        });
    }
    let rows = len / dim;
    check_len(op, "x", rows * dim, len)?;
    Ok(rows)
}

/// A grid of `groups` workgroups: along x up to the adapter's per-dimension limit, the rest
/// on y (the shaders flatten `wg.y · num_workgroups.x + wg.x` and skip what is past the
/// end). `dispatch` refuses a grid still over the limit.
pub(crate) fn flat_grid(gpu: &Gpu, groups: usize) -> [u32; 3] {
    if groups == 0 {
        return [0, 1, 1];
    }
    let max = gpu.limits.max_compute_workgroups_per_dimension.max(1) as usize;
    let gx = groups.min(max);
    let gy = groups.div_ceil(gx);
    [gx as u32, u32::try_from(gy).unwrap_or(u32::MAX), 1]
}

fn dtype_const(name: &str, code: u32) -> String {
    format!("const {name}: u32 = {code}u;\n")
}

/// One normalisation dispatch over `rows` rows (the operands are checked by the caller).
#[allow(clippy::too_many_arguments)]
fn norm_rows(
    gpu: &Gpu,
    x: &GpuIn,
    rows: usize,
    dim: usize,
    layer: bool,
    gain: Option<(Channel<'_>, bool)>,
    bias: Option<Channel<'_>>,
    eps: f32,
    y: &GpuOut<'_>,
) -> Result<(), KernelError> {
    let gain_mode = match &gain {
        None => 0,
        Some((_, false)) => 1,
        Some((_, true)) => 2,
    };
    let variant = format!(
        "const LAYER: bool = {layer};\nconst GAIN: u32 = {gain_mode}u;\n{}const HAS_BIAS: bool = {};\n{}",
        dtype_const("G_DTYPE", gain.as_ref().map_or(0, |(g, _)| g.dtype)),
        bias.is_some(),
        dtype_const("B_DTYPE", bias.as_ref().map_or(0, |b| b.dtype)),
    );
    let kernel = gpu.kernel(&NORM, &variant)?;
    let params = Params::new()
        .u(rows)?
        .u(dim)?
        .u(x.offset)?
        .u(y.offset)?
        .u(gain.as_ref().map_or(0, |(g, _)| g.offset))?
        .u(bias.as_ref().map_or(0, |b| b.offset))?
        .f(eps)
        .u(0)?;
    let gain_buf = gain.as_ref().map_or(&gpu.dummy, |(g, _)| g.buffer);
    let bias_buf = bias.as_ref().map_or(&gpu.dummy, |b| b.buffer);
    gpu.dispatch(
        &kernel,
        &params,
        &[&x.buffer, gain_buf, bias_buf, &y.buffer],
        flat_grid(gpu, rows),
    )
}

/// RMSNorm of every row of `x` (rows of `dim`) into `y`, then the gain; finishes `y`.
pub(crate) fn rms_norm(
    gpu: &Arc<Gpu>,
    x: &GpuIn,
    dim: usize,
    gain: RmsGain<'_>,
    eps: f32,
    y: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "rms_norm";
    let rows = rows_of(OP, x.len, dim)?;
    check_len(OP, "y", rows * dim, y.len)?;
    let gain = match gain {
        RmsGain::None => None,
        RmsGain::Mul(w) => {
            check_len(OP, "weight", dim, w.len)?;
            Some((Channel::weight(w), false))
        }
        RmsGain::OnePlus(w) => {
            check_len(OP, "weight", dim, w.len)?;
            Some((Channel::weight(w), true))
        }
    };
    norm_rows(gpu, x, rows, dim, false, gain, None, eps, &y)?;
    y.finish(gpu)
}

/// LayerNorm of every row (biased variance; no weight/bias mean 1 and 0); finishes `y`.
pub(crate) fn layer_norm(
    gpu: &Arc<Gpu>,
    x: &GpuIn,
    dim: usize,
    weight: Option<&GpuWeight>,
    bias: Option<&GpuWeight>,
    eps: f32,
    y: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "layer_norm";
    let rows = rows_of(OP, x.len, dim)?;
    check_len(OP, "y", rows * dim, y.len)?;
    if let Some(w) = weight {
        check_len(OP, "weight", dim, w.len)?;
    }
    if let Some(b) = bias {
        check_len(OP, "bias", dim, b.len)?;
    }
    let gain = weight.map(|w| (Channel::weight(w), false));
    let bias = bias.map(Channel::weight);
    norm_rows(gpu, x, rows, dim, true, gain, bias, eps, &y)?;
    y.finish(gpu)
}

/// adaRMSNorm: `y = x̂ ⊙ (1 + scale) + shift` (`scale`, `shift`: one row of `dim`);
/// finishes `y`.
pub(crate) fn ada_rms_norm(
    gpu: &Arc<Gpu>,
    x: &GpuIn,
    dim: usize,
    scale: &GpuIn,
    shift: &GpuIn,
    eps: f32,
    y: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "ada_rms_norm";
    let rows = rows_of(OP, x.len, dim)?;
    check_len(OP, "y", rows * dim, y.len)?;
    check_len(OP, "scale", dim, scale.len)?;
    check_len(OP, "shift", dim, shift.len)?;
    let gain = Some((Channel::values(scale), true));
    let bias = Some(Channel::values(shift));
    norm_rows(gpu, x, rows, dim, false, gain, bias, eps, &y)?;
    y.finish(gpu)
}

/// One in-place per-channel update of `x` (see `shaders/modulate.wgsl`).
fn per_channel(
    gpu: &Gpu,
    gated: bool,
    x: &GpuOut<'_>,
    dim: usize,
    a: &GpuIn,
    b: &GpuIn,
) -> Result<(), KernelError> {
    let kernel = gpu.kernel(&MODULATE, &format!("const GATED: bool = {gated};\n"))?;
    let params = Params::new()
        .u(x.len)?
        .u(dim)?
        .u(x.offset)?
        .u(a.offset)?
        .u(b.offset)?
        .u(0)?
        .u(0)?
        .u(0)?;
    gpu.dispatch(
        &kernel,
        &params,
        &[&x.buffer, &a.buffer, &b.buffer],
        flat_grid(gpu, x.len.div_ceil(WG)),
    )
}

/// `x = x ⊙ (1 + scale) + shift` per channel, in place; finishes `x`.
pub(crate) fn modulate(
    gpu: &Arc<Gpu>,
    x: GpuOut<'_>,
    dim: usize,
    scale: &GpuIn,
    shift: &GpuIn,
) -> Result<(), KernelError> {
    const OP: &str = "modulate";
    rows_of(OP, x.len, dim)?;
    check_len(OP, "scale", dim, scale.len)?;
    check_len(OP, "shift", dim, shift.len)?;
    per_channel(gpu, false, &x, dim, scale, shift)?;
    x.finish(gpu)
}

/// `h = h + branch ⊙ gate` (`gate`: one row of `dim`), in place; finishes `h`.
pub(crate) fn gated_residual_add(
    gpu: &Arc<Gpu>,
    h: GpuOut<'_>,
    branch: &GpuIn,
    gate: &GpuIn,
    dim: usize,
) -> Result<(), KernelError> {
    const OP: &str = "gated_residual_add";
    let rows = rows_of(OP, h.len, dim)?;
    check_len(OP, "branch", rows * dim, branch.len)?;
    check_len(OP, "gate", dim, gate.len)?;
    per_channel(gpu, true, &h, dim, branch, gate)?;
    h.finish(gpu)
}
