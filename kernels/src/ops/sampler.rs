//! The per-element updates of the iterative action samplers: one DDIM step and the
//! classifier-free guidance combination (their formulas are stated by the CPU kernels in
//! [`crate::cpu::sampler`]). The flow-matching Euler step is [`axpy`](super::axpy).

use crate::cpu::sampler as cpu;
use crate::device::{Backend, Device};
use crate::tensor::{View, ViewMut};
use crate::wgpu::elementwise as gpu;
use crate::KernelError;

/// The four scalars of one DDIM step with η = 0 from timestep `t` to the previous one, as
/// the f32 values the step multiplies by (the sampler decides how they are rounded).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DdimCoefficients {
    /// `sqrt(1/ᾱ_t)`.
    pub sqrt_recip_alpha_bar: f32,
    /// `sqrt(1/ᾱ_t − 1)`.
    pub sqrt_recipm1_alpha_bar: f32,
    /// `sqrt(ᾱ_prev)`.
    pub sqrt_alpha_bar_prev: f32,
    /// `sqrt(1 − ᾱ_prev)` (`sqrt(1 − ᾱ_prev − σ²)` with σ = 0).
    pub sqrt_one_minus_alpha_bar_prev: f32,
}

/// One DDIM step (η = 0) in place: `x` at timestep `t` becomes `x` at the previous one,
/// given the model's noise prediction `eps` (same number of elements).
pub fn ddim_step(
    device: &Device,
    coefficients: DdimCoefficients,
    eps: View<'_>,
    x: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "ddim_step";
    let c = coefficients;
    match device.backend() {
        Backend::Wgpu(g) => {
            let e = eps.gpu_f32(g, OP, "eps")?;
            let coefficients = [
                c.sqrt_recip_alpha_bar,
                c.sqrt_recipm1_alpha_bar,
                c.sqrt_alpha_bar_prev,
                c.sqrt_one_minus_alpha_bar_prev,
            ];
            gpu::ddim_step(g, coefficients, &e, x.gpu_f32(g, OP, "x")?)
        }
        Backend::Cpu(_) => cpu::ddim_step(
            c.sqrt_recip_alpha_bar,
            c.sqrt_recipm1_alpha_bar,
            c.sqrt_alpha_bar_prev,
            c.sqrt_one_minus_alpha_bar_prev,
            eps.host_f32(OP, "eps")?,
            x.host_f32(OP, "x")?,
        ),
    }
}

/// `out = uncond + scale · (cond − uncond)` (classifier-free guidance; the three operands
/// have the same number of elements).
pub fn cfg_combine(
    device: &Device,
    scale: f32,
    cond: View<'_>,
    uncond: View<'_>,
    out: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "cfg_combine";
    match device.backend() {
        Backend::Wgpu(g) => {
            let (c, u) = (
                cond.gpu_f32(g, OP, "cond")?,
                uncond.gpu_f32(g, OP, "uncond")?,
            );
            gpu::cfg_combine(g, scale, &c, &u, out.gpu_f32(g, OP, "out")?)
        }
        Backend::Cpu(_) => cpu::cfg_combine(
            scale,
            cond.host_f32(OP, "cond")?,
            uncond.host_f32(OP, "uncond")?,
            out.host_f32(OP, "out")?,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Isa, Tensor};

    fn values(n: usize, offset: f32) -> Vec<f32> {
        (0..n).map(|i| (i as f32 * 0.37 + offset).sin()).collect()
    }

    const COEFFICIENTS: DdimCoefficients = DdimCoefficients {
        sqrt_recip_alpha_bar: 1.7,
        sqrt_recipm1_alpha_bar: 1.3,
        sqrt_alpha_bar_prev: 0.8,
        sqrt_one_minus_alpha_bar_prev: 0.6,
    };

    #[test]
    fn ops_match_their_cpu_kernels_bit_for_bit() {
        for isa in Isa::available() {
            let dev = Device::cpu_with_isa(isa, Some(2)).unwrap();
            let (x0, e) = (values(21, 0.0), values(21, 1.0));
            let mut want = x0.clone();
            let c = COEFFICIENTS;
            cpu::ddim_step(
                c.sqrt_recip_alpha_bar,
                c.sqrt_recipm1_alpha_bar,
                c.sqrt_alpha_bar_prev,
                c.sqrt_one_minus_alpha_bar_prev,
                &e,
                &mut want,
            )
            .unwrap();
            let mut x = Tensor::from_f32(vec![3, 7], &x0).unwrap();
            let eps = Tensor::from_f32(vec![3, 7], &e).unwrap();
            ddim_step(&dev, c, eps.view(), x.view_mut()).unwrap();
            assert_eq!(x.to_f32_vec().unwrap(), want);
            assert_ne!(want, x0, "the step changed x");

            let mut want = vec![0.0; 21];
            cpu::cfg_combine(1.5, &x0, &e, &mut want).unwrap();
            let mut out = Tensor::zeros(&dev, &[3, 7]).unwrap();
            let cond = Tensor::from_f32(vec![3, 7], &x0).unwrap();
            cfg_combine(&dev, 1.5, cond.view(), eps.view(), out.view_mut()).unwrap();
            assert_eq!(out.to_f32_vec().unwrap(), want);
        }
    }

    #[test]
    fn ops_name_the_operand_they_cannot_use() {
        let dev = Device::cpu(Some(1));
        let eps = Tensor::from_f32(vec![2, 3], &[0.0; 6]).unwrap();
        let mut x = Tensor::from_bytes(vec![2, 3], crate::DType::F32, vec![0; 24]).unwrap();
        let err = ddim_step(&dev, COEFFICIENTS, eps.view(), x.view_mut()).unwrap_err();
        assert!(
            matches!(
                err,
                KernelError::Operand {
                    op: "ddim_step",
                    operand: "x",
                    ..
                }
            ),
            "{err}"
        );
        let short = Tensor::from_f32(vec![1, 3], &[0.0; 3]).unwrap();
        let mut out = Tensor::zeros(&dev, &[2, 3]).unwrap();
        let err = cfg_combine(&dev, 1.5, eps.view(), short.view(), out.view_mut()).unwrap_err();
        assert_eq!(
            err,
            KernelError::Length {
                op: "cfg_combine",
                operand: "uncond",
                expected: 6,
                found: 3
            }
        );
    }
}
