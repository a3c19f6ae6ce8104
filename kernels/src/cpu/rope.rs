//! Rotary position embedding, rotate-half convention (Llama, Gemma; HF `rotate_half`): within a
//! head of `d` dims, dim `i` and dim `i + d/2` form a pair rotated by angle `pos · f_i`,
//! `f_i = θ^(−2i/d)`:
//!
//! ```text
//! out[i]       = x[i]·cos − x[i + d/2]·sin
//! out[i + d/2] = x[i + d/2]·cos + x[i]·sin        (i < d/2)
//! ```
//!
//! Buffers are `[seq × heads × d]` row-major, the natural output of a q/k projection; the
//! rotation does not depend on the head, so pruned-head buffers work unchanged.
//!
//! The angle `pos · f_i` is rounded to f32 as HF and JAX form it (f32 product of an f32
//! position and an f32 frequency); its cos and sin are then taken exactly (f64, rounded).
//! Callers reproducing a bf16 reference that rounds the frequencies to bf16 (LeRobot π0.5)
//! pass their own frequencies to [`RopeTable::with_inv_freq`].

use crate::cpu::Cpu;
use crate::error::check_len;
use crate::KernelError;

/// `f_i = 1 / θ^(2i/d)` for `i < d/2`, computed in f64 and rounded to f32.
pub fn default_inv_freq(head_dim: usize, theta: f32) -> Vec<f32> {
    (0..head_dim / 2)
        .map(|i| (1.0 / (theta as f64).powf(2.0 * i as f64 / head_dim as f64)) as f32)
        .collect()
}

/// cos/sin of `pos · f_i` for a list of positions: `[positions × d/2]` each.
#[derive(Clone, Debug)]
pub struct RopeTable {
    half: usize,
    cos: Vec<f32>,
    sin: Vec<f32>,
}

impl RopeTable {
    /// The table for `positions` with head dimension `head_dim` (even) and base `theta`.
    pub fn new(positions: &[i64], head_dim: usize, theta: f32) -> Result<Self, KernelError> {
        if head_dim == 0 || !head_dim.is_multiple_of(2) {
            return Err(KernelError::Shape {
                op: "RopeTable::new",
                detail: format!("head_dim must be even and positive, got {head_dim}"),
            });
        }
        if !(theta > 1.0 && theta.is_finite()) {
            return Err(KernelError::Shape {
                op: "RopeTable::new",
                detail: format!("theta must be finite and > 1, got {theta}"),
            });
        }
        Self::with_inv_freq(positions, &default_inv_freq(head_dim, theta))
    }

    /// The table for explicit frequencies `f_i` (`head_dim = 2 · inv_freq.len()`).
    pub fn with_inv_freq(positions: &[i64], inv_freq: &[f32]) -> Result<Self, KernelError> {
        if inv_freq.is_empty() {
            return Err(KernelError::Shape {
                op: "RopeTable::with_inv_freq",
                detail: "inv_freq must not be empty".into(),
            });
        }
        let half = inv_freq.len();
        let mut cos = Vec::with_capacity(positions.len() * half);
        let mut sin = Vec::with_capacity(positions.len() * half);
        for &p in positions {
            let pf = p as f32;
            for &f in inv_freq {
                let a = (pf * f) as f64;
                cos.push(a.cos() as f32);
                sin.push(a.sin() as f32);
            }
        }
        Ok(Self { half, cos, sin })
    }

    /// Number of positions (rows).
    pub fn len(&self) -> usize {
        self.cos.len() / self.half
    }

    pub fn is_empty(&self) -> bool {
        self.cos.is_empty()
    }

    pub fn head_dim(&self) -> usize {
        2 * self.half
    }

    /// `(cos, sin)` of position row `t`, `d/2` values each.
    pub fn row(&self, t: usize) -> (&[f32], &[f32]) {
        let r = t * self.half..(t + 1) * self.half;
        (&self.cos[r.clone()], &self.sin[r])
    }

