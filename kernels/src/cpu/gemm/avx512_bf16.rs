//! AVX-512-BF16 microkernel (`vdpbf16ps`) and its packers: the `12 × 32` tile of the
//! AVX-512F kernel, 24 zmm accumulators in f32, but each step multiplies a bf16 *pair* of
//! depths (see the pair layout in [`super::pack`]): two B words of 16 columns and one
//! broadcast A word per row, so one instruction does 32 multiply-adds where `vfmadd` does
//! 16, and a B micro-panel of `kc` depths is half the bytes of an f32 one.
//!
//! `vdpbf16ps` computes `acc + a.lo·b.lo + a.hi·b.hi` in f32 with bf16 denormals read as
//! zero and round to nearest even, whatever MXCSR says; the packers round X and the
//! weights (f32, f16) to bf16 to nearest even, and read bf16 weights as stored.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

#[cfg(target_arch = "x86_64")]
use super::avx2::transpose8;
#[cfg(target_arch = "x86_64")]
use super::avx512::{prefetch_tile, store_tile};
#[cfg(target_arch = "x86_64")]
use super::pack::{self, Lane};
#[cfg(target_arch = "x86_64")]
use crate::{FloatDType, WeightView};

pub(crate) const MR: usize = super::avx512::MR;
pub(crate) const NR: usize = super::avx512::NR;

/// The kernels of the first `R = 1 ..= 12` rows of a panel, by `R − 1`.
#[cfg(target_arch = "x86_64")]
pub(crate) static EDGE: [super::tile::KernelFn; MR] = [
    kernel::<1>,
    kernel::<2>,
    kernel::<3>,
    kernel::<4>,
    kernel::<5>,
    kernel::<6>,
    kernel::<7>,
    kernel::<8>,
    kernel::<9>,
    kernel::<10>,
    kernel::<11>,
    kernel::<12>,
];

/// `C[0..R, 0..32] (+)= Σ_kp A[kp, 0..R]ᵀ · B[kp, 0..32]` over `kw` bf16-pair words of
/// packed panels (`kw = ⌈kc/2⌉`; the A panel keeps its stride of 12 words).
///
/// # Safety
/// The CPU supports AVX-512F and AVX-512-BF16; `a` points to `kw · 12` words, `b` to
/// `kw · 32` words, `c` to an `R × 32` f32 tile with row stride `ldc` valid for reads and
/// writes; `R ≤ 12`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn kernel<const R: usize>(
    kw: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    prefetch_tile(c, ldc, R);
    let (mut a, mut b) = (a as *const i32, b as *const i32);
    for _ in 0..kw {
        // SAFETY: `kp < kw`, so `b[0..32]` and `a[0..12]` lie inside the packed panels; a
        // word's bits are a bf16 pair whatever the f32 type of the buffer says.
        unsafe {
            let b0 = as_bf16(_mm512_loadu_si512(b as *const __m512i));
            let b1 = as_bf16(_mm512_loadu_si512(b.add(16) as *const __m512i));
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let ai = as_bf16(_mm512_set1_epi32(*a.add(i)));
                acc_i[0] = _mm512_dpbf16_ps(acc_i[0], ai, b0);
                acc_i[1] = _mm512_dpbf16_ps(acc_i[1], ai, b1);
            }
            a = a.add(MR);
            b = b.add(NR);
        }
    }
    // SAFETY: the caller's contract is store_tile's.
    unsafe { store_tile(&acc, c, ldc, accumulate) };
}

/// 16 bf16 pairs as the operand type of `vdpbf16ps` (the same 512 bits).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn as_bf16(v: __m512i) -> __m512bh {
    // SAFETY: both are plain 64-byte vectors; every bit pattern is valid for both.
    unsafe { std::mem::transmute::<__m512i, __m512bh>(v) }
}

