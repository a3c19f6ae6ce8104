//! Normalisations over the last dimension of a row-major `rows × dim` f32 buffer (one token
//! per row): RMSNorm (Llama `w ⊙ x̂`, Gemma `(1 + w) ⊙ x̂`, or no weight), LayerNorm (affine
//! or not), adaRMS (`x̂ ⊙ (1 + scale) + shift`, π0.5's expert), and the modulation and gated
//! residual helpers DiT/adaLN-style blocks need.
//!
//! Weights are read in their stored dtype ([`WeightView`]: f32, bf16, f16) and converted to
//! f32 once per call. Statistics are accumulated in f32 over 16 lanes, the per-row scale is
//! formed in f64. `x̂ = x / sqrt(mean(x²) + eps)` for RMSNorm; LayerNorm uses two passes
//! (mean, then the mean of squared deviations), so a large common offset does not cancel.

use crate::cpu::activation::Simd;
use crate::cpu::Cpu;
use crate::error::check_len;
use crate::{KernelError, WeightView};

/// The per-channel gain of an RMSNorm.
#[derive(Clone, Copy, Debug)]
pub enum RmsWeight<'a> {
    /// `y = x̂` (adaRMS without weight, QK-norm variants without gain).
    None,
    /// `y = w ⊙ x̂` (Llama).
    Mul(WeightView<'a>),
    /// `y = (1 + w) ⊙ x̂` (Gemma: the checkpoint stores `w` centred at 0).
    OnePlus(WeightView<'a>),
}

/// RMSNorm of every row of `x` into `y` (both `rows × dim`).
pub fn rms_norm(
    cpu: &Cpu,
    x: &[f32],
    dim: usize,
    weight: RmsWeight<'_>,
    eps: f32,
    y: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "rms_norm";
    let rows = rows_of(OP, x, dim)?;
    check_len(OP, "y", rows * dim, y.len())?;
    let gain = match weight {
        RmsWeight::None => None,
        RmsWeight::Mul(w) => {
            check_len(OP, "weight", dim, w.len())?;
            Some(w.to_f32_vec())
        }
        RmsWeight::OnePlus(w) => {
            check_len(OP, "weight", dim, w.len())?;
            Some(w.to_f32_vec().into_iter().map(|v| 1.0 + v).collect())
        }
    };
    let gain = gain.as_deref();
    let simd = Simd::for_isa(cpu.isa());
    for_rows(cpu, x, y, dim, |xr, yr| {
        let inv = rms_inv(simd, xr, eps);
        match gain {
            None => scale_into(simd, xr, inv, yr),
            Some(g) => scale_gain_into(simd, xr, inv, g, yr),
        }
    });
    Ok(())
}

/// adaRMSNorm: `y = x̂ ⊙ (1 + scale) + shift`, with `x̂` the weightless RMSNorm of each row and
/// `scale`, `shift` per channel (length `dim`, shared by all rows: one conditioning vector).
pub fn ada_rms_norm(
    cpu: &Cpu,
    x: &[f32],
    dim: usize,
    scale: &[f32],
    shift: &[f32],
    eps: f32,
    y: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "ada_rms_norm";
    let rows = rows_of(OP, x, dim)?;
    check_len(OP, "y", rows * dim, y.len())?;
    check_len(OP, "scale", dim, scale.len())?;
    check_len(OP, "shift", dim, shift.len())?;
    let gain: Vec<f32> = scale.iter().map(|s| 1.0 + s).collect();
    let simd = Simd::for_isa(cpu.isa());
    for_rows(cpu, x, y, dim, |xr, yr| {
        let inv = rms_inv(simd, xr, eps);
        scale_gain_into(simd, xr, inv, &gain, yr);
        yr.iter_mut().zip(shift).for_each(|(v, b)| *v += b);
    });
    Ok(())
}

/// LayerNorm of every row: `y = (x − mean)/sqrt(var + eps) ⊙ w + b` (biased variance, as
/// PyTorch). `weight`/`bias` of `None` mean 1 and 0 (`elementwise_affine=False`).
pub fn layer_norm(
    cpu: &Cpu,
    x: &[f32],
    dim: usize,
    weight: Option<WeightView<'_>>,
    bias: Option<WeightView<'_>>,
    eps: f32,
    y: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "layer_norm";
    let rows = rows_of(OP, x, dim)?;
    check_len(OP, "y", rows * dim, y.len())?;
    if let Some(w) = weight {
        check_len(OP, "weight", dim, w.len())?;
    }
    if let Some(b) = bias {
        check_len(OP, "bias", dim, b.len())?;
    }
    let w = weight.map(|w| w.to_f32_vec());
    let b = bias.map(|b| b.to_f32_vec());
    let (w, b) = (w.as_deref(), b.as_deref());
    let simd = Simd::for_isa(cpu.isa());
    for_rows(cpu, x, y, dim, |xr, yr| {
        let n = xr.len() as f64;
        // Summing x − x[0] keeps a large common offset out of the f32 accumulation.
        let x0 = xr[0];
        let mean = (x0 as f64 + sum_dev(simd, xr, x0) as f64 / n) as f32;
        let var = sum_sq_dev(simd, xr, mean) as f64 / n;
        let rstd = (1.0 / (var + eps as f64).sqrt()) as f32;
        yr.iter_mut()
            .zip(xr)
            .for_each(|(o, &v)| *o = (v - mean) * rstd);
        if let Some(w) = w {
            yr.iter_mut().zip(w).for_each(|(o, g)| *o *= g);
        }
        if let Some(b) = b {
            yr.iter_mut().zip(b).for_each(|(o, c)| *o += c);
        }
    });
    Ok(())
}

/// adaLN modulation in place: `x = x ⊙ (1 + scale) + shift` per channel over every row.
pub fn modulate(
    cpu: &Cpu,
    x: &mut [f32],
    dim: usize,
    scale: &[f32],
    shift: &[f32],
) -> Result<(), KernelError> {
    const OP: &str = "modulate";
    rows_of(OP, x, dim)?;
    check_len(OP, "scale", dim, scale.len())?;
    check_len(OP, "shift", dim, shift.len())?;
    let gain: Vec<f32> = scale.iter().map(|s| 1.0 + s).collect();
    for_rows_mut(cpu, x, dim, |r| {
        r.iter_mut()
            .zip(gain.iter().zip(shift))
            .for_each(|(v, (g, b))| *v = *v * g + b)
    });
    Ok(())
}

/// Gated residual in place: `h = h + branch ⊙ gate`, `gate` per channel (length `dim`).
pub fn gated_residual_add(
    cpu: &Cpu,
    h: &mut [f32],
    branch: &[f32],
    gate: &[f32],
    dim: usize,
) -> Result<(), KernelError> {
    const OP: &str = "gated_residual_add";
    let rows = rows_of(OP, h, dim)?;
    check_len(OP, "branch", rows * dim, branch.len())?;
    check_len(OP, "gate", dim, gate.len())?;
    for_rows(cpu, branch, h, dim, |br, hr| {
        hr.iter_mut()
            .zip(br.iter().zip(gate))
            .for_each(|(v, (x, g))| *v += x * g)
    });
    Ok(())
}

fn rows_of(op: &'static str, x: &[f32], dim: usize) -> Result<usize, KernelError> {
    if dim == 0 {
        return Err(KernelError::Shape {
            op,
            detail: "dim must be positive".into(),
        });
    }
    let rows = x.len() / dim;
    check_len(op, "x", rows * dim, x.len())?;
    Ok(rows)
}

/// Rows per parallel task: about 32K elements.
fn block_rows(dim: usize) -> usize {
    (32_768 / dim).max(1)
}

/// Runs `f(x_row, y_row)` over all rows, in parallel when the buffer is large.
fn for_rows<F>(cpu: &Cpu, x: &[f32], y: &mut [f32], dim: usize, f: F)
where
    F: Fn(&[f32], &mut [f32]) + Sync,
{
    let br = block_rows(dim);
    if x.len() <= br * dim || cpu.threads() == 1 {
        x.chunks_exact(dim)
            .zip(y.chunks_exact_mut(dim))
            .for_each(|(a, b)| f(a, b));
    } else {
        cpu.team().for_each_chunk_mut(y, br * dim, |i, ya| {
            let xa = &x[i * br * dim..][..ya.len()];
            xa.chunks_exact(dim)
                .zip(ya.chunks_exact_mut(dim))
                .for_each(|(a, b)| f(a, b))
        });
    }
}

fn for_rows_mut<F>(cpu: &Cpu, x: &mut [f32], dim: usize, f: F)
where
    F: Fn(&mut [f32]) + Sync,
{
    let br = block_rows(dim);
    if x.len() <= br * dim || cpu.threads() == 1 {
        x.chunks_exact_mut(dim).for_each(&f);
    } else {
        cpu.team()
            .for_each_chunk_mut(x, br * dim, |_, xa| xa.chunks_exact_mut(dim).for_each(&f));
    }
}

/// `1 / sqrt(mean(x²) + eps)`.
fn rms_inv(simd: Simd, x: &[f32], eps: f32) -> f32 {
    let ms = sum_sq(simd, x) as f64 / x.len() as f64;
    (1.0 / (ms + eps as f64).sqrt()) as f32
}

// ---- row primitives, one generic body compiled for the portable baseline and for AVX2+FMA ----

macro_rules! dispatch {
    ($simd:expr, $generic:ident, $avx2:path, ($($arg:expr),*)) => {
        match $simd {
            Simd::Scalar => $generic::<false>($($arg),*),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx2` is only constructed after detecting AVX2 and FMA.
            Simd::Avx2 => unsafe { $avx2($($arg),*) },
            #[cfg(not(target_arch = "x86_64"))]
            Simd::Avx2 => unreachable!("Simd::Avx2 is never selected off x86-64"),
        }
    };
}
pub(crate) use dispatch;

/// `a·b + c`, fused when compiled for FMA (`F`), plain otherwise (a libm call would be slow).
#[inline(always)]
pub(crate) fn fmadd<const F: bool>(a: f32, b: f32, c: f32) -> f32 {
    if F {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

const LANES: usize = 16;

#[inline(always)]
fn fold_lanes(acc: [f32; LANES]) -> f32 {
    let mut w = acc;
    let mut n = LANES;
    while n > 1 {
        n /= 2;
        for i in 0..n {
            w[i] += w[i + n];
        }
    }
    w[0]
}

#[inline(always)]
fn sum_sq_g<const F: bool>(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] = fmadd::<F>(c[l], c[l], acc[l]);
        }
    }
    for (l, &v) in rem.iter().enumerate() {
        acc[l] = fmadd::<F>(v, v, acc[l]);
    }
    fold_lanes(acc)
}

#[inline(always)]
fn sum_dev_g<const F: bool>(x: &[f32], x0: f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] += c[l] - x0;
        }
    }
    for (l, &v) in rem.iter().enumerate() {
        acc[l] += v - x0;
    }
    fold_lanes(acc)
}

#[inline(always)]
fn sum_sq_dev_g<const F: bool>(x: &[f32], mean: f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            let d = c[l] - mean;
            acc[l] = fmadd::<F>(d, d, acc[l]);
        }
    }
    for (l, &v) in rem.iter().enumerate() {
        let d = v - mean;
        acc[l] = fmadd::<F>(d, d, acc[l]);
    }
    fold_lanes(acc)
}

#[inline(always)]
fn scale_into_g<const F: bool>(x: &[f32], s: f32, y: &mut [f32]) {
    y.iter_mut().zip(x).for_each(|(o, &v)| *o = v * s);
}

#[inline(always)]
fn scale_gain_into_g<const F: bool>(x: &[f32], s: f32, g: &[f32], y: &mut [f32]) {
    y.iter_mut()
        .zip(x.iter().zip(g))
        .for_each(|(o, (&v, &w))| *o = (v * s) * w);
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! The generic bodies above, compiled with AVX2+FMA enabled. Callers guarantee both.
    use super::*;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sum_sq(x: &[f32]) -> f32 {
        sum_sq_g::<true>(x)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sum_dev(x: &[f32], x0: f32) -> f32 {
        sum_dev_g::<true>(x, x0)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sum_sq_dev(x: &[f32], mean: f32) -> f32 {
        sum_sq_dev_g::<true>(x, mean)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scale_into(x: &[f32], s: f32, y: &mut [f32]) {
        scale_into_g::<true>(x, s, y)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scale_gain_into(x: &[f32], s: f32, g: &[f32], y: &mut [f32]) {
        scale_gain_into_g::<true>(x, s, g, y)
    }
}

fn sum_sq(simd: Simd, x: &[f32]) -> f32 {
    dispatch!(simd, sum_sq_g, avx2::sum_sq, (x))
}
fn sum_dev(simd: Simd, x: &[f32], x0: f32) -> f32 {
    dispatch!(simd, sum_dev_g, avx2::sum_dev, (x, x0))
}
fn sum_sq_dev(simd: Simd, x: &[f32], mean: f32) -> f32 {
    dispatch!(simd, sum_sq_dev_g, avx2::sum_sq_dev, (x, mean))
}
fn scale_into(simd: Simd, x: &[f32], s: f32, y: &mut [f32]) {
    dispatch!(simd, scale_into_g, avx2::scale_into, (x, s, y))
}
fn scale_gain_into(simd: Simd, x: &[f32], s: f32, g: &[f32], y: &mut [f32]) {
    dispatch!(simd, scale_gain_into_g, avx2::scale_gain_into, (x, s, g, y))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;
    use half::{bf16, f16};

    pub(crate) fn data(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let mut s = seed ^ 0x9E37_79B9_7F4A_7C15;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                lo + (hi - lo) * ((s >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect()
    }

    fn cpus() -> Vec<Cpu> {
        Isa::available()
            .into_iter()
            .flat_map(|isa| [1, 2].map(move |t| Cpu::with_isa(isa, Some(t)).unwrap()))
            .collect()
    }

    const DIMS: [usize; 6] = [1, 7, 63, 65, 257, 2048];
    const ROWS: [usize; 4] = [1, 7, 65, 257];

    /// Weight bytes in each dtype; the reference uses the f32 values the dtype holds.
    struct Weights {
        f32: Vec<f32>,
        bf16: Vec<bf16>,
        f16: Vec<f16>,
    }

    impl Weights {
        fn new(dim: usize, seed: u64) -> Self {
            let raw = data(dim, seed, -1.5, 1.5);
            let bf16: Vec<bf16> = raw.iter().map(|&v| bf16::from_f32(v)).collect();
            let f16: Vec<f16> = raw.iter().map(|&v| f16::from_f32(v)).collect();
            Self {
                f32: raw,
                bf16,
                f16,
            }
        }
        fn views(&self) -> [(WeightView<'_>, Vec<f64>); 3] {
            [
                (
                    WeightView::from_f32(&self.f32),
                    self.f32.iter().map(|&v| v as f64).collect(),
                ),
                (
                    WeightView::from_bf16(&self.bf16),
                    self.bf16.iter().map(|v| v.to_f64()).collect(),
                ),
                (
                    WeightView::from_f16(&self.f16),
                    self.f16.iter().map(|v| v.to_f64()).collect(),
                ),
            ]
        }
    }

    /// Tolerance for normalised outputs: 4e-6 relative to each output plus 4e-6·|gain|
    /// absolute (f32 statistics over ≤ 2048 terms in 16 lanes; a few roundings per output).
    fn close(got: f32, want: f64, gain: f64) -> bool {
        (got as f64 - want).abs() <= 4e-6 * (want.abs() + gain.abs())
    }

    #[test]
    fn rms_norm_all_variants_match_f64() {
        for cpu in cpus() {
            for &dim in &DIMS {
                let w = Weights::new(dim, dim as u64);
                for &rows in &ROWS {
                    let x = data(rows * dim, (rows * 31 + dim) as u64, -3.0, 3.0);
                    let mut y = vec![0.0; x.len()];
                    for (view, wf) in w.views() {
                        for (variant, gain) in [
                            (RmsWeight::None, vec![1.0; dim]),
                            (RmsWeight::Mul(view), wf.clone()),
                            (
                                RmsWeight::OnePlus(view),
                                wf.iter().map(|v| 1.0 + v).collect(),
                            ),
                        ] {
                            rms_norm(&cpu, &x, dim, variant, 1e-6, &mut y).unwrap();
                            for r in 0..rows {
                                let xr = &x[r * dim..(r + 1) * dim];
                                let ms = xr.iter().map(|&v| (v as f64).powi(2)).sum::<f64>()
                                    / dim as f64;
                                let inv = 1.0 / (ms + 1e-6).sqrt();
                                for c in 0..dim {
                                    let want = xr[c] as f64 * inv * gain[c];
                                    assert!(
                                        close(y[r * dim + c], want, gain[c]),
                                        "{cpu:?} {variant:?} {rows}x{dim} [{r},{c}]"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn layer_norm_affine_and_plain_match_f64() {
        for cpu in cpus() {
            for &dim in &DIMS {
                let w = Weights::new(dim, 7 + dim as u64);
                let b = Weights::new(dim, 11 + dim as u64);
                for &rows in &ROWS {
                    // A common offset of 50: the two-pass variance keeps it harmless.
                    let x = data(rows * dim, (rows * 17 + dim) as u64, 47.0, 53.0);
                    let mut y = vec![0.0; x.len()];
                    for ((wv, wf), (bv, bf)) in w.views().into_iter().zip(b.views()) {
                        for affine in [false, true] {
                            let (wo, bo) = if affine {
                                (Some(wv), Some(bv))
                            } else {
                                (None, None)
                            };
                            layer_norm(&cpu, &x, dim, wo, bo, 1e-6, &mut y).unwrap();
                            for r in 0..rows {
                                let xr = &x[r * dim..(r + 1) * dim];
                                let n = dim as f64;
                                let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / n;
                                let var =
                                    xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
                                let rstd = 1.0 / (var + 1e-6).sqrt();
                                for c in 0..dim {
                                    let (g, o) = if affine { (wf[c], bf[c]) } else { (1.0, 0.0) };
                                    let want = (xr[c] as f64 - mean) * rstd * g + o;
                                    // The f32 subtraction x − mean carries ulp(50)·rstd
                                    // absolute error: allow it in the gain term.
                                    let gain = g * (1.0 + 50.0 * rstd / 8.0);
                                    assert!(
                                        close(y[r * dim + c], want, gain),
                                        "{cpu:?} affine={affine} {rows}x{dim} [{r},{c}]: {} vs {want}",
                                        y[r * dim + c]
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn ada_rms_modulate_and_gated_residual_match_f64() {
        for cpu in cpus() {
            for &dim in &[7usize, 65, 1024] {
                let rows = 50;
                let x = data(rows * dim, dim as u64, -2.0, 2.0);
                let scale = data(dim, 1, -0.5, 0.5);
                let shift = data(dim, 2, -0.5, 0.5);
                let gate = data(dim, 3, -1.0, 1.0);
                let mut y = vec![0.0; x.len()];
                ada_rms_norm(&cpu, &x, dim, &scale, &shift, 1e-6, &mut y).unwrap();
                let mut m = x.clone();
                modulate(&cpu, &mut m, dim, &scale, &shift).unwrap();
                let mut h = x.clone();
                gated_residual_add(&cpu, &mut h, &y, &gate, dim).unwrap();
                for r in 0..rows {
                    let xr = &x[r * dim..(r + 1) * dim];
                    let ms = xr.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / dim as f64;
                    let inv = 1.0 / (ms + 1e-6).sqrt();
                    for c in 0..dim {
                        let i = r * dim + c;
                        let g = 1.0 + scale[c] as f64;
                        let want = xr[c] as f64 * inv * g + shift[c] as f64;
                        assert!(close(y[i], want, g + 1.0), "ada {cpu:?} {dim} [{r},{c}]");
                        let want_m = xr[c] as f64 * g + shift[c] as f64;
                        assert!(close(m[i], want_m, g + 1.0), "modulate {cpu:?} [{r},{c}]");
                        let want_h = xr[c] as f64 + y[i] as f64 * gate[c] as f64;
                        assert!(close(h[i], want_h, 2.0), "gated {cpu:?} [{r},{c}]");
                    }
                }
            }
        }
    }

    #[test]
    fn shape_errors_are_reported() {
        let cpu = Cpu::new(Some(1));
        let x = vec![1.0; 12];
        let mut y = vec![0.0; 12];
        let w = vec![1.0f32; 5];
        let wv = WeightView::from_f32(&w);
        assert!(rms_norm(&cpu, &x, 0, RmsWeight::None, 1e-6, &mut y).is_err());
        assert!(rms_norm(&cpu, &x, 5, RmsWeight::None, 1e-6, &mut y).is_err());
        assert!(rms_norm(&cpu, &x, 4, RmsWeight::Mul(wv), 1e-6, &mut y).is_err());
        assert!(rms_norm(&cpu, &x, 4, RmsWeight::None, 1e-6, &mut y[..8]).is_err());
        assert!(layer_norm(&cpu, &x, 6, Some(wv), None, 1e-6, &mut y).is_err());
        assert!(layer_norm(&cpu, &x, 6, None, None, 1e-6, &mut y).is_ok());
        assert!(ada_rms_norm(&cpu, &x, 6, &w, &w, 1e-6, &mut y).is_err());
        let mut xm = x.clone();
        assert!(modulate(&cpu, &mut xm, 6, &w, &w).is_err());
        assert!(gated_residual_add(&cpu, &mut xm, &x[..6], &w[..3], 3).is_err());
    }
}
