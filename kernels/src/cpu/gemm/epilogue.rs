//! The gated epilogue of a GEMM tile: `h = act(gate) ⊙ up` on a finished tile whose
//! micro-panel holds `nr/2` gate lanes next to the same `nr/2` up lanes (see
//! `driver::BSource::Gated`), applied while the tile is still in L1.

/// The activation applied to the gate projection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GateActivation {
    /// `x · σ(x)` (Llama-2's SwiGLU).
    Silu,
    /// `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))` (Gemma's GeGLU).
    GeluTanh,
}

impl GateActivation {
    /// The activation of one value (scalar reference form).
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            GateActivation::Silu => x / (1.0 + (-x).exp()),
            // ½·x·(1 + tanh z) = x·σ(2z), which has no cancellation for negative x.
            GateActivation::GeluTanh => {
                const SQRT_2_OVER_PI: f32 = 0.797_884_6;
                let z = SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x);
                x / (1.0 + (-2.0 * z).exp())
            }
        }
    }
}

/// One row of a finished gated tile: `out[j] = act(s[j]) · s[h + j]` for `j < out.len()`,
/// where `s` holds `h` gate lanes followed by `h` up lanes (the packed panel layout).
pub(crate) fn gated_row(act: GateActivation, s: &[f32], h: usize, out: &mut [f32], simd: bool) {
    #[cfg(target_arch = "x86_64")]
    if simd && h.is_multiple_of(8) {
        // SAFETY: the caller passes `simd` only when AVX2 and FMA are available.
        unsafe { gated_row_avx2(act, s, h, out) };
        return;
    }
    let _ = simd;
    for (j, o) in out.iter_mut().enumerate() {
        *o = act.apply(s[j]) * s[h + j];
    }
}

/// [`gated_row`] 8 lanes at a time. Both activations are `g·σ(t)`: SiLU with `t = g`,
/// GELU-tanh with `t = 2·√(2/π)·(g + 0.044715·g³)` (since `½(1 + tanh z) = σ(2z)`).
///
/// # Safety
/// AVX2 and FMA are available; `h % 8 == 0`, `s.len() ≥ 2h`, `out.len() ≤ h`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gated_row_avx2(act: GateActivation, s: &[f32], h: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(s.len() >= 2 * h && out.len() <= h);
    for c0 in (0..out.len()).step_by(8) {
        // SAFETY: `c0 + 8 ≤ h` and `h + c0 + 8 ≤ 2h ≤ s.len()`: both loads are in `s`.
        let (g, u) = unsafe {
            (
                _mm256_loadu_ps(s.as_ptr().add(c0)),
                _mm256_loadu_ps(s.as_ptr().add(h + c0)),
            )
        };
        let t = match act {
            GateActivation::Silu => g,
            GateActivation::GeluTanh => {
                let g3 = _mm256_mul_ps(_mm256_mul_ps(g, g), g);
                let inner = _mm256_fmadd_ps(_mm256_set1_ps(0.044_715), g3, g);
                _mm256_mul_ps(_mm256_set1_ps(2.0 * 0.797_884_6), inner)
            }
        };
        let one = _mm256_set1_ps(1.0);
        let e = exp_avx2(_mm256_sub_ps(_mm256_setzero_ps(), t));
        let v = _mm256_div_ps(_mm256_mul_ps(g, u), _mm256_add_ps(one, e));
        let n = (out.len() - c0).min(8);
        if n == 8 {
            // SAFETY: `c0 + 8 ≤ out.len()`.
            unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(c0), v) };
        } else {
            let mut tmp = [0.0f32; 8];
            // SAFETY: `tmp` holds 8 floats.
            unsafe { _mm256_storeu_ps(tmp.as_mut_ptr(), v) };
            out[c0..].copy_from_slice(&tmp[..n]);
        }
    }
}

/// `eˣ` for 8 lanes (Cephes-style: `2ⁿ · p(r)` with `x = n·ln2 + r`, `|r| ≤ ln2/2`, a
/// degree-6 polynomial; ≈ 2 ulp). Inputs are clamped to [−88, 89]: below, the result is
/// e⁻⁸⁸ instead of a denormal; above, `2ⁿ` (n = 128) is +∞, as eˣ is in f32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exp_avx2(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let x = _mm256_min_ps(
        _mm256_max_ps(x, _mm256_set1_ps(-88.0)),
        _mm256_set1_ps(89.0),
    );
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    // ln2 = 0.693359375 − 2.12194440e-4, split so that n·ln2_hi is exact.
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm256_set1_ps(1.987_569_1e-4);
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let r2 = _mm256_mul_ps(r, r);
    let p = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
    let pow2n = _mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(n),
        _mm256_set1_epi32(127),
    ));
    _mm256_mul_ps(p, _mm256_castsi256_ps(pow2n))
}