/// 16 consecutive stored elements at `p` as bf16 bits: bf16 as stored, f32 and f16 rounded
/// to nearest even.
///
/// # Safety
/// AVX-512F and AVX-512-BF16 are available and `p` is valid for 16 elements of `dtype`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn load16_bf16(p: *const u8, dtype: FloatDType) -> __m256i {
    // SAFETY: the caller guarantees 16 readable elements at `p`; unaligned loads.
    unsafe {
        let round = |v: __m512| std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(v));
        match dtype {
            FloatDType::BF16 => _mm256_loadu_si256(p as *const __m256i),
            FloatDType::F32 => round(_mm512_loadu_ps(p as *const f32)),
            FloatDType::F16 => round(_mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))),
        }
    }
}

/// [`pack::pack_lane_pairs`] for a whole micro-panel with 8 × 8 word transposes: each group
/// of 8 lanes reads 16 consecutive depths (8 pair words) of 8 stored rows and writes them
/// as 8 panel rows; the depth tail and mixed groups go through the scalar packer.
///
/// # Safety
/// AVX-512F and AVX-512-BF16 are available. The lanes' element ranges `[start, start + kc)`
/// lie inside their views (bounds-checked once here by slicing).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn pack_b_lanes(dst: &mut [f32], kc: usize, lanes: &[Option<Lane<'_>>]) {
    let nr = lanes.len();
    let kw = kc.div_ceil(2);
    assert!(dst.len() >= kw * nr && nr.is_multiple_of(8));
    // Words whose two depths both exist, in whole groups of 8.
    let w8 = kc / 2 / 8 * 8;
    for (g, group) in lanes.chunks_exact(8).enumerate() {
        let Some((dtype, src)) = pack::lane_group::<8>(group, kc) else {
            for (jj, lane) in group.iter().enumerate() {
                pack::pack_lane_pairs(dst, kc, nr, g * 8 + jj, lane.as_ref(), 0);
            }
            continue;
        };
        let sz = dtype.size_bytes();
        let out = dst.as_mut_ptr();
        for kp in (0..w8).step_by(8) {
            // SAFETY: `2·(kp + 8) ≤ kc`, so each 16-element read stays in its checked
            // slice; the 8 stores of 8 words at `(kp + i)·nr + 8g` stay below `kw · nr`.
            unsafe {
                let r: [__m256; 8] = std::array::from_fn(|j| {
                    _mm256_castsi256_ps(load16_bf16(src[j].add(2 * kp * sz), dtype))
                });
                for (i, c) in transpose8(r).iter().enumerate() {
                    _mm256_storeu_ps(out.add((kp + i) * nr + g * 8), *c);
                }
            }
        }
        for (jj, lane) in group.iter().enumerate() {
            pack::pack_lane_pairs(dst, kc, nr, g * 8 + jj, lane.as_ref(), w8);
        }
    }
}

/// Depth pairs ahead whose stored rows [`pack_b_krows`] prefetches (as the AVX2 packer,
/// which says why).
const PREFETCH_WORDS: usize = 3;

