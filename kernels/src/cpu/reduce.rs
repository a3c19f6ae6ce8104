//! Reductions EAP needs (`docs/pruning.md`):
//! - channel energy `ε_k += Σ_j X[j,k]²` over the rows of a row-major `rows × cols` buffer;
//! - token-wise cosine similarity between two `N × D` feature sets (the similarity trigger).

use crate::cpu::activation::Simd;
use crate::cpu::norm::{dispatch, fmadd};
use crate::cpu::Cpu;
use crate::error::check_len;
use crate::KernelError;

/// Adds `Σ_j x[j,k]²` to `out[k]` for every column `k` of the row-major `x` (`out.len()`
/// columns). Sums are formed in f32 in blocks of 64 rows, then added block by block; the
/// result does not depend on the thread count.
pub fn channel_energy(cpu: &Cpu, x: &[f32], out: &mut [f32]) -> Result<(), KernelError> {
    let cols = out.len();
    if cols == 0 {
        return if x.is_empty() {
            Ok(())
        } else {
            Err(KernelError::Shape {
                op: "channel_energy",
                detail: "out has no columns but x is not empty".into(),
            })
        };
    }
    let rows = x.len() / cols;
    check_len("channel_energy", "x", rows * cols, x.len())?;
    let simd = Simd::for_isa(cpu.isa());
    // Columns are split across tasks; each task walks every row of its column block.
    const COL_BLOCK: usize = 512;
    if cols <= COL_BLOCK || rows * cols < 65_536 || cpu.threads() == 1 {
        out.chunks_mut(COL_BLOCK)
            .enumerate()
            .for_each(|(b, o)| energy_block(simd, x, cols, b * COL_BLOCK, o));
    } else {
        cpu.team().for_each_chunk_mut(out, COL_BLOCK, |b, o| {
            energy_block(simd, x, cols, b * COL_BLOCK, o)
        });
    }
    Ok(())
}

fn energy_block(simd: Simd, x: &[f32], cols: usize, c0: usize, out: &mut [f32]) {
    let mut part = vec![0.0f32; out.len()];
    for rows in x.chunks(64 * cols) {
        part.fill(0.0);
        for r in rows.chunks_exact(cols) {
            sq_acc(simd, &r[c0..c0 + out.len()], &mut part);
        }
        out.iter_mut().zip(&part).for_each(|(o, p)| *o += p);
    }
}

/// Cosine similarity of each token (row) of `a` with the same token of `b` (both
/// `N × dim`) into `out` (N values); returns the mean over tokens.
///
/// Zero vectors, defined explicitly: both rows zero → 1 (nothing changed); exactly one row
/// zero → 0. Otherwise `⟨a,b⟩ / (‖a‖·‖b‖)`, clamped to [−1, 1]; dot products and norms are
/// accumulated in f32 lanes and combined in f64. `N = 0` is an error (the mean is undefined).
pub fn token_cosine(
    cpu: &Cpu,
    a: &[f32],
    b: &[f32],
    dim: usize,
    out: &mut [f32],
) -> Result<f32, KernelError> {
    const OP: &str = "token_cosine";
    let n = out.len();
    if n == 0 || dim == 0 {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!("need at least one token and dim > 0, got {n} tokens of dim {dim}"),
        });
    }
    check_len(OP, "a", n * dim, a.len())?;
    check_len(OP, "b", n * dim, b.len())?;
    let simd = Simd::for_isa(cpu.isa());
    let cos = |((ra, rb), o): ((&[f32], &[f32]), &mut f32)| {
        let [dot, na, nb] = dot3(simd, ra, rb).map(|v| v as f64);
        *o = match (na == 0.0, nb == 0.0) {
            (true, true) => 1.0,
            (true, false) | (false, true) => 0.0,
            (false, false) => (dot / (na.sqrt() * nb.sqrt())).clamp(-1.0, 1.0) as f32,
        };
    };
    let rows = a
        .chunks_exact(dim)
        .zip(b.chunks_exact(dim))
        .zip(out.iter_mut());
    if n * dim < 65_536 || cpu.threads() == 1 {
        rows.for_each(cos);
    } else {
        let per = n.div_ceil(4 * cpu.threads());
        cpu.team().for_each_chunk_mut(out, per, |i, o| {
            let r0 = i * per;
            for (j, o) in o.iter_mut().enumerate() {
                let r = (r0 + j) * dim..(r0 + j + 1) * dim;
                cos(((&a[r.clone()], &b[r]), o));
            }
        });
    }
    Ok((out.iter().map(|&v| v as f64).sum::<f64>() / n as f64) as f32)
}

const LANES: usize = 16;

#[inline(always)]
fn sq_acc_g<const F: bool>(x: &[f32], acc: &mut [f32]) {
    acc.iter_mut()
        .zip(x)
        .for_each(|(a, &v)| *a = fmadd::<F>(v, v, *a));
}

