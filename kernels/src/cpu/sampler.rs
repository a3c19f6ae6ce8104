//! Update kernels of the iterative samplers: the deterministic DDIM step and the
//! classifier-free guidance combination, over row-major f32 buffers. Memory-bound, on the
//! calling thread. Each states its formula once, in the order of the upstream code it
//! reproduces (`microsoft/CogACT: action_model/gaussian_diffusion.py`, `ddim_sample`;
//! `microsoft/CogACT: action_model/models.py`, `forward_with_cfg`): every product, sum and
//! quotient is one f32 rounding, as each PyTorch op is, so a sample matches bit for bit.

use crate::error::{check_len, KernelError};

/// One DDIM step with η = 0, in place, element by element with
/// `a = sqrt(1/ᾱ_t)`, `b = sqrt(1/ᾱ_t − 1)`, `p = sqrt(ᾱ_prev)`, `q = sqrt(1 − ᾱ_prev)`:
///
/// ```text
/// x0 = a·x − b·ε          (_predict_xstart_from_eps)
/// ε' = (a·x − x0) / b     (_predict_eps_from_xstart)
/// x  = x0·p + q·ε'        (Equation 12, σ = 0)
/// ```
pub fn ddim_step(
    sqrt_recip_alpha_bar: f32,
    sqrt_recipm1_alpha_bar: f32,
    sqrt_alpha_bar_prev: f32,
    sqrt_one_minus_alpha_bar_prev: f32,
    eps: &[f32],
    x: &mut [f32],
) -> Result<(), KernelError> {
    check_len("ddim_step", "eps", x.len(), eps.len())?;
    let (a, b) = (sqrt_recip_alpha_bar, sqrt_recipm1_alpha_bar);
    let (p, q) = (sqrt_alpha_bar_prev, sqrt_one_minus_alpha_bar_prev);
    x.iter_mut().zip(eps).for_each(|(xv, &e)| {
        let ax = a * *xv;
        let x0 = ax - b * e;
        let e_rederived = (ax - x0) / b;
        *xv = x0 * p + q * e_rederived;
    });
    Ok(())
}

/// `out[i] = uncond[i] + scale · (cond[i] − uncond[i])`.
pub fn cfg_combine(
    scale: f32,
    cond: &[f32],
    uncond: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "cfg_combine";
    check_len(OP, "cond", out.len(), cond.len())?;
    check_len(OP, "uncond", out.len(), uncond.len())?;
    out.iter_mut()
        .zip(cond.iter().zip(uncond))
        .for_each(|(o, (&c, &u))| *o = u + scale * (c - u));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Coefficients of a step from `ᾱ_t` to `ᾱ_prev`, the way the DDIM sampler rounds them.
    fn coefficients(alpha_bar: f64, alpha_bar_prev: f64) -> [f32; 4] {
        let prev = alpha_bar_prev as f32;
        [
            (1.0 / alpha_bar).sqrt() as f32,
            (1.0 / alpha_bar - 1.0).sqrt() as f32,
            prev.sqrt(),
            (1.0 - prev).sqrt(),
        ]
    }

    #[test]
    fn ddim_step_moves_a_consistent_sample_to_the_previous_noise_level() {
        // x_t = sqrt(ᾱ_t)·x0 + sqrt(1 − ᾱ_t)·ε with the true ε: the step must land on
        // sqrt(ᾱ_prev)·x0 + sqrt(1 − ᾱ_prev)·ε.
        let (ab, ab_prev) = (0.3f64, 0.8f64);
        let x0 = [0.5f64, -1.25, 2.0, 0.0, -0.75];
        let e = [1.0f64, 0.25, -0.5, -2.0, 0.125];
        let mut x: Vec<f32> = x0
            .iter()
            .zip(&e)
            .map(|(x0, e)| (ab.sqrt() * x0 + (1.0 - ab).sqrt() * e) as f32)
            .collect();
        let eps: Vec<f32> = e.iter().map(|&v| v as f32).collect();
        let [a, b, p, q] = coefficients(ab, ab_prev);
        ddim_step(a, b, p, q, &eps, &mut x).unwrap();
        for ((got, x0), e) in x.iter().zip(&x0).zip(&e) {
            let want = ab_prev.sqrt() * x0 + (1.0 - ab_prev).sqrt() * e;
            assert!((*got as f64 - want).abs() < 1e-6, "{got} vs {want}");
        }
    }

    #[test]
    fn ddim_step_to_alpha_bar_one_returns_the_predicted_x0() {
        // The last step (ᾱ_prev = 1): x = x0 = a·x − b·ε exactly.
        let [a, b, p, q] = coefficients(0.6, 1.0);
        assert_eq!((p, q), (1.0, 0.0));
        let eps = [0.3f32, -0.7, 1.1];
        let mut x = [1.5f32, -0.2, 0.9];
        let want: Vec<f32> = x.iter().zip(&eps).map(|(x, e)| a * x - b * e).collect();
        ddim_step(a, b, p, q, &eps, &mut x).unwrap();
        assert_eq!(x.to_vec(), want);
    }

    #[test]
    fn ddim_step_checks_lengths() {
        let err = ddim_step(1.0, 1.0, 1.0, 0.0, &[0.0; 3], &mut [0.0; 4]).unwrap_err();
        assert_eq!(
            err,
            KernelError::Length {
                op: "ddim_step",
                operand: "eps",
                expected: 4,
                found: 3
            }
        );
    }

    #[test]
    fn cfg_combine_keeps_the_upstream_operation_order() {
        let (c, u, s) = (0.1f32, 0.9f32, 1.5f32);
        // The algebraically equal `s·c + (1 − s)·u` rounds differently for these values,
        // so the test sees which order the kernel uses.
        assert_ne!(u + s * (c - u), s * c + (1.0 - s) * u);
        let mut out = [0.0f32; 3];
        cfg_combine(s, &[c, 3.0, -1.0], &[u, 1.0, -1.0], &mut out).unwrap();
        assert_eq!(out, [u + s * (c - u), 4.0, -1.0]);
        cfg_combine(0.0, &[c, 3.0, 2.0], &[u, 1.0, 5.0], &mut out).unwrap();
        assert_eq!(
            out,
            [u, 1.0, 5.0],
            "scale 0 is the unconditional prediction"
        );
    }

    #[test]
    fn cfg_combine_checks_lengths() {
        let err = cfg_combine(1.5, &[0.0; 2], &[0.0; 3], &mut [0.0; 3]).unwrap_err();
        assert_eq!(
            err,
            KernelError::Length {
                op: "cfg_combine",
                operand: "cond",
                expected: 3,
                found: 2
            }
        );
    }
}