    /// The table whose row `i` is row `rows[i]` of this one: the same values the positions
    /// of those rows would give, without their cos and sin again (a shortened sequence's
    /// kept positions, rows of the table of `0..seq`).
    pub fn rows(&self, rows: &[usize]) -> Result<Self, KernelError> {
        if let Some(&r) = rows.iter().find(|&&r| r >= self.len()) {
            return Err(KernelError::Shape {
                op: "RopeTable::rows",
                detail: format!("row {r} of a table of {} positions", self.len()),
            });
        }
        let gather = |v: &[f32]| -> Vec<f32> {
            rows.iter()
                .flat_map(|&r| &v[r * self.half..(r + 1) * self.half])
                .copied()
                .collect()
        };
        Ok(Self {
            half: self.half,
            cos: gather(&self.cos),
            sin: gather(&self.sin),
        })
    }
}

/// Rotates `x` (`[table.len() × n_heads × table.head_dim()]`) in place: token `t` uses row `t`
/// of the table.
pub fn apply_rope(
    cpu: &Cpu,
    x: &mut [f32],
    n_heads: usize,
    table: &RopeTable,
) -> Result<(), KernelError> {
    let d = table.head_dim();
    let row = n_heads * d;
    check_len("apply_rope", "x", table.len() * row, x.len())?;
    if row == 0 {
        return Ok(());
    }
    let rotate = |t: usize, xt: &mut [f32]| {
        let (c, s) = table.row(t);
        for head in xt.chunks_exact_mut(d) {
            let (lo, hi) = head.split_at_mut(table.half);
            for (((a, b), &c), &s) in lo.iter_mut().zip(hi.iter_mut()).zip(c).zip(s) {
                let (x1, x2) = (*a, *b);
                *a = x1 * c - x2 * s;
                *b = x2 * c + x1 * s;
            }
        }
    };
    // The loop is elementwise and memory-bound; the baseline auto-vectorisation suffices.
    if x.len() < 65_536 || cpu.threads() == 1 {
        x.chunks_exact_mut(row)
            .enumerate()
            .for_each(|(t, xt)| rotate(t, xt));
    } else {
        cpu.team().for_each_chunk_mut(x, row, rotate);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;

    fn data(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed ^ 0x2545_F491_4F6C_DD1D;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_f64_rotation_on_awkward_shapes() {
        for isa in Isa::available() {
            for threads in [1, 2] {
                let cpu = Cpu::with_isa(isa, Some(threads)).unwrap();
                for &(seq, heads, d, theta) in &[
                    (1usize, 1usize, 8usize, 10_000.0f32),
                    (7, 3, 24, 10_000.0),
                    (63, 8, 256, 10_000.0),
                    (65, 2, 64, 500_000.0),
                    (257, 32, 128, 10_000.0),
                ] {
                    // Positions with an offset and a repeat, as π0.5's cumsum(mask) − 1 makes.
                    let pos: Vec<i64> = (0..seq as i64).map(|i| 3 + i - (i > 4) as i64).collect();
                    let table = RopeTable::new(&pos, d, theta).unwrap();
                    let f = default_inv_freq(d, theta);
                    let x0 = data(seq * heads * d, (seq * d) as u64);
                    let mut x = x0.clone();
                    apply_rope(&cpu, &mut x, heads, &table).unwrap();
                    for (t, &p) in pos.iter().enumerate() {
                        for h in 0..heads {
                            for i in 0..d / 2 {
                                let a = ((p as f32) * f[i]) as f64;
                                let (c, s) = (a.cos(), a.sin());
                                let base = (t * heads + h) * d;
                                let (x1, x2) = (x0[base + i] as f64, x0[base + i + d / 2] as f64);
                                let want = [x1 * c - x2 * s, x2 * c + x1 * s];
                                let got = [x[base + i] as f64, x[base + i + d / 2] as f64];
                                // cos/sin rounded to f32 and two f32 products: ≤ 3 ulp of |x|.
                                let tol = 4e-7 * (x1.abs() + x2.abs());
                                for k in 0..2 {
                                    assert!(
                                        (got[k] - want[k]).abs() <= tol,
                                        "{isa} t={threads} seq={seq} d={d} [{t},{h},{i}]"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// ⟨R(m)q, R(n)k⟩ depends only on m − n: the defining property of RoPE.
    #[test]
    fn scores_are_relative() {
        let cpu = Cpu::new(Some(1));
        let d = 64;
        let q = data(d, 1);
        let k = data(d, 2);
        let dot_at = |m: i64, n: i64| {
            let (mut qq, mut kk) = (q.clone(), k.clone());
            apply_rope(
                &cpu,
                &mut qq,
                1,
                &RopeTable::new(&[m], d, 10_000.0).unwrap(),
            )
            .unwrap();
            apply_rope(
                &cpu,
                &mut kk,
                1,
                &RopeTable::new(&[n], d, 10_000.0).unwrap(),
            )
            .unwrap();
            qq.iter().zip(&kk).map(|(a, b)| (a * b) as f64).sum::<f64>()
        };
        let base = dot_at(5, 2);
        for (m, n) in [(13, 10), (103, 100), (3, 0)] {
            assert!((dot_at(m, n) - base).abs() < 1e-4, "{m},{n}");
        }
        assert!(
            (dot_at(5, 5) - q.iter().zip(&k).map(|(a, b)| (a * b) as f64).sum::<f64>()).abs()
                < 1e-5
        );
    }

    /// Rows of the table of `0..seq` are bit for bit the table of those positions (what a
    /// shortened sequence's kept positions read), in any order, repeats included; a row
    /// past the table is an error that names it.
    #[test]
    fn rows_of_a_table_equal_the_table_of_their_positions() {
        let (d, theta) = (24, 500_000.0);
        let all: Vec<i64> = (0..700).collect();
        let table = RopeTable::new(&all, d, theta).unwrap();
        let rows = [0usize, 1, 5, 256, 257, 511, 699, 3, 3];
        let pos: Vec<i64> = rows.iter().map(|&r| r as i64).collect();
        let want = RopeTable::new(&pos, d, theta).unwrap();
        let got = table.rows(&rows).unwrap();
        assert_eq!((got.len(), got.head_dim()), (rows.len(), d));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got.cos), bits(&want.cos));
        assert_eq!(bits(&got.sin), bits(&want.sin));
        assert!(table.rows(&[]).unwrap().is_empty());
        let err = table.rows(&[2, 700]).unwrap_err().to_string();
        assert!(
            err.contains("row 700") && err.contains("700 positions"),
            "{err}"
        );
    }

    #[test]
    fn explicit_frequencies_and_errors() {
        let f = default_inv_freq(16, 10_000.0);
        assert_eq!(f[0], 1.0);
        assert!((f[1] as f64 - 10_000f64.powf(-2.0 / 16.0)).abs() < 1e-7);
        let a = RopeTable::new(&[0, 1, 7], 16, 10_000.0).unwrap();
        let b = RopeTable::with_inv_freq(&[0, 1, 7], &f).unwrap();
        assert_eq!(a.cos, b.cos);
        assert_eq!(a.sin, b.sin);
        assert_eq!((a.len(), a.head_dim()), (3, 16));
        assert!(RopeTable::new(&[0], 15, 10_000.0).is_err());
        assert!(RopeTable::new(&[0], 0, 10_000.0).is_err());
        assert!(RopeTable::new(&[0], 16, f32::NAN).is_err());
        assert!(RopeTable::with_inv_freq(&[0], &[]).is_err());
        let cpu = Cpu::new(Some(1));
        let mut x = vec![0.0; 3 * 2 * 16 - 1];
        assert!(apply_rope(&cpu, &mut x, 2, &a).is_err());
        // position 0 is the identity
        let mut y = data(2 * 16, 9);
        let y0 = y.clone();
        apply_rope(
            &cpu,
            &mut y,
            2,
            &RopeTable::new(&[0], 16, 10_000.0).unwrap(),
        )
        .unwrap();
        assert_eq!(y, y0);
    }
}
