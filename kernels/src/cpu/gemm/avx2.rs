//! AVX2 + FMA microkernel: a `6 × 16` tile held in 12 ymm accumulators (two 8-wide B
//! vectors and one broadcast A value per step: 15 of the 16 ymm registers).
//!
//! On Zen1 a 256-bit FMA issues as two 128-bit halves, so one ymm FMA retires per cycle;
//! 12 independent accumulators cover the 5-cycle FMA latency, and the two loads plus six
//! broadcasts per step stay well under the two load ports.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

#[cfg(target_arch = "x86_64")]
use super::pack::{self, Lane};
#[cfg(target_arch = "x86_64")]
use crate::{FloatDType, WeightView};

pub(crate) const MR: usize = 6;
pub(crate) const NR: usize = 16;

/// The kernels of the first `R = 1 ..= 6` rows of a panel, by `R − 1`: an edge panel
/// (`m mod 6` rows) computes and writes only its rows.
#[cfg(target_arch = "x86_64")]
pub(crate) static EDGE: [super::tile::KernelFn; MR] = [
    kernel::<1>,
    kernel::<2>,
    kernel::<3>,
    kernel::<4>,
    kernel::<5>,
    kernel::<6>,
];

/// `C[0..R, 0..16] (+)= Σ_k A[k, 0..R]ᵀ · B[k, 0..16]` over packed panels: the full
/// tile with `R = 6`, an edge panel's first rows with less (the A panel keeps its stride
/// of 6).
///
/// # Safety
/// The CPU supports AVX2 and FMA; `a` points to `kc · 6` floats, `b` to `kc · 16` floats,
/// `c` to an `R × 16` tile with row stride `ldc` valid for reads and writes; `R ≤ 6`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn kernel<const R: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    // The C tile's rows (one row stride apart, so each its own line or two, often in L3 or
    // memory once the output outgrows L2) are fetched while the depth loop runs: loaded only
    // after it, they stalled the core at every tile. On Zen 2 at 2 threads this sped the
    // gated MLP 11–18 % (its partial-sum scratch is twice the output) and a 4096 × 4096
    // GEMM 14 % at M = 605, timed in alternating processes; outputs that stay in L2 did not
    // move (docs/performance.md, 2026-12-24 afternoon).
    for i in 0..R {
        // SAFETY: a prefetch is a hint and never faults; the row is valid memory anyway.
        unsafe {
            let row = c.add(i * ldc) as *const i8;
            _mm_prefetch::<_MM_HINT_T0>(row);
            _mm_prefetch::<_MM_HINT_T0>(row.add(NR * 4 - 1));
        }
    }
    let mut a = a;
    let mut b = b;
    for _ in 0..kc {
        // SAFETY: `k < kc`, so `b[0..16]` and `a[0..6]` lie inside the packed panels.
        unsafe {
            let b0 = _mm256_loadu_ps(b);
            let b1 = _mm256_loadu_ps(b.add(8));
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let ai = _mm256_broadcast_ss(&*a.add(i));
                acc_i[0] = _mm256_fmadd_ps(ai, b0, acc_i[0]);
                acc_i[1] = _mm256_fmadd_ps(ai, b1, acc_i[1]);
            }
            a = a.add(MR);
            b = b.add(NR);
        }
    }
    for (i, acc_i) in acc.iter().enumerate() {
        // SAFETY: row `i < R` of the tile is valid for 16 floats (caller contract).
        unsafe {
            let crow = c.add(i * ldc);
            let (mut v0, mut v1) = (acc_i[0], acc_i[1]);
            if accumulate {
                v0 = _mm256_add_ps(v0, _mm256_loadu_ps(crow));
                v1 = _mm256_add_ps(v1, _mm256_loadu_ps(crow.add(8)));
            }
            _mm256_storeu_ps(crow, v0);
            _mm256_storeu_ps(crow.add(8), v1);
        }
    }
}

/// Loads 8 consecutive stored elements at `p` as f32 (unaligned).
///
/// # Safety
/// AVX2 and F16C are available and `p` is valid for 8 elements of `dtype`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
#[inline]
unsafe fn load8(p: *const u8, dtype: FloatDType) -> __m256 {
    // SAFETY: the caller guarantees 8 readable elements at `p`; unaligned loads.
    unsafe {
        match dtype {
            FloatDType::F32 => _mm256_loadu_ps(p as *const f32),
            // bf16 is the top half of an f32: widen to 32 bits and shift into place.
            FloatDType::BF16 => {
                let h = _mm_loadu_si128(p as *const __m128i);
                _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16))
            }
            FloatDType::F16 => _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)),
        }
    }
}

