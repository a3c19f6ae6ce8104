//! AVX-512F microkernel: a `12 × 32` tile held in 24 zmm accumulators (two 16-wide B
//! vectors and one broadcast A value per step: 27 of the 32 zmm registers).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

pub(crate) const MR: usize = 12;
pub(crate) const NR: usize = 32;

/// The kernels of the first `R = 1 ..= 12` rows of a panel, by `R − 1`: an edge panel
/// (`m mod 12` rows) computes and writes only its rows.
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

/// `C[0..R, 0..32] (+)= Σ_k A[k, 0..R]ᵀ · B[k, 0..32]` over packed panels: the full
/// tile with `R = 12`, an edge panel's first rows with less (the A panel keeps its stride
/// of 12).
///
/// # Safety
/// The CPU supports AVX-512F; `a` points to `kc · 12` floats, `b` to `kc · 32` floats,
/// `c` to an `R × 32` tile with row stride `ldc` valid for reads and writes; `R ≤ 12`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn kernel<const R: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    prefetch_tile(c, ldc, R);
    let mut a = a;
    let mut b = b;
    for _ in 0..kc {
        // SAFETY: `k < kc`, so `b[0..32]` and `a[0..12]` lie inside the packed panels.
        unsafe {
            let b0 = _mm512_loadu_ps(b);
            let b1 = _mm512_loadu_ps(b.add(16));
            for (i, acc_i) in acc.iter_mut().enumerate() {
                let ai = _mm512_set1_ps(*a.add(i));
                acc_i[0] = _mm512_fmadd_ps(ai, b0, acc_i[0]);
                acc_i[1] = _mm512_fmadd_ps(ai, b1, acc_i[1]);
            }
            a = a.add(MR);
            b = b.add(NR);
        }
    }
    // SAFETY: the caller's contract is store_tile's.
    unsafe { store_tile(&acc, c, ldc, accumulate) };
}

/// Fetches the rows of an `rows × 32` C tile while the depth loop runs, as in the AVX2
/// kernel (`avx2.rs` says why). A row of 32 floats spans two or three lines.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) fn prefetch_tile(c: *const f32, ldc: usize, rows: usize) {
    for i in 0..rows {
        // A prefetch is a hint and never faults, whatever the address.
        let row = c.wrapping_add(i * ldc) as *const i8;
        _mm_prefetch::<_MM_HINT_T0>(row);
        _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(64));
        _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(NR * 4 - 1));
    }
}

/// `C[i, 0..32] (+)= acc[i]` for the tile's `acc.len()` rows.
///
/// # Safety
/// Row `i < acc.len()` of the tile at `c` (row stride `ldc`) is valid for 32 floats of
/// reads and writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn store_tile(acc: &[[__m512; 2]], c: *mut f32, ldc: usize, accumulate: bool) {
    for (i, acc_i) in acc.iter().enumerate() {
        // SAFETY: row `i` of the tile is valid for 32 floats (caller contract).
        unsafe {
            let crow = c.add(i * ldc);
            let (mut v0, mut v1) = (acc_i[0], acc_i[1]);
            if accumulate {
                v0 = _mm512_add_ps(v0, _mm512_loadu_ps(crow));
                v1 = _mm512_add_ps(v1, _mm512_loadu_ps(crow.add(16)));
            }
            _mm512_storeu_ps(crow, v0);
            _mm512_storeu_ps(crow.add(16), v1);
        }
    }
}