/// [`pack::pack_b_krows_pairs`] with 16-wide loads: word `kp` of a panel row interleaves
/// the stored rows of depths `2·kp` and `2·kp + 1`, 16 columns per step.
///
/// # Safety
/// AVX-512F and AVX-512-BF16 are available; `nr` is a multiple of 16. (Every row range is
/// bounds-checked once per word and pass; `dst` is indexed by checked slices.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn pack_b_krows(
    dst: &mut [f32],
    nr: usize,
    kc: usize,
    jn: usize,
    view: WeightView<'_>,
    row_start: impl Fn(usize) -> usize,
    cols: usize,
) {
    let kw = kc.div_ceil(2);
    assert!(nr.is_multiple_of(16) && dst.len() >= jn * kw * nr);
    let dtype = view.dtype();
    let sz = dtype.size_bytes();
    let bytes = view.bytes();
    let full = (cols / nr).min(jn);
    for g0 in (0..full).step_by(pack::KROWS_GROUP) {
        let g1 = (g0 + pack::KROWS_GROUP).min(full);
        let run_bytes = (g1 - g0) * nr * sz;
        let run = |k: usize| {
            let s = row_start(k);
            &bytes[(s + g0 * nr) * sz..(s + g1 * nr) * sz]
        };
        for kp in 0..kw {
            for k in [2 * (kp + PREFETCH_WORDS), 2 * (kp + PREFETCH_WORDS) + 1] {
                if k < kc {
                    let ahead = (row_start(k) + g0 * nr) * sz;
                    for line in (0..run_bytes).step_by(64) {
                        // A hint, which never faults: a run this pass reads later.
                        let p = bytes.as_ptr().wrapping_add(ahead + line);
                        _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
                    }
                }
            }
            let lo = run(2 * kp);
            let hi = (2 * kp + 1 < kc).then(|| run(2 * kp + 1));
            for p in g0..g1 {
                let row = &mut dst[(p * kw + kp) * nr..][..nr];
                for v in (0..nr).step_by(16) {
                    let at = ((p - g0) * nr + v) * sz;
                    // SAFETY: `(p − g0)·nr + v + 16 ≤ (g1 − g0)·nr` elements: inside both
                    // runs; `v + 16 ≤ nr = row.len()`.
                    unsafe {
                        let wide = |run: &[u8]| {
                            _mm512_cvtepu16_epi32(load16_bf16(run.as_ptr().add(at), dtype))
                        };
                        let mut w = wide(lo);
                        if let Some(hi) = hi {
                            w = _mm512_or_si512(w, _mm512_slli_epi32::<16>(wide(hi)));
                        }
                        _mm512_storeu_si512(row.as_mut_ptr().add(v) as *mut __m512i, w);
                    }
                }
            }
        }
    }
    if full < jn {
        // The partial panel and any past the end: the scalar packer.
        pack::pack_b_krows_pairs(
            &mut dst[full * kw * nr..],
            nr,
            kc,
            jn - full,
            view,
            |kk| row_start(kk) + full * nr,
            cols - full * nr,
        );
    }
}

/// [`pack::pack_a_pairs`] for full panels of `mr ≤ 16` rows (even): 16 depths of each row
/// are rounded to 8 pair words in one conversion, and the `mr × 8` words are transposed
/// into the panel by the AVX2 A packer (which moves 32-bit lanes without touching their
/// bits). Edge panels and the depth tail go through the scalar packer.
///
/// # Safety
/// AVX-512F and AVX-512-BF16 are available; `mr` is even and at most 16; `dst`, `x`,
/// `rows` and `ks` satisfy the contract of [`pack::pack_a_pairs`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn pack_a(
    dst: &mut [f32],
    x: &[f32],
    ldx: usize,
    rows: std::ops::Range<usize>,
    ks: std::ops::Range<usize>,
    mr: usize,
) {
    assert!(mr.is_multiple_of(2) && mr <= 16);
    let kc = ks.len();
    let kw = kc.div_ceil(2);
    let w8 = kc / 2 / 8 * 8;
    let mut words = [0.0f32; 16 * 8];
    for (p, panel) in dst.chunks_exact_mut(mr * kw).enumerate() {
        let r0 = rows.start + p * mr;
        if r0 + mr > rows.end {
            pack::pack_a_pairs(panel, x, ldx, r0..rows.end, ks.clone(), mr);
            continue;
        }
        for kp in (0..w8).step_by(8) {
            for i in 0..mr {
                let src = &x[(r0 + i) * ldx + ks.start + 2 * kp..][..16];
                // SAFETY: 16 floats of the checked slice; 8 words into `words[8i..8i + 8]`.
                unsafe {
                    let w = _mm512_cvtneps_pbh(_mm512_loadu_ps(src.as_ptr()));
                    let w = std::mem::transmute::<__m256bh, __m256>(w);
                    _mm256_storeu_ps(words.as_mut_ptr().add(8 * i), w);
                }
            }
            // SAFETY: AVX2 is implied by AVX-512F; `words` is an `mr × 8` matrix and the
            // destination holds its 8 × mr transpose.
            unsafe {
                super::avx2::pack_a(
                    &mut panel[kp * mr..(kp + 8) * mr],
                    &words[..mr * 8],
                    8,
                    0..mr,
                    0..8,
                    mr,
                )
            };
        }
        for kp in w8..kw {
            for i in 0..mr {
                let row = (r0 + i) * ldx + ks.start;
                panel[kp * mr + i] = pack::run_word(kc, kp, |k| x[row + k]);
            }
        }
    }
}