/// The 8 × 8 transpose of `r`: lane `j` of output `i` is lane `i` of `r[j]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
pub(crate) fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// [`pack::pack_b_lanes`] with 8 × 8 register transposes: each group of 8 lanes reads 8
/// consecutive depths of 8 stored rows and writes them as 8 panel rows.
///
/// # Safety
/// AVX2 and F16C are available. The lanes' element ranges `[start, start + kc)` lie inside
/// their views (as for the portable packer, which checks this with slicing).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
pub(crate) unsafe fn pack_b_lanes(dst: &mut [f32], kc: usize, lanes: &[Option<Lane<'_>>]) {
    let nr = lanes.len();
    assert!(dst.len() >= kc * nr && nr.is_multiple_of(8));
    let k8 = kc / 8 * 8;
    for (g, group) in lanes.chunks_exact(8).enumerate() {
        // The lanes' runs are bounds-checked once there; the loop below stays inside them.
        let Some((dtype, src)) = pack::lane_group::<8>(group, kc) else {
            for (jj, lane) in group.iter().enumerate() {
                pack::pack_lane(dst, kc, nr, g * 8 + jj, lane.as_ref(), 0);
            }
            continue;
        };
        let sz = dtype.size_bytes();
        let out = dst.as_mut_ptr();
        for k in (0..k8).step_by(8) {
            // SAFETY: `k + 8 ≤ kc`, so each row read stays in its checked slice, and the
            // 8 stores of 8 floats at `(k + i)·nr + 8g` stay below `kc · nr ≤ dst.len()`.
            unsafe {
                let r: [__m256; 8] = std::array::from_fn(|j| load8(src[j].add(k * sz), dtype));
                let cols = transpose8(r);
                for (i, c) in cols.iter().enumerate() {
                    _mm256_storeu_ps(out.add((k + i) * nr + g * 8), *c);
                }
            }
        }
        for (jj, lane) in group.iter().enumerate() {
            pack::pack_lane(dst, kc, nr, g * 8 + jj, lane.as_ref(), k8);
        }
    }
}

/// Depths ahead whose stored-row runs [`pack_b_krows`] prefetches: each depth of a block is
/// another stored row (its own page for a 1024-wide f32 Wᵀ), and kept input channels make
/// the rows irregular, so the hardware prefetchers do not run ahead. On Zen 2 at 2 threads
/// it sped the dense and the r = 0.4 kept-channel transposed GEMM alike, 5–20 % at M = 50
/// and 0–7 % at M = 605.
const PREFETCH_DEPTHS: usize = 6;

/// [`pack::pack_b_krows`] with 8-wide loads and conversions.
///
/// # Safety
/// AVX2 and F16C are available; `nr` is a multiple of 8. (Every row range is bounds-checked
/// once per depth and pass; `dst` is indexed by checked slices.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
pub(crate) unsafe fn pack_b_krows(
    dst: &mut [f32],
    nr: usize,
    kc: usize,
    jn: usize,
    view: WeightView<'_>,
    row_start: impl Fn(usize) -> usize,
    cols: usize,
) {
    assert!(nr.is_multiple_of(8) && dst.len() >= jn * kc * nr);
    let dtype = view.dtype();
    let sz = dtype.size_bytes();
    let bytes = view.bytes();
    let full = (cols / nr).min(jn);
    for g0 in (0..full).step_by(pack::KROWS_GROUP) {
        let g1 = (g0 + pack::KROWS_GROUP).min(full);
        let run_bytes = (g1 - g0) * nr * sz;
        for kk in 0..kc {
            if kk + PREFETCH_DEPTHS < kc {
                let ahead = (row_start(kk + PREFETCH_DEPTHS) + g0 * nr) * sz;
                for line in (0..run_bytes).step_by(64) {
                    // A hint, which never faults: the run this pass reads PREFETCH_DEPTHS
                    // depths later.
                    let p = bytes.as_ptr().wrapping_add(ahead + line);
                    _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
                }
            }
            let s = row_start(kk);
            // The pass's run of this stored row, checked once.
            let run = &bytes[(s + g0 * nr) * sz..(s + g1 * nr) * sz];
            for p in g0..g1 {
                let row = &mut dst[(p * kc + kk) * nr..][..nr];
                for v in (0..nr).step_by(8) {
                    // SAFETY: `(p − g0)·nr + v + 8 ≤ (g1 − g0)·nr` elements: inside `run`;
                    // `v + 8 ≤ nr = row.len()`.
                    unsafe {
                        let src = run.as_ptr().add(((p - g0) * nr + v) * sz);
                        _mm256_storeu_ps(row.as_mut_ptr().add(v), load8(src, dtype));
                    }
                }
            }
        }
    }
    if full < jn {
        // The partial panel and any past the end: the portable packer.
        let off = full * kc * nr;
        pack::pack_b_krows(
            &mut dst[off..],
            nr,
            kc,
            jn - full,
            view,
            |kk| row_start(kk) + full * nr,
            cols - full * nr,
        );
    }
}

/// [`pack::pack_a`] for `mr` a multiple of 2 (AVX2's 6, AVX-512's 12): each full panel is
/// read 8 depths at a time from groups of 4 rows (then 2), transposed in registers, and
/// written as contiguous depth rows of the panel. Panels with rows past the end of X and
/// depth tails go through the portable packer.
///
/// # Safety
/// AVX2 is available; `mr` is even; `dst`, `x`, `rows` and `ks` satisfy the contract of
/// [`pack::pack_a`] (rows and columns inside `x`, `dst` of the panels' size).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn pack_a(
    dst: &mut [f32],
    x: &[f32],
    ldx: usize,
    rows: std::ops::Range<usize>,
    ks: std::ops::Range<usize>,
    mr: usize,
) {
    debug_assert!(mr.is_multiple_of(2));
    let kc = ks.len();
    for (p, panel) in dst.chunks_exact_mut(mr * kc).enumerate() {
        let r0 = rows.start + p * mr;
        if r0 + mr > rows.end {
            // The edge panel: zero rows past the end.
            pack::pack_a(panel, x, ldx, r0..rows.end, ks.clone(), mr);
            continue;
        }
        let k8 = kc - kc % 8;
        for k in (0..k8).step_by(8) {
            let col = ks.start + k;
            let mut i = 0;
            while i + 4 <= mr {
                // SAFETY: rows r0+i .. r0+i+4 < rows.end and columns col .. col+8 ≤ ks.end
                // lie inside `x`; the panel holds kc·mr floats and (k+7)·mr + i + 4 ≤ kc·mr.
                unsafe {
                    let row = |d: usize| _mm256_loadu_ps(x.as_ptr().add((r0 + i + d) * ldx + col));
                    let (a, b, c, d) = (row(0), row(1), row(2), row(3));
                    let (ab_lo, ab_hi) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
                    let (cd_lo, cd_hi) = (_mm256_unpacklo_ps(c, d), _mm256_unpackhi_ps(c, d));
                    let pd = _mm256_castps_pd;
                    // Depths (j, j + 4) in the (low, high) halves.
                    let t = [
                        _mm256_castpd_ps(_mm256_unpacklo_pd(pd(ab_lo), pd(cd_lo))),
                        _mm256_castpd_ps(_mm256_unpackhi_pd(pd(ab_lo), pd(cd_lo))),
                        _mm256_castpd_ps(_mm256_unpacklo_pd(pd(ab_hi), pd(cd_hi))),
                        _mm256_castpd_ps(_mm256_unpackhi_pd(pd(ab_hi), pd(cd_hi))),
                    ];
                    let out = panel.as_mut_ptr().add(k * mr + i);
                    for (j, tj) in t.iter().enumerate() {
                        _mm_storeu_ps(out.add(j * mr), _mm256_castps256_ps128(*tj));
                        _mm_storeu_ps(out.add((j + 4) * mr), _mm256_extractf128_ps::<1>(*tj));
                    }
                }
                i += 4;
            }
            if i < mr {
                // SAFETY: as above, for the last 2 rows (mr is even).
                unsafe {
                    let row = |d: usize| _mm256_loadu_ps(x.as_ptr().add((r0 + i + d) * ldx + col));
                    let (a, b) = (row(0), row(1));
                    // (a_j, b_j) pairs: depths 0,1,4,5 in lo, 2,3,6,7 in hi.
                    let (lo, hi) = (
                        _mm256_castps_pd(_mm256_unpacklo_ps(a, b)),
                        _mm256_castps_pd(_mm256_unpackhi_ps(a, b)),
                    );
                    let out = panel.as_mut_ptr().add(k * mr + i) as *mut f64;
                    let at = |j: usize| out.byte_add(j * mr * 4);
                    let (lo0, lo1) = (_mm256_castpd256_pd128(lo), _mm256_extractf128_pd::<1>(lo));
                    let (hi0, hi1) = (_mm256_castpd256_pd128(hi), _mm256_extractf128_pd::<1>(hi));
                    _mm_storel_pd(at(0), lo0);
                    _mm_storeh_pd(at(1), lo0);
                    _mm_storel_pd(at(2), hi0);
                    _mm_storeh_pd(at(3), hi0);
                    _mm_storel_pd(at(4), lo1);
                    _mm_storeh_pd(at(5), lo1);
                    _mm_storel_pd(at(6), hi1);
                    _mm_storeh_pd(at(7), hi1);
                }
            }
        }
        for k in k8..kc {
            for i in 0..mr {
                panel[k * mr + i] = x[(r0 + i) * ldx + ks.start + k];
            }
        }
    }
}
