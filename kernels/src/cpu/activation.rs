//! Elementwise activations, in place over `f32` slices: ReLU, SiLU, GELU (exact erf form and
//! tanh form). Also home of the vectorized `exp` the softmax and attention kernels share.
//!
//! Accuracy (measured against an f64 reference in the tests, finite inputs):
//! - `exp`: range reduction `x = n·ln2 + r`, |r| ≤ ln2/2, degree-7 Taylor polynomial, scaling
//!   by `2^n` split in two factors so subnormal results and overflow to `inf` come out right.
//!   Relative error ≤ 4e-7 (a few ulp); `exp(-inf) = 0`, NaN propagates.
//! - SiLU `x·σ(x) = x / (1 + e^{−x})`; GELU-tanh `0.5·x·(1 + tanh(u))` is evaluated through the
//!   identity `0.5·(1 + tanh(u)) = 1 / (1 + e^{−2u})`, `u = √(2/π)·(x + 0.044715·x³)`.
//!   Both inherit the relative accuracy of `exp`.
//! - GELU-erf `0.5·x·(1 + erf(x/√2))` = `x·(1 − ½·erfc(z))` for x ≥ 0 and `½·x·erfc(z)` for
//!   x < 0, `z = |x|/√2`, so the negative tail keeps its relative accuracy. `erfc(z) ≈
//!   t·exp(−z² + P(t))`, `t = 1/(1 + z/2)`, with P a degree-9 polynomial fitted for this crate
//!   (weighted least squares towards minimax on Chebyshev nodes over z ∈ [0, 10]; 4.5e-8
//!   relative error in exact arithmetic). `−z² = −½·x·x` is formed without rounding `z`.
//!
//! All three: relative error ≤ 1e-6 for x ≥ −3 and ≤ 1e-6 + 2.5e-7·|a| everywhere (tested on
//! every ISA), where `a` is the
//! argument of the exponential (−x, −2u, −x²/2). The second term is the f32 rounding of that
//! argument amplified by |a|; it only shows in the far negative tails (x < −4), where the
//! results are below 1e-6·|x| (e.g. GELU-tanh(−9.3) ≈ 2e-31, 6e-6 relative).

use crate::cpu::Cpu;
use crate::Isa;

/// An elementwise activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Activation {
    Relu,
    /// `x·σ(x)` (Llama's SwiGLU gate).
    Silu,
    /// Exact GELU, `0.5·x·(1 + erf(x/√2))` (PyTorch `nn.GELU()`, the ViTs of Prismatic).
    GeluErf,
    /// Tanh-approximated GELU (PyTorch `approximate='tanh'`, `gelu_pytorch_tanh`: Gemma, SigLIP
    /// in PaliGemma, the CogACT DiT).
    GeluTanh,
}

impl Activation {
    /// The activation of one value, with the same approximations as the slice kernels (the
    /// portable path).
    pub fn apply_scalar(self, x: f32) -> f32 {
        match self {
            Activation::Relu => relu1(x),
            Activation::Silu => silu1(x),
            Activation::GeluErf => gelu_erf1(x),
            Activation::GeluTanh => gelu_tanh1(x),
        }
    }
}

/// Applies `act` to every element of `x`, in place, on `cpu`'s ISA and threads.
pub fn activate(cpu: &Cpu, act: Activation, x: &mut [f32]) {
    const CHUNK: usize = 1 << 14;
    let isa = cpu.isa();
    if x.len() <= 2 * CHUNK || cpu.threads() == 1 {
        activate_with_isa(isa, act, x);
    } else {
        cpu.team()
            .for_each_chunk_mut(x, CHUNK, |_, c| activate_with_isa(isa, act, c));
    }
}

/// Applies `act` in place on the calling thread with the given ISA (for kernels that fuse an
/// activation into their own tiles). An ISA this CPU lacks falls back to the best it has.
/// The AVX-512 path computes lane for lane what the AVX2 path does, so the results do not
/// depend on which of the two runs.
pub fn activate_with_isa(isa: Isa, act: Activation, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa >= Isa::Avx512F && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F was detected just above.
        return unsafe { avx512::activate(act, x) };
    }
    activate_simd(Simd::for_isa(isa), act, x);
}

pub fn relu(cpu: &Cpu, x: &mut [f32]) {
    activate(cpu, Activation::Relu, x)
}

pub fn silu(cpu: &Cpu, x: &mut [f32]) {
    activate(cpu, Activation::Silu, x)
}

pub fn gelu_erf(cpu: &Cpu, x: &mut [f32]) {
    activate(cpu, Activation::GeluErf, x)
}

pub fn gelu_tanh(cpu: &Cpu, x: &mut [f32]) {
    activate(cpu, Activation::GeluTanh, x)
}

/// The vector path a kernel takes, resolved once per call from the context's [`Isa`].
/// `Avx2` is chosen only when AVX2 and FMA are detected at run time, which makes the
/// `target_feature` functions behind it sound to call. AVX-512 machines take the AVX2 path
/// of the kernels that dispatch on it; the activations have a 16-lane path of their own
/// ([`activate_with_isa`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Simd {
    Scalar,
    Avx2,
}

impl Simd {
    pub(crate) fn for_isa(isa: Isa) -> Simd {
        #[cfg(target_arch = "x86_64")]
        {
            if isa >= Isa::Avx2Fma
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Simd::Avx2;
            }
        }
        let _ = isa;
        Simd::Scalar
    }
}

