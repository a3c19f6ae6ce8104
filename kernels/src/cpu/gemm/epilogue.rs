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

/// The most rows [`gated_tile`] takes (a microkernel's `mr`).
pub(crate) const MAX_TILE_ROWS: usize = 16;

/// The vector width the gated epilogue runs at, chosen per microkernel
/// (`MicroKernel::epilogue_lanes`): AVX-512 computes lane for lane what AVX2 does, so
/// the choice never changes a result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum EpilogueLanes {
    Scalar,
    /// 8 lanes; the CPU has AVX2 and FMA.
    Avx2,
    /// 16 lanes where a row's `h` allows it, else as `Avx2`; the CPU has AVX-512F, AVX2 and
    /// FMA.
    Avx512,
}

/// Rows the SIMD epilogue runs side by side (an AVX2 tile's `mr`).
#[cfg(target_arch = "x86_64")]
const SIDE_BY_SIDE: usize = 6;

/// The rows of a finished gated tile: `outs[i][j] = act(s_i[j]) · s_i[h + j]` for every
/// row `i < outs.len() ≤ MAX_TILE_ROWS` and `j < outs[i].len() ≤ h`, where row
/// `s_i = s[i·lds..]` holds `h` gate lanes followed by `h` up lanes (the packed panel
/// layout). The rows of a tile are independent, so the SIMD path runs up to six of them
/// side by side (`SIDE_BY_SIDE`): one row's chain (an exponential, then a division) is longer than the
/// out-of-order window covers, and a tile's 8-lane rows one at a time left the FMA pipes
/// idle (4.4 % of a π0.5-mini step sat in this epilogue). Lane for lane the arithmetic
/// does not depend on the grouping.
pub(crate) fn gated_tile(
    act: GateActivation,
    s: &[f32],
    lds: usize,
    h: usize,
    outs: &mut [&mut [f32]],
    lanes: EpilogueLanes,
) {
    assert!(outs.len() <= MAX_TILE_ROWS && outs.iter().all(|o| o.len() <= h));
    assert!(outs.is_empty() || s.len() >= (outs.len() - 1) * lds + 2 * h);
    #[cfg(target_arch = "x86_64")]
    if lanes == EpilogueLanes::Avx512 && h.is_multiple_of(16) {
        for (g, group) in outs.chunks_mut(SIDE_BY_SIDE).enumerate() {
            let s = &s[g * SIDE_BY_SIDE * lds..];
            // SAFETY: `Avx512` is chosen only where the CPU has AVX-512F; the asserts above
            // keep every row's loads inside `s` and stores inside its `out`.
            unsafe {
                match group.len() {
                    SIDE_BY_SIDE => gated_rows_avx512::<SIDE_BY_SIDE>(act, s, lds, h, group),
                    _ => {
                        for (i, out) in group.iter_mut().enumerate() {
                            gated_rows_avx512::<1>(act, &s[i * lds..], lds, h, &mut [out])
                        }
                    }
                }
            }
        }
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if lanes != EpilogueLanes::Scalar && h.is_multiple_of(8) {
        for (g, group) in outs.chunks_mut(SIDE_BY_SIDE).enumerate() {
            let s = &s[g * SIDE_BY_SIDE * lds..];
            // SAFETY: `Avx2` and `Avx512` are chosen only where the CPU has AVX2 and FMA;
            // the asserts above keep every row's loads inside `s` and stores inside its `out`.
            unsafe {
                match group.len() {
                    SIDE_BY_SIDE => gated_rows_avx2::<SIDE_BY_SIDE>(act, s, lds, h, group),
                    _ => {
                        for (i, out) in group.iter_mut().enumerate() {
                            gated_rows_avx2::<1>(act, &s[i * lds..], lds, h, &mut [out])
                        }
                    }
                }
            }
        }
        return;
    }
    let _ = lanes;
    for (i, out) in outs.iter_mut().enumerate() {
        let s = &s[i * lds..];
        for (j, o) in out.iter_mut().enumerate() {
            *o = act.apply(s[j]) * s[h + j];
        }
    }
}

/// [`gated_tile`] on `R` rows, 8 lanes at a time, each step issued for all `R` rows. Both
/// activations are `g·σ(t)`: SiLU with `t = g`, GELU-tanh with
/// `t = 2·√(2/π)·(g + 0.044715·g³)` (since `½(1 + tanh z) = σ(2z)`).
///
/// # Safety
/// AVX2 and FMA are available; `h % 8 == 0`; `outs.len() == R`, every `outs[i].len() ≤ h`
/// and `s.len() ≥ (R − 1)·lds + 2h`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gated_rows_avx2<const R: usize>(
    act: GateActivation,
    s: &[f32],
    lds: usize,
    h: usize,
    outs: &mut [&mut [f32]],
) {
    use crate::cpu::activation::avx2::each;
    use std::arch::x86_64::*;
    let cols = outs.iter().map(|o| o.len()).max().unwrap_or(0);
    for c0 in (0..cols).step_by(8) {
        // SAFETY: `c0 + 8 ≤ h` and row `i` starts at `i·lds`, so both loads of every row
        // lie in `s` (caller contract).
        let (g, u) = unsafe {
            (
                each!(R, |i| _mm256_loadu_ps(s.as_ptr().add(i * lds + c0))),
                each!(R, |i| _mm256_loadu_ps(s.as_ptr().add(i * lds + h + c0))),
            )
        };
        let t = match act {
            GateActivation::Silu => g,
            GateActivation::GeluTanh => {
                let g3 = each!(R, |i| _mm256_mul_ps(_mm256_mul_ps(g[i], g[i]), g[i]));
                let inner = each!(R, |i| _mm256_fmadd_ps(
                    _mm256_set1_ps(0.044_715),
                    g3[i],
                    g[i]
                ));
                each!(R, |i| _mm256_mul_ps(
                    _mm256_set1_ps(2.0 * 0.797_884_6),
                    inner[i]
                ))
            }
        };
        let e = exp_avx2(each!(R, |i| _mm256_sub_ps(_mm256_setzero_ps(), t[i])));
        let one = _mm256_set1_ps(1.0);
        let v = each!(R, |i| _mm256_div_ps(
            _mm256_mul_ps(g[i], u[i]),
            _mm256_add_ps(one, e[i])
        ));
        for (out, v) in outs.iter_mut().zip(v) {
            let n = out.len().saturating_sub(c0).min(8);
            if n == 8 {
                // SAFETY: `c0 + 8 ≤ out.len()`.
                unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(c0), v) };
            } else if n > 0 {
                let mut tmp = [0.0f32; 8];
                // SAFETY: `tmp` holds 8 floats.
                unsafe { _mm256_storeu_ps(tmp.as_mut_ptr(), v) };
                out[c0..].copy_from_slice(&tmp[..n]);
            }
        }
    }
}

