//! AVX2 moves between token-major rows (q, k, v, out) and the microkernel's panels, by
//! 8 × 8 register transposes: the scalar loops they replace stored one float per cycle
//! at a stride, which on short sequences (a DiT's 17 tokens) cost more than the products.
//! Each does exactly the arithmetic of the scalar path it stands for (the same products,
//! or none), so results are bit for bit those of the scalar loops. The AVX2 (`mr` 6,
//! `nr` 16) and the AVX-512 (`mr` 12, `nr` 32) contexts both take them: 8-lane groups
//! cover either tile.

use std::arch::x86_64::*;

use crate::cpu::gemm::avx2::transpose8;

/// Channels `c0 .. c0 + 8` of up to 8 token rows (row `j` at `rows[j]`), transposed:
/// lane `j` of output `c` is row `j`'s channel `c0 + c`; lanes past `rows.len()` are 0.
///
/// # Safety
/// AVX2 is available, `rows.len() ≤ 8`, and each row is valid for reads at `c0 .. c0 + 8`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn rows_transposed(rows: &[*const f32], c0: usize) -> [__m256; 8] {
    debug_assert!(rows.len() <= 8);
    // SAFETY: each present row holds `c0 + 8` floats (caller contract).
    let r = std::array::from_fn(|j| match rows.get(j) {
        Some(p) => unsafe { _mm256_loadu_ps(p.add(c0)) },
        None => _mm256_setzero_ps(),
    });
    transpose8(r)
}

/// `qb[c·nr + g + j] = src(g + j)[c] · scale` for the panel's `rows` columns and `c < d`:
/// token rows written as the columns of a B panel. Columns from `rows` up to the next
/// multiple of 8 are written 0.
///
/// # Safety
/// AVX2 is available; `nr` is a multiple of 8, `rows ≤ nr`, `qb.len() ≥ d·nr`, and each
/// `src(n)` (`n < rows`) is valid for `d` reads.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn put_columns(
    qb: &mut [f32],
    nr: usize,
    rows: usize,
    d: usize,
    scale: f32,
    src: impl Fn(usize) -> *const f32,
) {
    assert!(nr.is_multiple_of(8) && rows <= nr && qb.len() >= d * nr);
    let d8 = d / 8 * 8;
    let sc = _mm256_set1_ps(scale);
    for g in (0..rows).step_by(8) {
        let n = (rows - g).min(8);
        let at: [*const f32; 8] =
            std::array::from_fn(|j| if j < n { src(g + j) } else { std::ptr::null() });
        for c0 in (0..d8).step_by(8) {
            // SAFETY: `c0 + 8 ≤ d` floats of each present row (caller contract); the 8
            // stores of 8 floats at `(c0 + c)·nr + g`, `g + 8 ≤ nr`, stay below `d·nr`.
            unsafe {
                for (c, v) in rows_transposed(&at[..n], c0).into_iter().enumerate() {
                    let o = qb.as_mut_ptr().add((c0 + c) * nr + g);
                    _mm256_storeu_ps(o, _mm256_mul_ps(v, sc));
                }
            }
        }
        for c in d8..d {
            for (j, &p) in at.iter().enumerate().take(n) {
                // SAFETY: `c < d` (caller contract).
                qb[c * nr + g + j] = unsafe { *p.add(c) } * scale;
            }
        }
    }
}