/// `[⟨a,b⟩, ⟨a,a⟩, ⟨b,b⟩]`.
#[inline(always)]
fn dot3_g<const F: bool>(a: &[f32], b: &[f32]) -> [f32; 3] {
    let (mut d, mut na, mut nb) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    let ca = a.chunks_exact(LANES);
    let cb = b.chunks_exact(LANES);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            d[l] = fmadd::<F>(x[l], y[l], d[l]);
            na[l] = fmadd::<F>(x[l], x[l], na[l]);
            nb[l] = fmadd::<F>(y[l], y[l], nb[l]);
        }
    }
    for (l, (&x, &y)) in ra.iter().zip(rb).enumerate() {
        d[l] = fmadd::<F>(x, y, d[l]);
        na[l] = fmadd::<F>(x, x, na[l]);
        nb[l] = fmadd::<F>(y, y, nb[l]);
    }
    let fold = |v: [f32; LANES]| v.iter().map(|&x| x as f64).sum::<f64>() as f32;
    [fold(d), fold(na), fold(nb)]
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! The generic bodies above compiled with AVX2+FMA. Callers guarantee both.
    use super::*;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sq_acc(x: &[f32], acc: &mut [f32]) {
        sq_acc_g::<true>(x, acc)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot3(a: &[f32], b: &[f32]) -> [f32; 3] {
        dot3_g::<true>(a, b)
    }
}

fn sq_acc(simd: Simd, x: &[f32], acc: &mut [f32]) {
    dispatch!(simd, sq_acc_g, avx2::sq_acc, (x, acc))
}
fn dot3(simd: Simd, a: &[f32], b: &[f32]) -> [f32; 3] {
    dispatch!(simd, dot3_g, avx2::dot3, (a, b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;

    fn data(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed ^ 0x5851_F42D_4C95_7F2D;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn cpus() -> Vec<Cpu> {
        Isa::available()
            .into_iter()
            .flat_map(|isa| [1, 2].map(move |t| Cpu::with_isa(isa, Some(t)).unwrap()))
            .collect()
    }

    /// Tolerance: 1e-6 relative (non-negative terms: f32 sums of ≤ 64 terms, then ≤ 5 block
    /// additions).
    #[test]
    fn channel_energy_accumulates_the_brute_force_sum() {
        for cpu in cpus() {
            for &rows in &[1usize, 7, 63, 65, 257] {
                for &cols in &[1usize, 7, 64, 513, 1100] {
                    let x = data(rows * cols, (rows * 7 + cols) as u64);
                    let start = data(cols, 3).iter().map(|v| v.abs()).collect::<Vec<_>>();
                    let mut out = start.clone();
                    channel_energy(&cpu, &x, &mut out).unwrap();
                    for k in 0..cols {
                        let want = start[k] as f64
                            + (0..rows)
                                .map(|j| (x[j * cols + k] as f64).powi(2))
                                .sum::<f64>();
                        assert!(
                            (out[k] as f64 - want).abs() <= 1e-6 * want,
                            "{cpu:?} {rows}x{cols} col {k}: {} vs {want}",
                            out[k]
                        );
                    }
                }
            }
        }
        let cpu = Cpu::new(Some(1));
        assert!(channel_energy(&cpu, &[1.0; 10], &mut [0.0; 3]).is_err());
        assert!(channel_energy(&cpu, &[1.0; 3], &mut []).is_err());
        assert!(channel_energy(&cpu, &[], &mut []).is_ok());
    }

    #[test]
    fn token_cosine_matches_f64_and_defines_zero_rows() {
        for cpu in cpus() {
            for &(n, dim) in &[(1usize, 1usize), (7, 24), (65, 63), (257, 2176)] {
                let a = data(n * dim, n as u64);
                let mut b = data(n * dim, 1000 + n as u64);
                // make some tokens nearly identical to a
                for t in (0..n).step_by(3) {
                    for c in 0..dim {
                        b[t * dim + c] = a[t * dim + c] * 1.5 + 1e-3 * b[t * dim + c];
                    }
                }
                let mut out = vec![0.0; n];
                let mean = token_cosine(&cpu, &a, &b, dim, &mut out).unwrap();
                let mut sum = 0.0;
                for t in 0..n {
                    let (ra, rb) = (&a[t * dim..(t + 1) * dim], &b[t * dim..(t + 1) * dim]);
                    let dot: f64 = ra.iter().zip(rb).map(|(&x, &y)| x as f64 * y as f64).sum();
                    let na: f64 = ra.iter().map(|&x| (x as f64).powi(2)).sum();
                    let nb: f64 = rb.iter().map(|&x| (x as f64).powi(2)).sum();
                    let want = dot / (na * nb).sqrt();
                    sum += want;
                    // f32 accumulation of dim ≤ 2176 terms in 16 lanes: 2e-6 absolute.
                    assert!(
                        (out[t] as f64 - want).abs() <= 2e-6,
                        "{cpu:?} {n}x{dim} t={t}"
                    );
                }
                assert!((mean as f64 - sum / n as f64).abs() <= 2e-6);
            }
        }
        let cpu = Cpu::new(Some(1));
        let a = [0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 3.0, 4.0];
        let b = [0.0, 0.0, 0.0, 0.0, 5.0, 1.0, -3.0, -4.0];
        let mut out = [9.0; 4];
        let mean = token_cosine(&cpu, &a, &b, 2, &mut out).unwrap();
        assert_eq!(out, [1.0, 0.0, 0.0, -1.0]);
        assert_eq!(mean, 0.0);
        assert!(token_cosine(&cpu, &a, &b, 2, &mut []).is_err());
        assert!(token_cosine(&cpu, &a, &b[..6], 2, &mut out).is_err());
        assert!(token_cosine(&cpu, &a, &b, 0, &mut out).is_err());
    }
}