/// `eˣ` for `N` vectors of 8 lanes, each step issued for all `N` (Cephes-style: `2ⁿ · p(r)`
/// with `x = n·ln2 + r`, `|r| ≤ ln2/2`, a degree-6 polynomial; ≈ 2 ulp). Inputs are
/// clamped to [−88, 89]: below, the result is e⁻⁸⁸ instead of a denormal; above, `2ⁿ`
/// (n = 128) is +∞, as eˣ is in f32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exp_avx2<const N: usize>(x: [std::arch::x86_64::__m256; N]) -> [std::arch::x86_64::__m256; N] {
    use crate::cpu::activation::avx2::each;
    use std::arch::x86_64::*;
    let x = each!(N, |i| _mm256_min_ps(
        _mm256_max_ps(x[i], _mm256_set1_ps(-88.0)),
        _mm256_set1_ps(89.0),
    ));
    let n = each!(N, |i| _mm256_round_ps::<
        { _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC },
    >(_mm256_mul_ps(
        x[i],
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    )));
    // ln2 = 0.693359375 − 2.12194440e-4, split so that n·ln2_hi is exact.
    let r = each!(N, |i| _mm256_fnmadd_ps(
        n[i],
        _mm256_set1_ps(0.693_359_4),
        x[i]
    ));
    let r = each!(N, |i| _mm256_fnmadd_ps(
        n[i],
        _mm256_set1_ps(-2.121_944_4e-4),
        r[i]
    ));
    let mut p = [_mm256_set1_ps(1.987_569_1e-4); N];
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ] {
        p = each!(N, |i| _mm256_fmadd_ps(p[i], r[i], _mm256_set1_ps(c)));
    }
    let p = each!(N, |i| {
        let r2 = _mm256_mul_ps(r[i], r[i]);
        _mm256_add_ps(_mm256_fmadd_ps(p[i], r2, r[i]), _mm256_set1_ps(1.0))
    });
    each!(N, |i| {
        let pow2n = _mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(n[i]),
            _mm256_set1_epi32(127),
        ));
        _mm256_mul_ps(p[i], _mm256_castsi256_ps(pow2n))
    })
}