fn activate_simd(simd: Simd, act: Activation, x: &mut [f32]) {
    match simd {
        Simd::Scalar => match act {
            Activation::Relu => x.iter_mut().for_each(|v| *v = relu1(*v)),
            Activation::Silu => x.iter_mut().for_each(|v| *v = silu1(*v)),
            Activation::GeluErf => x.iter_mut().for_each(|v| *v = gelu_erf1(*v)),
            Activation::GeluTanh => x.iter_mut().for_each(|v| *v = gelu_tanh1(*v)),
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Simd::Avx2` is only constructed after detecting AVX2 and FMA.
        Simd::Avx2 => unsafe { avx2::activate(act, x) },
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Avx2 => unreachable!("Simd::Avx2 is never selected off x86-64"),
    }
}

// ---- scalar definitions (the portable path and the reference for the vector paths) ----

pub(crate) const EXP_HI: f32 = 89.0; // e^89 overflows f32: the scaling produces inf
pub(crate) const EXP_LO: f32 = -110.0; // e^-110 underflows f32 to 0
const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split so that n·LN2_HI is exact for |n| < 2^15.
const LN2_HI: f32 = 0.693_359_4; // 355/512
const LN2_LO: f32 = -2.121_944_4e-4; // ln 2 − 355/512
const ROUND_MAGIC: f32 = 12_582_912.0; // 1.5·2^23: (v + M) − M rounds |v| < 2^22 to nearest
                                       // 1/k! for k = 2..7, Horner order from the highest degree.
const EXP_C: [f32; 6] = [
    1.0 / 5040.0,
    1.0 / 720.0,
    1.0 / 120.0,
    1.0 / 24.0,
    1.0 / 6.0,
    0.5,
];
// The softmax's e^x for x ≤ 0 (`exp_nonpositive_x`): below this, e^x < 2^−126.
#[cfg(target_arch = "x86_64")]
const EXP_NONPOS_LO: f32 = -87.33;
// e^r ≈ 1 + r·(1 + r·(c2 + r·(c3 + r·(c4 + r·c5)))) on |r| ≤ ln2/2, minimax in relative
// error (fitted by iteratively reweighted least squares on 4001 Chebyshev nodes; the
// fit's maximum relative error 1.05e-7), Horner order from c5 down, then the two 1s.
#[cfg(target_arch = "x86_64")]
const EXP_NONPOS_C: [f32; 6] = [
    0.008_312_524,
    0.041_890_115,
    0.166_671_14,
    0.499_992_3,
    1.0,
    1.0,
];
const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_TANH_C: f32 = 0.044_715;
const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
// erfc(z) ≈ t·exp(−z² + P(t)), t = 1/(1 + z/2); P's coefficients from degree 9 down to 0.
const ERFC_P: [f32; 10] = [
    0.142_216_16,
    -0.666_182,
    1.122_679_2,
    -0.651_615_56,
    -0.116_487_66,
    0.020_039_357,
    0.028_409_189,
    0.387_889_15,
    0.998_493_73,
    -1.265_441_5,
];

/// `e^x` for one value (the algorithm of the vector paths, without FMA).
#[inline(always)]
pub(crate) fn exp1(x: f32) -> f32 {
    let x = x.clamp(EXP_LO, EXP_HI); // NaN stays NaN
    let n = (x * LOG2E + ROUND_MAGIC) - ROUND_MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = EXP_C[0];
    for &c in &EXP_C[1..] {
        p = p * r + c;
    }
    let p = (p * r + 1.0) * r + 1.0;
    // n ∈ [−159, 128]: each half lies in the normal exponent range.
    let ni = n as i32;
    let n1 = ni >> 1;
    let n2 = ni - n1;
    p * pow2i(n1) * pow2i(n2)
}

#[inline(always)]
fn pow2i(n: i32) -> f32 {
    f32::from_bits(((n + 127) as u32) << 23)
}

#[inline(always)]
fn relu1(x: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        0.0
    }
}

#[inline(always)]
fn silu1(x: f32) -> f32 {
    x / (1.0 + exp1(-x))
}

#[inline(always)]
fn gelu_tanh1(x: f32) -> f32 {
    let u = SQRT_2_OVER_PI * (x + GELU_TANH_C * x * x * x);
    x / (1.0 + exp1(-2.0 * u))
}

#[inline(always)]
fn gelu_erf1(x: f32) -> f32 {
    let z = x.abs() * FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = ERFC_P[0];
    for &c in &ERFC_P[1..] {
        p = p * t + c;
    }
    let e = t * exp1(-0.5 * x * x + p); // erfc(z)
    if x >= 0.0 {
        x * (1.0 - 0.5 * e)
    } else {
        0.5 * x * e
    }
}

/// `x[i] = e^{x[i]}` in place on the given path (the tests' handle on the vector exp).
#[cfg(test)]
pub(crate) fn exp_slice(simd: Simd, x: &mut [f32]) {
    match simd {
        Simd::Scalar => x.iter_mut().for_each(|v| *v = exp1(*v)),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Simd::Avx2` is only constructed after detecting AVX2 and FMA.
        Simd::Avx2 => unsafe { avx2::exp_inplace(x) },
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Avx2 => unreachable!("Simd::Avx2 is never selected off x86-64"),
    }
}

/// Defines `unsafe fn name(args) -> Ret { body }` for each primitive, with the width's target
/// features `$tf` and `#[inline]`: the one place a width names its intrinsics.
#[cfg(target_arch = "x86_64")]
macro_rules! lane_primitives {
    ($tf:literal, $($name:ident($($arg:ident: $ty:ty),*) -> $ret:ty => $body:expr),* $(,)?) => {
        $(
            #[inline]
            #[target_feature(enable = $tf)]
            unsafe fn $name($($arg: $ty),*) -> $ret {
                $body
            }
        )*
    };
}

/// The lane-group functions of one vector width, written once: `exp_x`,
/// `exp_nonpositive_x`, `relu_x`, `silu_x`, `gelu_tanh_x` and `gelu_erf_x` on `N` vectors `V` side by side (see `avx2::each`), from
/// the width's primitives (`lane_primitives!`), compiled with its target features `$tf`.
/// Every width runs the same operations in the same order, so a lane's result does not
/// depend on the width.
#[cfg(target_arch = "x86_64")]
macro_rules! lane_group_fns {
    ($tf:literal) => {
        /// `e^x` lane-wise on `N` vectors; see the module docs for accuracy.
        #[inline]
        #[target_feature(enable = $tf)]
        unsafe fn exp_x<const N: usize>(x: [V; N]) -> [V; N] {
            // min/max return their second operand when either is NaN: NaN propagates.
            let x = each!(N, |i| min(splat(EXP_HI), x[i]));
            let x = each!(N, |i| max(splat(EXP_LO), x[i]));
            let n = each!(N, |i| round_nearest(mul(x[i], splat(LOG2E))));
            let r = each!(N, |i| fnmadd(n[i], splat(LN2_HI), x[i]));
            let r = each!(N, |i| fnmadd(n[i], splat(LN2_LO), r[i]));
            let mut p = [splat(EXP_C[0]); N];
            for &c in &EXP_C[1..] {
                p = each!(N, |i| fmadd(p[i], r[i], splat(c)));
            }
            let one = splat(1.0);
            let p = each!(N, |i| fmadd(p[i], r[i], one));
            let p = each!(N, |i| fmadd(p[i], r[i], one));
            each!(N, |i| {
                let (s1, s2) = pow2_halves(n[i]);
                mul(mul(p[i], s1), s2)
            })
        }

        /// `e^x` lane-wise for `x ≤ 0` — a score minus its running maximum, the softmax's
        /// only argument — cheaper than `exp_x`: one exponent scaling instead of two, and a
        /// degree-5 minimax polynomial (relative error ≤ 1.1e-7 on the reduced range, about
        /// 2 ulp after f32 rounding) instead of degree 7. Results below 2^−126
        /// (`x < −87.33`, and `−inf`: a masked score) are exactly 0; NaN propagates.
        /// `x > 0` is outside the contract.
        #[inline]
        #[target_feature(enable = $tf)]
        unsafe fn exp_nonpositive_x<const N: usize>(x: [V; N]) -> [V; N] {
            let lo = splat(EXP_NONPOS_LO);
            // NaN stays NaN (max returns its second operand).
            let xc = each!(N, |i| max(lo, x[i]));
            // t = x·log2e + 1.5·2²³: its low mantissa bits hold n = round(x·log2e) ∈ [−126, 0].
            let magic = splat(ROUND_MAGIC);
            let t = each!(N, |i| fmadd(xc[i], splat(LOG2E), magic));
            let n = each!(N, |i| sub(t[i], magic));
            let r = each!(N, |i| fnmadd(n[i], splat(LN2_HI), xc[i]));
            let r = each!(N, |i| fnmadd(n[i], splat(LN2_LO), r[i]));
            let mut p = [splat(EXP_NONPOS_C[0]); N];
            for &c in &EXP_NONPOS_C[1..] {
                p = each!(N, |i| fmadd(p[i], r[i], splat(c)));
            }
            each!(N, |i| zero_below(
                x[i],
                lo,
                mul(p[i], pow2_of_rounded(t[i]))
            ))
        }

        #[inline]
        #[target_feature(enable = $tf)]
        unsafe fn relu_x<const N: usize>(x: [V; N]) -> [V; N] {
            // max(x, 0) with 0 second: NaN maps to 0, like the scalar `x > 0 ? x : 0`.
            each!(N, |i| max(x[i], zero()))
        }

        #[inline]
        #[target_feature(enable = $tf)]
        unsafe fn silu_x<const N: usize>(x: [V; N]) -> [V; N] {
            let e = exp_x(each!(N, |i| sub(zero(), x[i])));
            each!(N, |i| div(x[i], add(splat(1.0), e[i])))
        }

        #[inline]
        #[target_feature(enable = $tf)]
        unsafe fn gelu_tanh_x<const N: usize>(x: [V; N]) -> [V; N] {
            let x3 = each!(N, |i| mul(mul(x[i], x[i]), x[i]));
            let inner = each!(N, |i| fmadd(splat(GELU_TANH_C), x3[i], x[i]));
            let e = exp_x(each!(N, |i| mul(splat(-2.0 * SQRT_2_OVER_PI), inner[i])));
            each!(N, |i| div(x[i], add(splat(1.0), e[i])))
        }

        #[inline]
        #[target_feature(enable = $tf)]
        unsafe fn gelu_erf_x<const N: usize>(x: [V; N]) -> [V; N] {
            let one = splat(1.0);
            let half = splat(0.5);
            let z = each!(N, |i| mul(abs(x[i]), splat(FRAC_1_SQRT_2)));
            let t = each!(N, |i| div(one, fmadd(half, z[i], one)));
            let mut p = [splat(ERFC_P[0]); N];
            for &c in &ERFC_P[1..] {
                p = each!(N, |i| fmadd(p[i], t[i], splat(c)));
            }
            // −x²/2 + P(t) with a single rounding.
            let arg = each!(N, |i| fmadd(mul(splat(-0.5), x[i]), x[i], p[i]));
            let e = exp_x(arg);
            each!(N, |i| {
                let e = mul(t[i], e[i]);
                let pos = mul(x[i], fnmadd(half, e, one));
                let neg = mul(mul(half, x[i]), e);
                select_nonnegative(x[i], pos, neg)
            })
        }
    };
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    //! AVX2+FMA versions, 8 lanes. Tails go through a zero-padded 8-lane buffer so every
    //! element sees the same arithmetic.
    use std::arch::x86_64::*;

    use super::*;

    /// `each!(N, |i| e)` is `[e(0), …, e(N−1)]`: one step of a lane-group function (the
    /// `…8x` functions below), issued for all `N` independent vectors before the next step.
    /// An activation's dependency chain (GELU-erf: a division, nine dependent FMAs, then
    /// the exponential) is longer than the out-of-order window covers, so one vector at a
    /// time waits on its own latencies; `N` chains side by side fill the FMA pipes. Lane
    /// for lane the arithmetic does not depend on `N`.
    macro_rules! each {
        ($n:expr, |$i:ident| $e:expr) => {{
            let mut out = [std::arch::x86_64::_mm256_setzero_ps(); $n];
            for $i in 0..$n {
                out[$i] = $e;
            }
            out
        }};
    }
    pub(crate) use each;

    /// `e^x` lane-wise; see the module docs for accuracy.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn exp8(x: __m256) -> __m256 {
        exp_x([x])[0]
    }

    /// The vector of this width, and the primitives [`lane_group_fns`] builds on.
    type V = __m256;
    lane_primitives! {
        "avx2,fma",
        splat(x: f32) -> V => _mm256_set1_ps(x),
        zero() -> V => _mm256_setzero_ps(),
        add(a: V, b: V) -> V => _mm256_add_ps(a, b),
        sub(a: V, b: V) -> V => _mm256_sub_ps(a, b),
        mul(a: V, b: V) -> V => _mm256_mul_ps(a, b),
        div(a: V, b: V) -> V => _mm256_div_ps(a, b),
        fmadd(a: V, b: V, c: V) -> V => _mm256_fmadd_ps(a, b, c),
        fnmadd(a: V, b: V, c: V) -> V => _mm256_fnmadd_ps(a, b, c),
        min(a: V, b: V) -> V => _mm256_min_ps(a, b),
        max(a: V, b: V) -> V => _mm256_max_ps(a, b),
        abs(x: V) -> V => _mm256_and_ps(x, _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff))),
        round_nearest(x: V) -> V => _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x),
        select_nonnegative(x: V, pos: V, neg: V) -> V => {
            _mm256_blendv_ps(neg, pos, _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_setzero_ps()))
        },
        pow2_halves(n: V) -> (V, V) => {
            let ni = _mm256_cvtps_epi32(n);
            let n1 = _mm256_srai_epi32::<1>(ni);
            let n2 = _mm256_sub_epi32(ni, n1);
            let bias = _mm256_set1_epi32(127);
            (
                _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n1, bias))),
                _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n2, bias))),
            )
        },
        // `v` where `x ≥ lo` or `x` is NaN (unordered, so NaN is not masked to 0), else 0.
        zero_below(x: V, lo: V, v: V) -> V => _mm256_and_ps(v, _mm256_cmp_ps::<_CMP_NLT_UQ>(x, lo)),
        // 2^n from t = n + 1.5·2²³: (bits(t) + 127) << 23 keeps only n + 127 in the exponent
        // field, for n + 127 ∈ [1, 254].
        pow2_of_rounded(t: V) -> V => {
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                _mm256_castps_si256(t),
                _mm256_set1_epi32(127),
            )))
        },
    }
    lane_group_fns!("avx2,fma");

    /// `e^x` lane-wise for `x ≤ 0`, the softmax's argument (`exp_nonpositive_x`, see
    /// [`lane_group_fns`]): about 2 ulp, exactly 0 below 2^−126 and for `−inf`, NaN
    /// propagates.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn exp8_nonpositive(x: __m256) -> __m256 {
        exp_nonpositive_x([x])[0]
    }

    /// Applies a lane-group function to a slice in place: eight vectors at a time (the best
    /// of 2, 4 and 8 for GELU-erf on Zen 2: 2.8 → 1.3 ns per value), then
    /// single vectors, then the tail through a zero-padded 8-lane buffer.
    macro_rules! map_lanes {
        ($x:expr, $f:ident) => {{
            const GROUP: usize = 8;
            let x: &mut [f32] = $x;
            let mut groups = x.chunks_exact_mut(8 * GROUP);
            for g in &mut groups {
                let v: [__m256; GROUP] = each!(GROUP, |i| _mm256_loadu_ps(g.as_ptr().add(8 * i)));
                let y = $f(v);
                for (i, yi) in y.iter().enumerate() {
                    _mm256_storeu_ps(g.as_mut_ptr().add(8 * i), *yi);
                }
            }
            let mut chunks = groups.into_remainder().chunks_exact_mut(8);
            for c in &mut chunks {
                let [y] = $f([_mm256_loadu_ps(c.as_ptr())]);
                _mm256_storeu_ps(c.as_mut_ptr(), y);
            }
            let rem = chunks.into_remainder();
            if !rem.is_empty() {
                let mut buf = [0.0f32; 8];
                buf[..rem.len()].copy_from_slice(rem);
                let [y] = $f([_mm256_loadu_ps(buf.as_ptr())]);
                _mm256_storeu_ps(buf.as_mut_ptr(), y);
                rem.copy_from_slice(&buf[..rem.len()]);
            }
        }};
    }

    /// In-place activation. Caller guarantees AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn activate(act: Activation, x: &mut [f32]) {
        // Loads and stores stay inside `chunks_exact_mut` chunks or the local buffer.
        match act {
            Activation::Relu => map_lanes!(x, relu_x),
            Activation::Silu => map_lanes!(x, silu_x),
            Activation::GeluErf => map_lanes!(x, gelu_erf_x),
            Activation::GeluTanh => map_lanes!(x, gelu_tanh_x),
        }
    }

    /// `x[i] = e^{x[i]}` in place. Caller guarantees AVX2 and FMA.
    #[cfg(test)]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn exp_inplace(x: &mut [f32]) {
        map_lanes!(x, exp_x)
    }

    /// `x[i] = e^{x[i]}` in place with [`exp8_nonpositive`]. Caller guarantees AVX2 and FMA.
    #[cfg(test)]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn exp_nonpositive_inplace(x: &mut [f32]) {
        map_lanes!(x, exp_nonpositive_x)
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    //! AVX-512F versions, 16 lanes, lane for lane the arithmetic of the AVX2 path.
    use std::arch::x86_64::*;

    use super::*;

    /// [`super::avx2::each`] for 16-lane vectors.
    macro_rules! each {
        ($n:expr, |$i:ident| $e:expr) => {{
            let mut out = [std::arch::x86_64::_mm512_setzero_ps(); $n];
            for $i in 0..$n {
                out[$i] = $e;
            }
            out
        }};
    }
    pub(crate) use each;

    /// [`super::avx2::exp8_nonpositive`] on 16 lanes (the same operations, so the same
    /// results): `e^x` for `x ≤ 0`, the softmax's argument.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn exp16_nonpositive(x: __m512) -> __m512 {
        exp_nonpositive_x([x])[0]
    }

    /// The vector of this width, and the primitives [`lane_group_fns`] builds on.
    type V = __m512;
    lane_primitives! {
        "avx512f",
        splat(x: f32) -> V => _mm512_set1_ps(x),
        zero() -> V => _mm512_setzero_ps(),
        add(a: V, b: V) -> V => _mm512_add_ps(a, b),
        sub(a: V, b: V) -> V => _mm512_sub_ps(a, b),
        mul(a: V, b: V) -> V => _mm512_mul_ps(a, b),
        div(a: V, b: V) -> V => _mm512_div_ps(a, b),
        fmadd(a: V, b: V, c: V) -> V => _mm512_fmadd_ps(a, b, c),
        fnmadd(a: V, b: V, c: V) -> V => _mm512_fnmadd_ps(a, b, c),
        min(a: V, b: V) -> V => _mm512_min_ps(a, b),
        max(a: V, b: V) -> V => _mm512_max_ps(a, b),
        abs(x: V) -> V => _mm512_and_ps(x, _mm512_castsi512_ps(_mm512_set1_epi32(0x7fff_ffff))),
        round_nearest(x: V) -> V => _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x),
        // NaN compares false and takes `neg`, as `blendv` does on the AVX2 path.
        select_nonnegative(x: V, pos: V, neg: V) -> V => {
            _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_setzero_ps()), neg, pos)
        },
        pow2_halves(n: V) -> (V, V) => {
            let ni = _mm512_cvtps_epi32(n);
            let n1 = _mm512_srai_epi32::<1>(ni);
            let n2 = _mm512_sub_epi32(ni, n1);
            let bias = _mm512_set1_epi32(127);
            (
                _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n1, bias))),
                _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n2, bias))),
            )
        },
        zero_below(x: V, lo: V, v: V) -> V => {
            _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_NLT_UQ>(x, lo), v)
        },
        pow2_of_rounded(t: V) -> V => {
            _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(
                _mm512_castps_si512(t),
                _mm512_set1_epi32(127),
            )))
        },
    }
    lane_group_fns!("avx512f");

    /// Applies a lane-group function to a slice in place: eight vectors at a time (as the
    /// AVX2 path), then single vectors, then the tail as one vector whose missing lanes a
    /// masked load fills with zeros and a masked store leaves out.
    macro_rules! map_lanes {
        ($x:expr, $f:ident) => {{
            const GROUP: usize = 8;
            let x: &mut [f32] = $x;
            let mut groups = x.chunks_exact_mut(16 * GROUP);
            for g in &mut groups {
                let v: [__m512; GROUP] = each!(GROUP, |i| _mm512_loadu_ps(g.as_ptr().add(16 * i)));
                let y = $f(v);
                for (i, yi) in y.iter().enumerate() {
                    _mm512_storeu_ps(g.as_mut_ptr().add(16 * i), *yi);
                }
            }
            let mut chunks = groups.into_remainder().chunks_exact_mut(16);
            for c in &mut chunks {
                let [y] = $f([_mm512_loadu_ps(c.as_ptr())]);
                _mm512_storeu_ps(c.as_mut_ptr(), y);
            }
            let rem = chunks.into_remainder();
            if !rem.is_empty() {
                let k: __mmask16 = (1u16 << rem.len()) - 1;
                let [y] = $f([_mm512_maskz_loadu_ps(k, rem.as_ptr())]);
                _mm512_mask_storeu_ps(rem.as_mut_ptr(), k, y);
            }
        }};
    }

    /// In-place activation. Caller guarantees AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn activate(act: Activation, x: &mut [f32]) {
        // Full loads and stores stay inside `chunks_exact_mut` chunks; the tail's masked
        // ones touch only its `rem.len() < 16` elements.
        match act {
            Activation::Relu => map_lanes!(x, relu_x),
            Activation::Silu => map_lanes!(x, silu_x),
            Activation::GeluErf => map_lanes!(x, gelu_erf_x),
            Activation::GeluTanh => map_lanes!(x, gelu_tanh_x),
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn activations_equal_the_avx2_path_bit_for_bit() {
            if !(std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"))
            {
                eprintln!("SKIPPED: this CPU has no AVX-512F to compare with AVX2");
                return;
            }
            // Dense over the range that matters, both tails, the special values, and a
            // length that leaves groups, single vectors and a 13-lane tail.
            let mut xs: Vec<f32> = vec![
                f32::NEG_INFINITY,
                f32::INFINITY,
                f32::NAN,
                0.0,
                -0.0,
                1e-30,
                -1e-30,
                f32::MAX,
                f32::MIN,
                -87.5,
                88.9,
                -120.0,
                9.3,
                -9.3,
            ];
            xs.extend((0..20_000).map(|i| -40.0 + i as f32 * 0.004));
            xs.truncate(16 * 8 * 150 + 16 * 3 + 13);
            for act in [
                Activation::Relu,
                Activation::Silu,
                Activation::GeluErf,
                Activation::GeluTanh,
            ] {
                let (mut a, mut b) = (xs.clone(), xs.clone());
                // SAFETY: AVX-512F, AVX2 and FMA were detected above.
                unsafe {
                    activate(act, &mut a);
                    super::super::avx2::activate(act, &mut b);
                }
                for ((x, a), b) in xs.iter().zip(&a).zip(&b) {
                    assert!(
                        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                        "{act:?}({x}): avx512 {a}, avx2 {b}"
                    );
                }
            }
        }

        #[test]
        fn the_16_lane_exp_equals_exp8_lane_for_lane() {
            if !(std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"))
            {
                return; // nothing to compare on this CPU
            }
            let mut xs: Vec<f32> = (0..4096).map(|i| -120.0 + i as f32 * 0.0521).collect();
            xs.extend([
                f32::NEG_INFINITY,
                f32::INFINITY,
                f32::NAN,
                0.0,
                -0.0,
                1e-30,
                88.9,
                -87.5,
                -103.0,
                -109.9,
                0.5,
                -0.5,
                3.0,
                -3.0,
                7.0,
                11.0,
            ]);
            for chunk in xs.chunks_exact(16) {
                let (mut a, mut b) = ([0.0f32; 16], [0.0f32; 16]);
                // SAFETY: AVX-512F, AVX2 and FMA were detected; 16-float buffers.
                unsafe {
                    let [v] = exp_x([_mm512_loadu_ps(chunk.as_ptr())]);
                    _mm512_storeu_ps(a.as_mut_ptr(), v);
                    for h in 0..2 {
                        let v = super::super::avx2::exp8(_mm256_loadu_ps(chunk[8 * h..].as_ptr()));
                        _mm256_storeu_ps(b[8 * h..].as_mut_ptr(), v);
                    }
                }
                for ((x, a), b) in chunk.iter().zip(a).zip(b) {
                    assert!(
                        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                        "exp({x}): avx512 {a}, avx2 {b}"
                    );
                }
            }
        }
        #[test]
        fn exp16_nonpositive_equals_exp8_nonpositive_lane_for_lane() {
            if !(std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"))
            {
                eprintln!("SKIPPED: this CPU has no AVX-512F to compare with AVX2");
                return;
            }
            // The contract's range x ≤ 0, densely, its cut-off, and the special values.
            let mut xs: Vec<f32> = (0..8192).map(|i| -100.0 + i as f32 * 0.01221).collect();
            xs.extend([
                f32::NEG_INFINITY,
                f32::NAN,
                0.0,
                -0.0,
                -1e-30,
                -87.33,
                -87.34,
                -87.329,
                -86.0,
                -0.3465736,
                -0.3465735,
                f32::MIN,
                -1e-7,
                -20.0,
                -3.0,
                -0.5,
            ]);
            assert!(xs.len().is_multiple_of(16));
            for chunk in xs.chunks_exact(16) {
                let (mut a, mut b) = ([0.0f32; 16], [0.0f32; 16]);
                // SAFETY: AVX-512F, AVX2 and FMA were detected; 16-float buffers.
                unsafe {
                    let v = exp16_nonpositive(_mm512_loadu_ps(chunk.as_ptr()));
                    _mm512_storeu_ps(a.as_mut_ptr(), v);
                    for h in 0..2 {
                        let x = _mm256_loadu_ps(chunk[8 * h..].as_ptr());
                        let v = super::super::avx2::exp8_nonpositive(x);
                        _mm256_storeu_ps(b[8 * h..].as_mut_ptr(), v);
                    }
                }
                for ((x, a), b) in chunk.iter().zip(a).zip(b) {
                    assert!(
                        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                        "exp({x}): avx512 {a}, avx2 {b}"
                    );
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// erf in f64: Maclaurin series for |z| < 2.5 (terms ≤ e^{z²}, so ≥ 13 correct digits),
    /// Laplace continued fraction for erfc beyond.
    pub(crate) fn erf_f64(z: f64) -> f64 {
        if z < 0.0 {
            return -erf_f64(-z);
        }
        if z < 2.5 {
            let mut term = z;
            let mut sum = z;
            let z2 = z * z;
            for n in 1..200 {
                term *= -z2 / n as f64;
                let t = term / (2 * n + 1) as f64;
                sum += t;
                if t.abs() < 1e-17 * sum.abs() {
                    break;
                }
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            1.0 - erfc_f64(z)
        }
    }

    /// erfc in f64 for z ≥ 2.5 (continued fraction, evaluated bottom-up), else 1 − erf.
    pub(crate) fn erfc_f64(z: f64) -> f64 {
        if z < 2.5 {
            return 1.0 - erf_f64(z);
        }
        // erfc z = e^{−z²}/√π · 1/(z + (1/2)/(z + 1/(z + (3/2)/(z + …))))
        let mut f = z;
        for k in (1..300).rev() {
            f = z + (k as f64 / 2.0) / f;
        }
        (-z * z).exp() / (std::f64::consts::PI.sqrt() * f)
    }

    fn reference(act: Activation, x: f64) -> f64 {
        match act {
            Activation::Relu => x.max(0.0),
            Activation::Silu => x / (1.0 + (-x).exp()),
            Activation::GeluTanh => {
                // 0.5·(1 + tanh u) written as a logistic: f64 tanh rounds to −1 for u < −19.
                let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
                x / (1.0 + (-2.0 * u).exp())
            }
            Activation::GeluErf => {
                let z = x / std::f64::consts::SQRT_2;
                if x >= 0.0 {
                    x * (1.0 - 0.5 * erfc_f64(z))
                } else {
                    0.5 * x * erfc_f64(-z)
                }
            }
        }
    }

    /// Tolerance at `x` (see the module docs): relative `1e-6 + 2.5e-7·|a|`, where `a` is the
    /// argument of the exponential in the formula (its own f32 rounding, ~4 ulp, is amplified
    /// by |a|: visible only in the far negative tails); absolute floor 1e-36 for results that
    /// are subnormal or flushed.
    fn tolerance(act: Activation, x: f64, r: f64) -> f64 {
        let a = match act {
            Activation::Relu => return 0.0,
            Activation::Silu => x.abs(),
            Activation::GeluTanh => {
                (2.0 * (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).abs()
            }
            Activation::GeluErf => x * x / 2.0,
        };
        (1e-6 + 2.5e-7 * a) * r.abs() + 1e-36
    }

    fn inputs() -> Vec<f32> {
        // Dense grid over [−12, 12] plus awkward values; length not a multiple of 8.
        let mut v: Vec<f32> = (0..24_001).map(|i| -12.0 + i as f32 * 1e-3).collect();
        v.extend([
            0.0, -0.0, 1e-30, -1e-30, 1e-7, -1e-7, 30.0, 80.0, -20.0, -100.0,
        ]);
        v
    }

    const ALL: [Activation; 4] = [
        Activation::Relu,
        Activation::Silu,
        Activation::GeluErf,
        Activation::GeluTanh,
    ];

    #[test]
    fn erf_reference_is_sane() {
        // Values of erf/erfc to 16 digits (from CPython's math.erf / math.erfc).
        assert!((erf_f64(0.5) - 0.520_499_877_813_046_5).abs() < 1e-15);
        assert!((erf_f64(1.0) - 0.842_700_792_949_714_9).abs() < 1e-15);
        assert!((erfc_f64(3.0) / 2.209_049_699_858_543_8e-5 - 1.0).abs() < 1e-13);
        assert!((erfc_f64(2.49) / (1.0 - erf_f64(2.49)) - 1.0).abs() < 1e-10);
        assert!((erfc_f64(2.51) / 3.857_054_817_242_798e-4 - 1.0).abs() < 1e-13);
        assert!((erfc_f64(5.0) / 1.537_459_794_428_035e-12 - 1.0).abs() < 1e-13);
        // continuity across the switch
        assert!((erfc_f64(2.5 - 1e-12) / erfc_f64(2.5) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn activations_match_f64_reference_on_every_isa() {
        let xs = inputs();
        for isa in Isa::available() {
            for act in ALL {
                let mut y = xs.clone();
                activate_with_isa(isa, act, &mut y);
                let (mut worst, mut at) = (0.0f64, 0.0f32);
                for (&x, &v) in xs.iter().zip(&y) {
                    let r = reference(act, x as f64);
                    let err = (v as f64 - r).abs();
                    let tol = tolerance(act, x as f64, r);
                    assert!(err <= tol, "{isa} {act:?} x={x}: got {v}, want {r}");
                    // Away from the tails, plain 1e-6 relative.
                    if x >= -3.0 {
                        assert!(err <= 1e-6 * r.abs() + 1e-36, "{isa} {act:?} x={x}");
                    }
                    if r.abs() > 1e-30 && err / r.abs() > worst {
                        (worst, at) = (err / r.abs(), x);
                    }
                }
                eprintln!("{isa} {act:?}: worst relative error {worst:.2e} at x = {at}");
            }
        }
    }

    #[test]
    fn lane_groups_compute_what_single_vectors_do() {
        // The vector paths take eight vectors at a time, then single vectors, then a padded
        // tail; a one-value slice goes through the tail alone. Every value must come out
        // bit for bit as it does alone, wherever it sits in the slice (3 groups, 5 single
        // vectors, a 3-value tail).
        let xs: Vec<f32> = (0..3 * 64 + 5 * 8 + 3)
            .map(|i| ((i * 7919) % 997) as f32 * 0.013 - 6.5)
            .collect();
        for isa in Isa::available() {
            for act in ALL {
                let mut y = xs.clone();
                activate_with_isa(isa, act, &mut y);
                for (i, (&x, &v)) in xs.iter().zip(&y).enumerate() {
                    let mut alone = [x];
                    activate_with_isa(isa, act, &mut alone);
                    assert_eq!(
                        v.to_bits(),
                        alone[0].to_bits(),
                        "{isa} {act:?} at {i}, x={x}"
                    );
                }
            }
        }
    }

    #[test]
    fn threads_and_scalar_agree_with_slice_kernel() {
        let xs: Vec<f32> = (0..100_003)
            .map(|i| ((i * 7919) % 2001) as f32 * 0.01 - 10.0)
            .collect();
        for isa in Isa::available() {
            let mut single = xs.clone();
            activate_with_isa(isa, Activation::GeluTanh, &mut single);
            for threads in [1, 2] {
                let cpu = Cpu::with_isa(isa, Some(threads)).unwrap();
                let mut y = xs.clone();
                gelu_tanh(&cpu, &mut y);
                assert_eq!(y, single, "{isa} threads={threads}");
            }
        }
        let mut s = xs.clone();
        activate_with_isa(Isa::Portable, Activation::Silu, &mut s);
        for (&x, &v) in xs.iter().zip(&s) {
            assert_eq!(Activation::Silu.apply_scalar(x), v);
        }
    }

    #[test]
    fn exp_matches_f64_and_handles_the_ends() {
        let xs: Vec<f32> = (0..40_001)
            .map(|i| -100.0 + i as f32 * 0.0047)
            .chain([
                f32::NEG_INFINITY,
                f32::INFINITY,
                88.7,
                89.5,
                -87.5,
                -103.0,
                -120.0,
            ])
            .collect();
        for isa in Isa::available() {
            let mut y = xs.clone();
            exp_slice(Simd::for_isa(isa), &mut y);
            for (&x, &v) in xs.iter().zip(&y) {
                let r = (x as f64).exp();
                if r > f32::MAX as f64 {
                    assert_eq!(v, f32::INFINITY, "{isa} x={x}");
                } else if r < f32::MIN_POSITIVE as f64 {
                    // subnormal range: absolute error within one subnormal step
                    assert!((v as f64 - r).abs() <= 1.5e-45, "{isa} x={x}: {v} vs {r}");
                } else {
                    assert!((v as f64 - r).abs() <= 4e-7 * r, "{isa} x={x}: {v} vs {r}");
                }
            }
            let mut nan = [f32::NAN; 3];
            exp_slice(Simd::for_isa(isa), &mut nan);
            assert!(nan.iter().all(|v| v.is_nan()), "{isa}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn softmax_exp_matches_f64_on_nonpositive_arguments() {
        if Simd::for_isa(Isa::Avx2Fma) != Simd::Avx2 {
            eprintln!("skipped: this CPU has no AVX2+FMA for the softmax exp");
            return;
        }
        // Dense over [−90, 0] (every reduced argument, both ends of the flush), the
        // reduction's ±ln2/2 boundaries at several n, and the special values.
        let ln2 = std::f32::consts::LN_2;
        let xs: Vec<f32> = (0..90_001)
            .map(|i| -(i as f32) * 0.001)
            .chain((1..126).flat_map(|n| {
                let b = -(n as f32 + 0.5) * ln2;
                [
                    b,
                    f32::from_bits(b.to_bits() + 1),
                    f32::from_bits(b.to_bits() - 1),
                ]
            }))
            .chain([0.0, -0.0, -1e-30, -87.3, -87.34, -87.5, -103.0, -1e30])
            .chain([f32::NEG_INFINITY])
            .collect();
        let mut y = xs.clone();
        // SAFETY: AVX2 and FMA were detected above.
        unsafe { avx2::exp_nonpositive_inplace(&mut y) };
        for (&x, &v) in xs.iter().zip(&y) {
            if x < EXP_NONPOS_LO {
                assert_eq!(v.to_bits(), 0, "x={x}: {v} must flush to +0");
            } else {
                // Measured ≤ 1.8e-7 (the fit's 1.05e-7 plus the f32 roundings).
                let r = (x as f64).exp();
                assert!((v as f64 - r).abs() <= 2e-7 * r, "x={x}: {v} vs {r}");
            }
        }
        let mut nan = [f32::NAN; 8];
        // SAFETY: as above.
        unsafe { avx2::exp_nonpositive_inplace(&mut nan) };
        assert!(nan.iter().all(|v| v.is_nan()));
    }
}