/// `dst(g + j)[c] = acc[c·nr + g + j] · inv[g + j]` for the panel's `rows` columns and
/// `c < d`: the columns of an accumulator panel written back as token rows.
///
/// # Safety
/// AVX2 is available; `nr` is a multiple of 8, `rows ≤ nr ≤ inv.len()`,
/// `acc.len() ≥ d·nr`, and each `dst(n)` (`n < rows`) is valid for `d` writes.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn take_columns(
    acc: &[f32],
    nr: usize,
    rows: usize,
    d: usize,
    inv: &[f32],
    dst: impl Fn(usize) -> *mut f32,
) {
    assert!(nr.is_multiple_of(8) && rows <= nr && rows <= inv.len() && acc.len() >= d * nr);
    let d8 = d / 8 * 8;
    for g in (0..rows).step_by(8) {
        let n = (rows - g).min(8);
        let at: [*mut f32; 8] = std::array::from_fn(|j| {
            if j < n {
                dst(g + j)
            } else {
                std::ptr::null_mut()
            }
        });
        for c0 in (0..d8).step_by(8) {
            // SAFETY: the 8 loads at `(c0 + c)·nr + g`, `c0 + c < d`, `g + 8 ≤ nr`, stay
            // inside `acc`; each present row takes `c0 + 8 ≤ d` floats (caller contract).
            unsafe {
                let a: [__m256; 8] =
                    std::array::from_fn(|c| _mm256_loadu_ps(acc.as_ptr().add((c0 + c) * nr + g)));
                for (j, v) in transpose8(a).into_iter().enumerate().take(n) {
                    let s = _mm256_set1_ps(inv[g + j]);
                    _mm256_storeu_ps(at[j].add(c0), _mm256_mul_ps(v, s));
                }
            }
        }
        for c in d8..d {
            for (j, &p) in at.iter().enumerate().take(n) {
                // SAFETY: `c < d` (caller contract).
                unsafe { *p.add(c) = acc[c * nr + g + j] * inv[g + j] };
            }
        }
    }
}

/// Lanes `0 .. w` of `v` to `o .. o + w`, `w ≤ 8`: one store for the widths the key
/// panels take (8 and 4 for `mr` 12, 6 for `mr` 6).
///
/// # Safety
/// AVX2 is available and `o` is valid for `w` writes.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn store_lanes(o: *mut f32, v: __m256, w: usize) {
    // SAFETY: `o .. o + w` is writable (caller contract); each arm writes exactly `w`.
    unsafe {
        match w {
            8 => _mm256_storeu_ps(o, v),
            4 => _mm_storeu_ps(o, _mm256_castps256_ps128(v)),
            6 => {
                _mm_storeu_ps(o, _mm256_castps256_ps128(v));
                let hi = _mm_castps_si128(_mm256_extractf128_ps::<1>(v));
                std::ptr::write_unaligned(o.add(4) as *mut i64, _mm_cvtsi128_si64(hi));
            }
            _ => {
                let mut lanes = [0.0f32; 8];
                _mm256_storeu_ps(lanes.as_mut_ptr(), v);
                std::ptr::copy_nonoverlapping(lanes.as_ptr(), o, w);
            }
        }
    }
}

/// One A panel of `mr` keys (the microkernel's `mr`, at most 16): `dst[c·mr + j] =
/// src(j)[c]` for `j < keys`, `c < d`, in groups of 8 keys. Lanes `keys .. mr` of a group
/// that holds a key are written 0; the caller has zeroed the groups past the last key.
///
/// # Safety
/// AVX2 is available; `keys ≤ mr ≤ 16`, `dst.len() ≥ mr·d`, and each `src(j)`
/// (`j < keys`) is valid for `d` reads.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn pack_key_panel(
    dst: &mut [f32],
    mr: usize,
    keys: usize,
    d: usize,
    src: impl Fn(usize) -> *const f32,
) {
    assert!(keys <= mr && mr <= 16 && dst.len() >= mr * d);
    let d8 = d / 8 * 8;
    for k0 in (0..keys).step_by(8) {
        let (w, n) = ((mr - k0).min(8), (keys - k0).min(8));
        let at: [*const f32; 8] =
            std::array::from_fn(|j| if j < n { src(k0 + j) } else { std::ptr::null() });
        for c0 in (0..d8).step_by(8) {
            // SAFETY: `c0 + 8 ≤ d` floats of each present key; channel `c0 + c`'s `w`
            // floats at `(c0 + c)·mr + k0`, `k0 + w ≤ mr`, lie below `mr·d`.
            unsafe {
                for (c, v) in rows_transposed(&at[..n], c0).into_iter().enumerate() {
                    store_lanes(dst.as_mut_ptr().add((c0 + c) * mr + k0), v, w);
                }
            }
        }
        for c in d8..d {
            for (j, &p) in at.iter().enumerate().take(n) {
                // SAFETY: `c < d` (caller contract).
                dst[c * mr + k0 + j] = unsafe { *p.add(c) };
            }
        }
    }
}