/// [`gated_rows_avx2`] at 16 lanes: the same operations in the same order, so the same
/// results lane for lane.
///
/// # Safety
/// AVX-512F is available; `h % 16 == 0`; `outs.len() == R`, every `outs[i].len() ≤ h`
/// and `s.len() ≥ (R − 1)·lds + 2h`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gated_rows_avx512<const R: usize>(
    act: GateActivation,
    s: &[f32],
    lds: usize,
    h: usize,
    outs: &mut [&mut [f32]],
) {
    use crate::cpu::activation::avx512::each;
    use std::arch::x86_64::*;
    let cols = outs.iter().map(|o| o.len()).max().unwrap_or(0);
    for c0 in (0..cols).step_by(16) {
        // SAFETY: `c0 + 16 ≤ h` and row `i` starts at `i·lds`, so both loads of every row
        // lie in `s` (caller contract).
        let (g, u) = unsafe {
            (
                each!(R, |i| _mm512_loadu_ps(s.as_ptr().add(i * lds + c0))),
                each!(R, |i| _mm512_loadu_ps(s.as_ptr().add(i * lds + h + c0))),
            )
        };
        let t = match act {
            GateActivation::Silu => g,
            GateActivation::GeluTanh => {
                let g3 = each!(R, |i| _mm512_mul_ps(_mm512_mul_ps(g[i], g[i]), g[i]));
                let inner = each!(R, |i| _mm512_fmadd_ps(
                    _mm512_set1_ps(0.044_715),
                    g3[i],
                    g[i]
                ));
                each!(R, |i| _mm512_mul_ps(
                    _mm512_set1_ps(2.0 * 0.797_884_6),
                    inner[i]
                ))
            }
        };
        let e = exp_avx512(each!(R, |i| _mm512_sub_ps(_mm512_setzero_ps(), t[i])));
        let one = _mm512_set1_ps(1.0);
        let v = each!(R, |i| _mm512_div_ps(
            _mm512_mul_ps(g[i], u[i]),
            _mm512_add_ps(one, e[i])
        ));
        for (out, v) in outs.iter_mut().zip(v) {
            let n = out.len().saturating_sub(c0).min(16);
            if n > 0 {
                let k: __mmask16 = if n == 16 { !0 } else { (1u16 << n) - 1 };
                // SAFETY: the mask covers `c0 .. c0 + n ≤ out.len()`.
                unsafe { _mm512_mask_storeu_ps(out.as_mut_ptr().add(c0), k, v) };
            }
        }
    }
}

/// [`exp_avx2`] at 16 lanes (the same operations, so the same results).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp_avx512<const N: usize>(x: [std::arch::x86_64::__m512; N]) -> [std::arch::x86_64::__m512; N] {
    use std::arch::x86_64::*;
    let mut out = [_mm512_setzero_ps(); N];
    for (o, &x) in out.iter_mut().zip(&x) {
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(-88.0)),
            _mm512_set1_ps(89.0),
        );
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
        let mut p = _mm512_set1_ps(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            0.166_666_65,
            0.5,
        ] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let r2 = _mm512_mul_ps(r, r);
        let p = _mm512_add_ps(_mm512_fmadd_ps(p, r2, r), _mm512_set1_ps(1.0));
        let pow2n = _mm512_slli_epi32::<23>(_mm512_add_epi32(
            _mm512_cvtps_epi32(n),
            _mm512_set1_epi32(127),
        ));
        *o = _mm512_mul_ps(p, _mm512_castsi512_ps(pow2n));
    }
    out
}
