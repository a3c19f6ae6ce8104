//! Row softmax in f32, numerically stable (`exp(x − max)`), in place over a row-major
//! `rows × cols` buffer.
//!
//! A row whose entries are all `−inf` (everything masked) becomes all zeros, not NaN.
//! `+inf` or NaN entries give NaN rows.

use crate::cpu::activation::{exp1, Simd};
use crate::cpu::Cpu;
use crate::error::check_len;
use crate::KernelError;

/// Softmax over each row of the row-major `x` (`x.len() / cols` rows), in place.
pub fn softmax_rows(cpu: &Cpu, x: &mut [f32], cols: usize) -> Result<(), KernelError> {
    if cols == 0 {
        return Err(KernelError::Shape {
            op: "softmax_rows",
            detail: "cols must be positive".into(),
        });
    }
    let rows = x.len() / cols;
    check_len("softmax_rows", "x", rows * cols, x.len())?;
    let simd = Simd::for_isa(cpu.isa());
    // ~64K elements per task.
    let rows_per_task = (65_536 / cols).max(1);
    if rows <= rows_per_task || cpu.threads() == 1 {
        x.chunks_exact_mut(cols).for_each(|r| softmax_row(simd, r));
    } else {
        cpu.team()
            .for_each_chunk_mut(x, rows_per_task * cols, |_, block| {
                block
                    .chunks_exact_mut(cols)
                    .for_each(|r| softmax_row(simd, r))
            });
    }
    Ok(())
}

fn softmax_row(simd: Simd, row: &mut [f32]) {
    let m = row_max(simd, row);
    if m == f32::NEG_INFINITY {
        row.fill(0.0);
        return;
    }
    let s = exp_shift_sum(simd, row, m);
    let inv = 1.0 / s;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// The maximum of `x` (`−inf` for an empty or all-`−inf` slice).
pub(crate) fn row_max(simd: Simd, x: &[f32]) -> f32 {
    match simd {
        Simd::Scalar => x.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Simd::Avx2` is only constructed after detecting AVX2 and FMA.
        Simd::Avx2 => unsafe { avx2::row_max(x) },
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Avx2 => unreachable!("Simd::Avx2 is never selected off x86-64"),
    }
}

/// `x[j] = exp(x[j] − m)` in place; returns `Σ_j x[j]` (f32 accumulation over lanes).
/// `m` must be finite; `−inf` entries become 0.
pub(crate) fn exp_shift_sum(simd: Simd, x: &mut [f32], m: f32) -> f32 {
    match simd {
        Simd::Scalar => {
            let mut acc = [0.0f32; 8];
            let mut chunks = x.chunks_exact_mut(8);
            for c in &mut chunks {
                for (a, v) in acc.iter_mut().zip(c.iter_mut()) {
                    *v = exp1(*v - m);
                    *a += *v;
                }
            }
            for (a, v) in acc.iter_mut().zip(chunks.into_remainder()) {
                *v = exp1(*v - m);
                *a += *v;
            }
            ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `Simd::Avx2` is only constructed after detecting AVX2 and FMA.
        Simd::Avx2 => unsafe { avx2::exp_shift_sum(x, m) },
        #[cfg(not(target_arch = "x86_64"))]
        Simd::Avx2 => unreachable!("Simd::Avx2 is never selected off x86-64"),
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use crate::cpu::activation::avx2::exp8;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
        _mm_cvtss_f32(s)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn hmax(v: __m256) -> f32 {
        let s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_max_ss(s, _mm_shuffle_ps::<1>(s, s));
        _mm_cvtss_f32(s)
    }

    /// Caller guarantees AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row_max(x: &[f32]) -> f32 {
        let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
        let chunks = x.chunks_exact(8);
        let rem = chunks.remainder();
        for c in chunks {
            // In bounds: `c` has exactly 8 elements.
            m = _mm256_max_ps(m, _mm256_loadu_ps(c.as_ptr()));
        }
        rem.iter().fold(hmax(m), |a, &v| a.max(v))
    }

    /// Caller guarantees AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn exp_shift_sum(x: &mut [f32], m: f32) -> f32 {
        let mv = _mm256_set1_ps(m);
        let mut acc = _mm256_setzero_ps();
        let mut chunks = x.chunks_exact_mut(8);
        for c in &mut chunks {
            // In bounds: `c` has exactly 8 elements.
            let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr()), mv));
            _mm256_storeu_ps(c.as_mut_ptr(), e);
            acc = _mm256_add_ps(acc, e);
        }
        let rem = chunks.into_remainder();
        if !rem.is_empty() {
            // Pad with −inf: exp gives 0 and adds nothing to the sum.
            let mut buf = [f32::NEG_INFINITY; 8];
            buf[..rem.len()].copy_from_slice(rem);
            let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(buf.as_ptr()), mv));
            _mm256_storeu_ps(buf.as_mut_ptr(), e);
            rem.copy_from_slice(&buf[..rem.len()]);
            acc = _mm256_add_ps(acc, e);
        }
        hsum(acc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;

    fn reference(row: &[f32]) -> Vec<f64> {
        let m = row.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
        if m == f64::NEG_INFINITY {
            return vec![0.0; row.len()];
        }
        let e: Vec<f64> = row.iter().map(|&v| (v as f64 - m).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().map(|v| v / s).collect()
    }

    fn data(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 40.0 - 20.0
            })
            .collect()
    }

    /// Tolerance: 2e-6 relative to each probability plus 1e-7 absolute (f32 exp ≤ 4e-7,
    /// sum and normalisation in f32 over ≤ 1000 terms).
    #[test]
    fn matches_f64_reference_on_awkward_shapes() {
        for isa in Isa::available() {
            for threads in [1, 2] {
                let cpu = Cpu::with_isa(isa, Some(threads)).unwrap();
                for &cols in &[1usize, 7, 8, 63, 65, 257, 1000] {
                    for &rows in &[1usize, 3, 65, 130] {
                        let mut x = data(rows * cols, (rows * 1000 + cols) as u64);
                        // a fully masked row and a partially masked one
                        if rows > 2 {
                            x[cols..2 * cols].fill(f32::NEG_INFINITY);
                            x[2 * cols] = f32::NEG_INFINITY;
                        }
                        let orig = x.clone();
                        softmax_rows(&cpu, &mut x, cols).unwrap();
                        for r in 0..rows {
                            let want = reference(&orig[r * cols..(r + 1) * cols]);
                            for (c, w) in want.iter().enumerate() {
                                let got = x[r * cols + c] as f64;
                                assert!(
                                    (got - w).abs() <= 2e-6 * w + 1e-7,
                                    "{isa} t={threads} {rows}x{cols} [{r},{c}]: {got} vs {w}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn rejects_bad_shapes() {
        let cpu = Cpu::new(Some(1));
        let mut x = vec![0.0; 10];
        assert!(softmax_rows(&cpu, &mut x, 0).is_err());
        assert!(softmax_rows(&cpu, &mut x, 3).is_err());
        assert!(softmax_rows(&cpu, &mut x, 5).is_ok());
    }
}
