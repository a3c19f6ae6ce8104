//! Normalisations over the last dimension (one token per row): RMSNorm, LayerNorm, adaRMS,
//! and the modulation and gated-residual helpers of adaLN-style blocks.

use crate::cpu::norm::{self as cpu_norm, RmsWeight};
use crate::device::{Backend, Device};
use crate::tensor::{View, ViewMut};
use crate::weight::Weight;
use crate::wgpu::norm::{self as gpu_norm, RmsGain};
use crate::KernelError;

/// The per-channel gain of an RMSNorm.
#[derive(Clone, Copy, Debug)]
pub enum Gain<'a> {
    /// `y = x̂`.
    None,
    /// `y = w ⊙ x̂` (Llama).
    Mul(&'a Weight),
    /// `y = (1 + w) ⊙ x̂` (Gemma: the checkpoint stores `w` centred at 0).
    OnePlus(&'a Weight),
}

/// RMSNorm of every row of `x` into `y`: `x̂ = x / sqrt(mean(x²) + eps)`, then the gain.
pub fn rms_norm(
    device: &Device,
    x: View<'_>,
    gain: Gain<'_>,
    eps: f32,
    y: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "rms_norm";
    match device.backend() {
        Backend::Wgpu(g) => {
            let dim = x.cols();
            let gain = match gain {
                Gain::None => RmsGain::None,
                Gain::Mul(w) => RmsGain::Mul(w.gpu_form(g, OP)?),
                Gain::OnePlus(w) => RmsGain::OnePlus(w.gpu_form(g, OP)?),
            };
            let (xs, ys) = (x.gpu_f32(g, OP, "x")?, y.gpu_f32(g, OP, "y")?);
            gpu_norm::rms_norm(g, &xs, dim, gain, eps, ys)
        }
        Backend::Cpu(c) => {
            let dim = x.cols();
            let weight = match gain {
                Gain::None => RmsWeight::None,
                Gain::Mul(w) => RmsWeight::Mul(w.cpu_view(OP)?),
                Gain::OnePlus(w) => RmsWeight::OnePlus(w.cpu_view(OP)?),
            };
            let (xs, ys) = (x.host_f32(OP, "x")?, y.host_f32(OP, "y")?);
            cpu_norm::rms_norm(&c.cpu, xs, dim, weight, eps, ys)
        }
    }
}

/// LayerNorm of every row: `y = (x − mean)/sqrt(var + eps) ⊙ w + b` (biased variance, as
/// PyTorch); `None` weight/bias mean 1 and 0 (`elementwise_affine=False`).
pub fn layer_norm(
    device: &Device,
    x: View<'_>,
    weight: Option<&Weight>,
    bias: Option<&Weight>,
    eps: f32,
    y: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "layer_norm";
    match device.backend() {
        Backend::Wgpu(g) => {
            let dim = x.cols();
            let w = weight.map(|w| w.gpu_form(g, OP)).transpose()?;
            let b = bias.map(|b| b.gpu_form(g, OP)).transpose()?;
            let (xs, ys) = (x.gpu_f32(g, OP, "x")?, y.gpu_f32(g, OP, "y")?);
            gpu_norm::layer_norm(g, &xs, dim, w, b, eps, ys)
        }
        Backend::Cpu(c) => {
            let dim = x.cols();
            let w = weight.map(|w| w.cpu_view(OP)).transpose()?;
            let b = bias.map(|b| b.cpu_view(OP)).transpose()?;
            let (xs, ys) = (x.host_f32(OP, "x")?, y.host_f32(OP, "y")?);
            cpu_norm::layer_norm(&c.cpu, xs, dim, w, b, eps, ys)
        }
    }
}

/// adaRMSNorm: `y = x̂ ⊙ (1 + scale) + shift`, with `x̂` the weightless RMSNorm of each row
/// and `scale`, `shift` one row of `dim` values shared by all rows.
pub fn ada_rms_norm(
    device: &Device,
    x: View<'_>,
    scale: View<'_>,
    shift: View<'_>,
    eps: f32,
    y: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "ada_rms_norm";
    match device.backend() {
        Backend::Wgpu(g) => {
            let dim = x.cols();
            let (xs, ys) = (x.gpu_f32(g, OP, "x")?, y.gpu_f32(g, OP, "y")?);
            let (sc, sh) = (
                scale.gpu_f32(g, OP, "scale")?,
                shift.gpu_f32(g, OP, "shift")?,
            );
            gpu_norm::ada_rms_norm(g, &xs, dim, &sc, &sh, eps, ys)
        }
        Backend::Cpu(c) => {
            let dim = x.cols();
            let (xs, ys) = (x.host_f32(OP, "x")?, y.host_f32(OP, "y")?);
            let (sc, sh) = (scale.host_f32(OP, "scale")?, shift.host_f32(OP, "shift")?);
            cpu_norm::ada_rms_norm(&c.cpu, xs, dim, sc, sh, eps, ys)
        }
    }
}

/// adaLN modulation in place: `x = x ⊙ (1 + scale) + shift` per channel over every row.
pub fn modulate(
    device: &Device,
    x: ViewMut<'_>,
    scale: View<'_>,
    shift: View<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "modulate";
    match device.backend() {
        Backend::Wgpu(g) => {
            let dim = x.cols();
            let xs = x.gpu_f32(g, OP, "x")?;
            let (sc, sh) = (
                scale.gpu_f32(g, OP, "scale")?,
                shift.gpu_f32(g, OP, "shift")?,
            );
            gpu_norm::modulate(g, xs, dim, &sc, &sh)
        }
        Backend::Cpu(c) => {
            let dim = x.cols();
            let xs = x.host_f32(OP, "x")?;
            let (sc, sh) = (scale.host_f32(OP, "scale")?, shift.host_f32(OP, "shift")?);
            cpu_norm::modulate(&c.cpu, xs, dim, sc, sh)
        }
    }
}

/// Gated residual in place: `h = h + branch ⊙ gate`, `gate` one row of `dim` values.
pub fn gated_residual_add(
    device: &Device,
    h: ViewMut<'_>,
    branch: View<'_>,
    gate: View<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "gated_residual_add";
    match device.backend() {
        Backend::Wgpu(g) => {
            let dim = h.cols();
            let hs = h.gpu_f32(g, OP, "h")?;
            let (bs, gs) = (
                branch.gpu_f32(g, OP, "branch")?,
                gate.gpu_f32(g, OP, "gate")?,
            );
            gpu_norm::gated_residual_add(g, hs, &bs, &gs, dim)
        }
        Backend::Cpu(c) => {
            let dim = h.cols();
            let hs = h.host_f32(OP, "h")?;
            let (bs, gs) = (branch.host_f32(OP, "branch")?, gate.host_f32(OP, "gate")?);
            cpu_norm::gated_residual_add(&c.cpu, hs, bs, gs, dim)
        }
    }
}
