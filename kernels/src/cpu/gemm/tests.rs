//! GEMM and gated-MLP tests against naive scalar references accumulated in f64.
//!
//! Tolerance: `|y − ref| ≤ 1e-5 · Σ_k |x_k||w_k| (+ |bias|)` per element, i.e. relative to
//! the magnitude scale of the dot product, for every stored dtype (the reference uses the
//! exact stored values, so dtype rounding is not part of the error). Sparse results are
//! compared with dense results on explicitly sliced weights for bitwise equality: both
//! pack identical panels and accumulate in the same order.

use super::*;
use super::{gated_mlp, mlp_block, GateActivation, MlpWeights};
use crate::Isa;

const TOL: f64 = 1e-5;

/// Deterministic pseudo-random values in [-1, 1).
pub(super) fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Little-endian bytes of `v` in `dtype` (rounded to it).
fn encode(v: &[f32], dtype: FloatDType) -> Vec<u8> {
    match dtype {
        FloatDType::F32 => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        FloatDType::BF16 => v
            .iter()
            .flat_map(|&x| half::bf16::from_f32(x).to_bits().to_le_bytes())
            .collect(),
        FloatDType::F16 => v
            .iter()
            .flat_map(|&x| half::f16::from_f32(x).to_bits().to_le_bytes())
            .collect(),
    }
}

/// A stored weight, kept at an odd byte offset so that reads are unaligned.
pub(super) struct Stored {
    buf: Vec<u8>,
    dtype: FloatDType,
    rows: usize,
    cols: usize,
}

impl Stored {
    pub(super) fn new(v: &[f32], rows: usize, cols: usize, dtype: FloatDType) -> Self {
        let mut buf = vec![0u8];
        buf.extend(encode(v, dtype));
        Self {
            buf,
            dtype,
            rows,
            cols,
        }
    }

    pub(super) fn mat(&self) -> MatRef<'_> {
        MatRef::new(
            WeightView::new(&self.buf[1..], self.dtype).unwrap(),
            self.rows,
            self.cols,
        )
        .unwrap()
    }

    /// The stored values, as f32.
    pub(super) fn values(&self) -> Vec<f32> {
        self.mat().data.to_f32_vec()
    }
}

fn cpus() -> Vec<Cpu> {
    let mut v = Vec::new();
    for isa in Isa::available() {
        for threads in [1, 2] {
            v.push(Cpu::with_isa(isa, Some(threads)).unwrap());
        }
    }
    v
}

/// `x[m×k] · w[n×k]ᵀ + bias` in f64, with the scale `Σ|x||w| + |bias|` per element.
pub(super) fn reference(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
) -> (Vec<f64>, Vec<f64>) {
    let mut y = vec![0.0; m * n];
    let mut s = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let (mut acc, mut sc) = bias.map_or((0.0, 0.0), |b| (b[j] as f64, b[j].abs() as f64));
            for p in 0..k {
                let t = x[i * k + p] as f64 * w[j * k + p] as f64;
                acc += t;
                sc += t.abs();
            }
            y[i * n + j] = acc;
            s[i * n + j] = sc;
        }
    }
    (y, s)
}

pub(super) fn assert_close(what: &str, got: &[f32], want: &[f64], scale: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, ((&g, &w), &s)) in got.iter().zip(want).zip(scale).enumerate() {
        let err = (g as f64 - w).abs();
        assert!(
            err <= TOL * s + 1e-30,
            "{what}: element {i}: got {g}, want {w}, err {err:e}, scale {s:e}"
        );
    }
}

/// Shapes (m, k, n): the awkward sizes, tile-multiple sizes, depths crossing several `kc`
/// blocks, and products large enough to run on two threads (split by panels and by rows).
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 7, 63),
    (7, 63, 65),
    (63, 65, 7),
    (65, 257, 63),
    (257, 65, 257),
    (7, 257, 257),
    (1, 257, 1),
    (257, 7, 1),
    (65, 800, 33),
    (12, 32, 32),
    (144, 256, 64),
    (5, 20, 2100),
];

pub(super) const DTYPES: [FloatDType; 3] = [FloatDType::F32, FloatDType::BF16, FloatDType::F16];

#[test]
fn dense_row_major_and_transposed_match_reference() {
    let cpus = cpus();
    for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, 10 + si as u64);
        let wv = rand_vec(n * k, 100 + si as u64);
        let bias = rand_vec(n, 1000 + si as u64);
        for dtype in DTYPES {
            let w = Stored::new(&wv, n, k, dtype);
            let wt = transpose(w.mat()).unwrap();
            let stored = w.values();
            for with_bias in [false, true] {
                let b = with_bias.then_some(&bias[..]);
                let (want, scale) = reference(&x, m, k, &stored, n, b);
                for cpu in &cpus {
                    let what = format!("{m}x{k}x{n} {dtype} bias={with_bias} {cpu:?}");
                    let mut y = vec![f32::NAN; m * n];
                    gemm(cpu, &x, m, WeightOperand::row_major(w.mat()), b, &mut y).unwrap();
                    assert_close(&format!("row-major {what}"), &y, &want, &scale);
                    let mut y = vec![f32::NAN; m * n];
                    gemm(
                        cpu,
                        &x,
                        m,
                        WeightOperand::transposed(wt.as_mat()),
                        b,
                        &mut y,
                    )
                    .unwrap();
                    assert_close(&format!("transposed {what}"), &y, &want, &scale);
                }
            }
        }
    }
}

/// Every row count of an edge panel (`m mod mr` = 1 ..= 11 for AVX-512's 12 rows, 1 ..= 5
/// for AVX2's 6) with whole and partial column panels, one and two depth blocks (the
/// second accumulates onto the first), plain and gated.
#[test]
fn edge_panels_of_every_row_count() {
    let cpus = cpus();
    for m in 1..=25 {
        for &(k, n) in &[(40usize, 64usize), (400, 40)] {
            let seed = (m * 1000 + k) as u64;
            let x = rand_vec(m * k, seed);
            let wv = rand_vec(n * k, seed + 1);
            let uv = rand_vec(n * k, seed + 2);
            let bias = rand_vec(n, seed + 3);
            let (want, scale) = reference(&x, m, k, &wv, n, Some(&bias));
            let (g_ref, g_sc) = reference(&x, m, k, &wv, n, None);
            let (u_ref, u_sc) = reference(&x, m, k, &uv, n, None);
            let w = MatRef::new(WeightView::from_f32(&wv), n, k).unwrap();
            let u = MatRef::new(WeightView::from_f32(&uv), n, k).unwrap();
            for cpu in &cpus {
                let what = format!("{m}x{k}x{n} {cpu:?}");
                let mut y = vec![f32::NAN; m * n];
                gemm(cpu, &x, m, WeightOperand::row_major(w), Some(&bias), &mut y).unwrap();
                assert_close(&what, &y, &want, &scale);
                let mut h = vec![f32::NAN; m * n];
                gated_mlp(cpu, &x, m, w, u, None, GateActivation::Silu, &mut h, None).unwrap();
                for (i, &got) in h.iter().enumerate() {
                    let g = g_ref[i];
                    let want = g / (1.0 + (-g).exp()) * u_ref[i];
                    let tol = gated_tol(g, g_sc[i], u_ref[i], u_sc[i], want);
                    assert!(
                        (got as f64 - want).abs() <= tol,
                        "gated {what}: element {i}: got {got}, want {want}"
                    );
                }
            }
        }
    }
}

/// A scattered sorted subset of `0..n` with about `frac · n` entries, plus its reverse.
pub(super) fn kept_lists(n: usize, frac: f64, seed: u64) -> [Vec<u32>; 2] {
    let r = rand_vec(n, seed);
    let sorted: Vec<u32> = (0..n as u32)
        .filter(|&i| (r[i as usize] as f64 + 1.0) / 2.0 < frac)
        .collect();
    let mut unsorted = sorted.clone();
    unsorted.reverse();
    if unsorted.len() > 2 {
        unsorted.swap(0, 1);
    }
    [sorted, unsorted]
}

pub(super) fn slice_rows(v: &[f32], cols: usize, kept: &[u32]) -> Vec<f32> {
    kept.iter()
        .flat_map(|&r| {
            v[r as usize * cols..(r as usize + 1) * cols]
                .iter()
                .copied()
        })
        .collect()
}

#[test]
fn kept_rows_equal_dense_on_sliced_weights() {
    let cpus = cpus();
    for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, 20 + si as u64);
        let wv = rand_vec(n * k, 200 + si as u64);
        let bias = rand_vec(n, 2000 + si as u64);
        for dtype in DTYPES {
            let w = Stored::new(&wv, n, k, dtype);
            for kept in kept_lists(n, 0.6, 7 + si as u64) {
                let sliced = Stored::new(&slice_rows(&wv, k, &kept), kept.len(), k, dtype);
                let sliced_bias: Vec<f32> = kept.iter().map(|&i| bias[i as usize]).collect();
                let nk = kept.len();
                for cpu in &cpus {
                    let mut ys = vec![f32::NAN; m * nk];
                    let op = WeightOperand::RowMajor {
                        w: w.mat(),
                        kept_rows: Some(&kept),
                    };
                    gemm(cpu, &x, m, op, Some(&bias), &mut ys).unwrap();
                    let mut yd = vec![f32::NAN; m * nk];
                    let op = WeightOperand::row_major(sliced.mat());
                    gemm(cpu, &x, m, op, Some(&sliced_bias), &mut yd).unwrap();
                    assert_eq!(ys, yd, "kept rows {m}x{k}x{n} {dtype} {cpu:?} {kept:?}");
                }
            }
        }
    }
}

#[test]
fn kept_cols_equal_dense_on_sliced_weights() {
    let cpus = cpus();
    for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
        let wv = rand_vec(n * k, 300 + si as u64);
        let bias = rand_vec(n, 3000 + si as u64);
        for dtype in DTYPES {
            let wt = transpose(Stored::new(&wv, n, k, dtype).mat()).unwrap();
            let wt_vals = wt.as_mat().data.to_f32_vec();
            for kept in kept_lists(k, 0.6, 11 + si as u64) {
                let kk = kept.len();
                let xc = rand_vec(m * kk, 30 + si as u64);
                let sliced = Stored::new(&slice_rows(&wt_vals, n, &kept), kk, n, dtype);
                // The reference: the compact X against the kept rows of Wᵀ.
                let w_kept: Vec<f32> = (0..n)
                    .flat_map(|j| kept.iter().map(move |&r| (r as usize, j)))
                    .map(|(r, j)| wt_vals[r * n + j])
                    .collect();
                let (want, scale) = reference(&xc, m, kk, &w_kept, n, Some(&bias));
                for cpu in &cpus {
                    let what = format!("kept cols {m}x{k}x{n} {dtype} {cpu:?} {kept:?}");
                    let mut ys = vec![f32::NAN; m * n];
                    let op = WeightOperand::Transposed {
                        wt: wt.as_mat(),
                        kept_cols: Some(&kept),
                    };
                    gemm(cpu, &xc, m, op, Some(&bias), &mut ys).unwrap();
                    assert_close(&what, &ys, &want, &scale);
                    let mut yd = vec![f32::NAN; m * n];
                    let op = WeightOperand::transposed(sliced.mat());
                    gemm(cpu, &xc, m, op, Some(&bias), &mut yd).unwrap();
                    assert_eq!(ys, yd, "{what}");
                }
            }
        }
    }
}

#[test]
fn empty_kept_lists() {
    let cpu = Cpu::new(Some(2));
    let (m, k, n) = (5, 9, 4);
    let x = rand_vec(m * k, 1);
    let wv = rand_vec(n * k, 2);
    let bias = rand_vec(n, 3);
    let w = MatRef::f32(&wv, n, k).unwrap();
    let mut y: Vec<f32> = Vec::new();
    let op = WeightOperand::RowMajor {
        w,
        kept_rows: Some(&[]),
    };
    gemm(&cpu, &x, m, op, Some(&bias), &mut y).unwrap();

    // No kept input channel: X is m × 0 and Y is just the bias.
    let wt = transpose(w).unwrap();
    let mut y = vec![f32::NAN; m * n];
    let op = WeightOperand::Transposed {
        wt: wt.as_mat(),
        kept_cols: Some(&[]),
    };
    gemm(&cpu, &[], m, op, Some(&bias), &mut y).unwrap();
    for row in y.chunks(n) {
        assert_eq!(row, &bias[..]);
    }
    let mut y = vec![f32::NAN; m * n];
    gemm(&cpu, &[], m, op, None, &mut y).unwrap();
    assert!(y.iter().all(|&v| v == 0.0));

    let mut h: Vec<f32> = Vec::new();
    gated_mlp(
        &cpu,
        &x,
        m,
        w,
        w,
        Some(&[]),
        GateActivation::Silu,
        &mut h,
        Some(&mut []),
    )
    .unwrap();
}

#[test]
fn shape_and_index_errors() {
    let cpu = Cpu::new(Some(1));
    let (m, k, n) = (3, 4, 5);
    let x = vec![0.0; m * k];
    let wv = vec![0.0; n * k];
    let w = MatRef::f32(&wv, n, k).unwrap();
    let mut y = vec![0.0; m * n];
    let rm = WeightOperand::row_major(w);
    assert!(matches!(
        gemm(&cpu, &x[1..], m, rm, None, &mut y),
        Err(KernelError::Length { operand: "x", .. })
    ));
    assert!(matches!(
        gemm(&cpu, &x, m, rm, None, &mut y[1..]),
        Err(KernelError::Length { operand: "y", .. })
    ));
    assert!(matches!(
        gemm(&cpu, &x, m, rm, Some(&[0.0; 4]), &mut y),
        Err(KernelError::Length {
            operand: "bias",
            ..
        })
    ));
    let op = WeightOperand::RowMajor {
        w,
        kept_rows: Some(&[0, 5]),
    };
    assert_eq!(
        gemm(&cpu, &x, m, op, None, &mut y[..m * 2]),
        Err(KernelError::IndexOutOfRange {
            op: "gemm",
            index: 5,
            dim: 5
        })
    );
    let wt = transpose(w).unwrap();
    let op = WeightOperand::Transposed {
        wt: wt.as_mat(),
        kept_cols: Some(&[1, 4]),
    };
    assert!(matches!(
        gemm(&cpu, &x[..m * 2], m, op, None, &mut y),
        Err(KernelError::IndexOutOfRange {
            index: 4,
            dim: 4,
            ..
        })
    ));
    // A hand-built MatRef whose fields disagree with its data.
    let bad = MatRef {
        data: WeightView::from_f32(&wv),
        rows: n + 1,
        cols: k,
    };
    assert!(gemm(&cpu, &x, m, WeightOperand::row_major(bad), None, &mut y).is_err());
    let bad = MatRef {
        data: WeightView::from_f32(&wv),
        rows: usize::MAX,
        cols: 2,
    };
    assert!(transpose(bad).is_err());

    let mut h = vec![0.0; m * n];
    let up = MatRef::f32(&wv[..(n - 1) * k], n - 1, k).unwrap();
    assert!(matches!(
        gated_mlp(&cpu, &x, m, w, up, None, GateActivation::Silu, &mut h, None),
        Err(KernelError::Shape { .. })
    ));
    assert!(matches!(
        gated_mlp(
            &cpu,
            &x,
            m,
            w,
            w,
            None,
            GateActivation::Silu,
            &mut h[1..],
            None
        ),
        Err(KernelError::Length { operand: "h", .. })
    ));
    assert!(matches!(
        gated_mlp(
            &cpu,
            &x,
            m,
            w,
            w,
            None,
            GateActivation::Silu,
            &mut h,
            Some(&mut [0.0; 2])
        ),
        Err(KernelError::Length {
            operand: "energies",
            ..
        })
    ));
    assert!(matches!(
        gated_mlp(
            &cpu,
            &x,
            m,
            w,
            w,
            Some(&[7]),
            GateActivation::Silu,
            &mut h[..m],
            None
        ),
        Err(KernelError::IndexOutOfRange { index: 7, .. })
    ));
    let mut hb = Vec::new();
    let mw = MlpWeights {
        gate: w,
        up: w,
        down_t: MatRef::f32(&wv, k, n).unwrap(),
    };
    assert!(matches!(
        mlp_block(
            &cpu,
            &x,
            m,
            &mw,
            None,
            GateActivation::Silu,
            &mut hb,
            &mut y,
            None
        ),
        Err(KernelError::Shape {
            op: "mlp_block",
            ..
        })
    ));
}

#[test]
fn transpose_keeps_dtype_and_values() {
    for dtype in DTYPES {
        let v = rand_vec(7 * 65, 9);
        let s = Stored::new(&v, 7, 65, dtype);
        let t = transpose(s.mat()).unwrap();
        assert_eq!((t.dtype, t.rows, t.cols), (dtype, 65, 7));
        let (a, b) = (s.values(), t.as_mat().data.to_f32_vec());
        for i in 0..7 {
            for j in 0..65 {
                assert_eq!(a[i * 65 + j].to_bits(), b[j * 7 + i].to_bits());
            }
        }
    }
}

pub(super) fn act_f64(act: GateActivation, g: f64) -> f64 {
    match act {
        GateActivation::Silu => g / (1.0 + (-g).exp()),
        GateActivation::GeluTanh => {
            let c = (2.0 / std::f64::consts::PI).sqrt();
            0.5 * g * (1.0 + (c * (g + 0.044715 * g * g * g)).tanh())
        }
    }
}

/// Tolerance of `act(g)·u` given the GEMM tolerance on `g` and `u` (scales `gs`, `us`):
/// `|act'| ≤ 1.13` for both activations, plus 1e-6 relative for the f32 activation itself.
pub(super) fn gated_tol(g: f64, gs: f64, u: f64, us: f64, want: f64) -> f64 {
    TOL * (1.13 * gs * (u.abs() + TOL * us) + (g.abs() + TOL * gs) * us) + 1e-6 * want.abs()
}

/// `h = act(gate)·up` element by element against the references of the gate and up
/// products (values, scales), within [`gated_tol`].
pub(super) fn assert_gated_close(
    what: &str,
    h: &[f32],
    act: GateActivation,
    (g_ref, g_sc): (&[f64], &[f64]),
    (u_ref, u_sc): (&[f64], &[f64]),
) {
    for (i, &hi) in h.iter().enumerate() {
        let (gr, ur) = (g_ref[i], u_ref[i]);
        let want = act_f64(act, gr) * ur;
        let tol = gated_tol(gr, g_sc[i], ur, u_sc[i], want);
        let err = (hi as f64 - want).abs();
        assert!(err <= tol, "{what}: {i}: got {hi}, want {want}");
    }
}

#[test]
fn gated_mlp_matches_reference_dense_and_sparse() {
    let cpus = cpus();
    let shapes: &[(usize, usize, usize)] = &[
        (1, 7, 1),
        (7, 63, 65),
        (63, 65, 7),
        (65, 257, 63),
        (257, 65, 257),
        (7, 800, 70),
    ];
    for (si, &(m, k, c)) in shapes.iter().enumerate() {
        // Scaled so that the gate spans the interesting range of the activations.
        let x: Vec<f32> = rand_vec(m * k, 40 + si as u64);
        let gv: Vec<f32> = rand_vec(c * k, 400 + si as u64)
            .iter()
            .map(|v| v * 3.0 / (k as f32).sqrt())
            .collect();
        let uv = rand_vec(c * k, 4000 + si as u64);
        for dtype in DTYPES {
            let gate = Stored::new(&gv, c, k, dtype);
            let up = Stored::new(&uv, c, k, dtype);
            let (gs, us) = (gate.values(), up.values());
            let (g_ref, g_sc) = reference(&x, m, k, &gs, c, None);
            let (u_ref, u_sc) = reference(&x, m, k, &us, c, None);
            for act in [GateActivation::Silu, GateActivation::GeluTanh] {
                for cpu in &cpus {
                    let what = format!("gated {m}x{k}x{c} {dtype} {act:?} {cpu:?}");
                    let mut h = vec![f32::NAN; m * c];
                    let mut e = vec![1.0f32; c];
                    let (g, u) = (gate.mat(), up.mat());
                    gated_mlp(cpu, &x, m, g, u, None, act, &mut h, Some(&mut e)).unwrap();
                    assert_gated_close(&what, &h, act, (&g_ref, &g_sc), (&u_ref, &u_sc));
                    for (j, &ej) in e.iter().enumerate() {
                        let want: f64 =
                            1.0 + (0..m).map(|i| (h[i * c + j] as f64).powi(2)).sum::<f64>();
                        assert!(
                            (ej as f64 - want).abs() <= 1e-5 * want,
                            "{what}: energy {j}"
                        );
                    }
                    for kept in kept_lists(c, 0.5, 50 + si as u64) {
                        let ck = kept.len();
                        let gk = Stored::new(&slice_rows(&gv, k, &kept), ck, k, dtype);
                        let uk = Stored::new(&slice_rows(&uv, k, &kept), ck, k, dtype);
                        let mut hs = vec![f32::NAN; m * ck];
                        gated_mlp(cpu, &x, m, g, u, Some(&kept), act, &mut hs, None).unwrap();
                        let mut hd = vec![f32::NAN; m * ck];
                        let (g2, u2) = (gk.mat(), uk.mat());
                        gated_mlp(cpu, &x, m, g2, u2, None, act, &mut hd, None).unwrap();
                        assert_eq!(hs, hd, "{what} kept {kept:?}");
                    }
                }
            }
        }
    }
}

#[test]
fn gated_epilogue_handles_extreme_gates() {
    use super::epilogue::{gated_tile, EpilogueLanes};
    let gates = [
        -1e20, -100.0, -87.5, -30.0, -5.0, -0.3, 0.0, 1e-3, 0.7, 5.0, 30.0, 89.0, 100.0, 1e20,
        -2.5, 2.5,
    ];
    let h = gates.len();
    // A tile of up to 13 rows, `lds` apart: row `i` holds the gates rotated by `i`, then
    // its up lanes.
    let lds = 2 * h + 5;
    let tile_rows = 13;
    let mut s = vec![f32::NAN; tile_rows * lds];
    for i in 0..tile_rows {
        for j in 0..h {
            let g = gates[(i + j) % h];
            s[i * lds + j] = g;
            s[i * lds + h + j] = 1.5 - g.signum() + 0.25 * i as f32;
        }
    }
    // Every vector width this CPU runs; AVX-512's results are AVX2's bit for bit.
    let mut widths = vec![EpilogueLanes::Scalar];
    if Isa::detect() >= Isa::Avx2Fma {
        widths.push(EpilogueLanes::Avx2);
    }
    if Isa::detect() >= Isa::Avx512F {
        widths.push(EpilogueLanes::Avx512);
    }
    for act in [GateActivation::Silu, GateActivation::GeluTanh] {
        for &simd in &widths {
            for cols in [h, 13, 3] {
                for rows in [1, 3, 6, 7, 13] {
                    let mut outs = vec![vec![f32::NAN; cols]; rows];
                    let mut refs: Vec<&mut [f32]> =
                        outs.iter_mut().map(|o| o.as_mut_slice()).collect();
                    gated_tile(act, &s, lds, h, &mut refs, simd);
                    if simd == EpilogueLanes::Avx512 {
                        let mut avx2 = vec![vec![f32::NAN; cols]; rows];
                        let mut r: Vec<&mut [f32]> =
                            avx2.iter_mut().map(|o| o.as_mut_slice()).collect();
                        gated_tile(act, &s, lds, h, &mut r, EpilogueLanes::Avx2);
                        let bits = |o: &Vec<Vec<f32>>| -> Vec<u32> {
                            o.iter().flatten().map(|v| v.to_bits()).collect()
                        };
                        assert_eq!(bits(&outs), bits(&avx2), "{act:?} cols={cols} rows={rows}");
                    }
                    for (i, out) in outs.iter().enumerate() {
                        let si = &s[i * lds..];
                        // The same row alone: rows run side by side give the same bits.
                        let mut alone = vec![f32::NAN; cols];
                        gated_tile(act, si, lds, h, &mut [&mut alone[..]], simd);
                        assert_eq!(
                            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                            alone.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                            "{act:?} {simd:?} rows={rows} row {i}"
                        );
                        for j in 0..cols {
                            let want = act_f64(act, si[j] as f64) * si[h + j] as f64;
                            let err = (out[j] as f64 - want).abs();
                            assert!(
                                err <= 2e-6 * want.abs() + 1e-30,
                                "{act:?} {simd:?} row {i} g={}: got {}, want {want}",
                                si[j],
                                out[j]
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn mlp_block_is_gated_then_down_on_the_kept_channels() {
    let (m, d, c) = (65, 63, 257);
    let x = rand_vec(m * d, 61);
    let gv = rand_vec(c * d, 62);
    let uv = rand_vec(c * d, 63);
    let dv = rand_vec(d * c, 64); // down: D × C (nn.Linear layout)
    for dtype in DTYPES {
        let (gate, up) = (Stored::new(&gv, c, d, dtype), Stored::new(&uv, c, d, dtype));
        let down_t = transpose(Stored::new(&dv, d, c, dtype).mat()).unwrap();
        let w = MlpWeights {
            gate: gate.mat(),
            up: up.mat(),
            down_t: down_t.as_mat(),
        };
        for cpu in cpus() {
            for kept in [None, Some(kept_lists(c, 0.4, 65)[0].clone())] {
                let kept = kept.as_deref();
                let ck = kept.map_or(c, <[u32]>::len);
                let act = GateActivation::GeluTanh;
                let mut hbuf = Vec::new();
                let mut y = vec![f32::NAN; m * d];
                let mut e = vec![0.0; ck];
                mlp_block(&cpu, &x, m, &w, kept, act, &mut hbuf, &mut y, Some(&mut e)).unwrap();
                let mut h = vec![0.0; m * ck];
                let mut e2 = vec![0.0; ck];
                gated_mlp(&cpu, &x, m, w.gate, w.up, kept, act, &mut h, Some(&mut e2)).unwrap();
                assert_eq!(hbuf, h);
                assert_eq!(e, e2);
                let mut y2 = vec![0.0; m * d];
                let op = WeightOperand::Transposed {
                    wt: w.down_t,
                    kept_cols: kept,
                };
                gemm(&cpu, &h, m, op, None, &mut y2).unwrap();
                assert_eq!(y, y2, "{dtype} {cpu:?}");
            }
        }
    }
}

/// The AVX-512 kernel cannot run on the development machine, so its tile geometry and
/// blocking (12 × 32, its blocking on this machine, the AVX2 packers with nr = 32) are
/// exercised through the driver with the generic portable kernel in its place.
#[test]
fn avx512_geometry_through_the_driver() {
    use super::driver::{execute_with, BSource, Epilogue, Problem};
    use super::microkernel::MicroKernel;
    let real = MicroKernel::for_isa(Isa::Avx512F);
    assert_eq!((real.mr, real.nr), (12, 32));
    let emu: &'static MicroKernel = Box::leak(Box::new(MicroKernel {
        mr: real.mr,
        nr: real.nr,
        fallback: real.fallback,
        from_caches: real.from_caches,
        blocking: real.blocking().into(),
        run: super::portable::kernel::<12, 32>,
        edge: None,
        simd_pack: real.simd_pack,
        wide_epilogue: real.wide_epilogue,
        format: real.format,
    }));
    let shapes = [
        (13, 385, 70),
        (257, 65, 257),
        (65, 800, 33),
        (1, 7, 63),
        (150, 390, 3100),
    ];
    for (si, &(m, k, n)) in shapes.iter().enumerate() {
        let x = rand_vec(m * k, 70 + si as u64);
        let wv = rand_vec(n * k, 700 + si as u64);
        let uv = rand_vec(n * k, 7000 + si as u64);
        let bias = rand_vec(n, 77 + si as u64);
        for dtype in DTYPES {
            let w = Stored::new(&wv, n, k, dtype);
            let up = Stored::new(&uv, n, k, dtype);
            let wt = transpose(w.mat()).unwrap();
            let (want, scale) = reference(&x, m, k, &w.values(), n, Some(&bias));
            let (u_ref, u_sc) = reference(&x, m, k, &up.values(), n, None);
            let (g_ref, g_sc) = reference(&x, m, k, &w.values(), n, None);
            for threads in [1, 2] {
                let cpu = Cpu::new(Some(threads));
                let what = format!("avx512 geometry {m}x{k}x{n} {dtype} threads={threads}");
                let epi = Epilogue::Store {
                    bias: Some(&bias),
                    bias_kept: None,
                };
                for b in [
                    BSource::Rows {
                        w: w.mat(),
                        kept: None,
                    },
                    BSource::KRows {
                        wt: wt.as_mat(),
                        kept: None,
                    },
                ] {
                    let prob = Problem {
                        x: &x,
                        m,
                        k,
                        b,
                        ncols: n,
                        epi,
                    };
                    let mut y = vec![f32::NAN; m * n];
                    execute_with(emu, &cpu, &prob, &mut y);
                    assert_close(&what, &y, &want, &scale);
                }
                let act = GateActivation::Silu;
                let prob = Problem {
                    x: &x,
                    m,
                    k,
                    b: BSource::Gated {
                        gate: w.mat(),
                        up: up.mat(),
                        kept: None,
                    },
                    ncols: n,
                    epi: Epilogue::Gated { act },
                };
                let mut h = vec![f32::NAN; m * n];
                execute_with(emu, &cpu, &prob, &mut h);
                for i in 0..m * n {
                    let want = act_f64(act, g_ref[i]) * u_ref[i];
                    let err = (h[i] as f64 - want).abs();
                    assert!(err <= gated_tol(g_ref[i], g_sc[i], u_ref[i], u_sc[i], want));
                }
            }
        }
    }
}

/// However unevenly the team splits a call (its boundary follows the slower CPU), the
/// products are bit-for-bit those of one thread: each output element is one part's, in the
/// same order of additions. Split by rows (257 × 65 × 257) and by panels (the others);
/// 130 × 900 × 1000 splits by panels with an A large enough to be packed once for both
/// threads (`driver::SHARED_A_MIN`), over three depth blocks and an edge panel of rows.
#[test]
fn uneven_thread_splits_give_the_same_bits() {
    use super::driver;
    use super::microkernel::MicroKernel;
    let shapes: &[(usize, usize, usize)] = &[
        (257, 65, 257),
        (7, 257, 257),
        (65, 800, 33),
        (130, 900, 1000),
    ];
    for isa in Isa::available() {
        let one = Cpu::with_isa(isa, Some(1)).unwrap();
        let two = Cpu::with_isa(isa, Some(2)).unwrap();
        let ker = MicroKernel::for_cpu(&two);
        let (m, k, n): (usize, usize, usize) = (130, 900, 1000);
        assert!(
            (driver::SHARED_A_MIN..=driver::SHARED_A_MAX).contains(&(m * k))
                && driver::split_panels(m.div_ceil(ker.mr), n.div_ceil(ker.nr), 2, ker.mr, ker.nr)
                && k > 2 * ker.blocking().kc
                && !m.is_multiple_of(ker.mr),
            "{isa:?}: {m}×{k}×{n} no longer takes the shared-A path it is here to test"
        );
        for (si, &(m, k, n)) in shapes.iter().enumerate() {
            let x = rand_vec(m * k, 60 + si as u64);
            let wv = rand_vec(n * k, 600 + si as u64);
            let uv = rand_vec(n * k, 6000 + si as u64);
            let w = Stored::new(&wv, n, k, FloatDType::F32);
            let u = Stored::new(&uv, n, k, FloatDType::F32);
            let wt = transpose(w.mat()).unwrap();
            let [kept, _] = kept_lists(n, 0.6, 70 + si as u64);
            let run = |cpu: &Cpu| {
                let mut ys = Vec::new();
                let mut y = vec![f32::NAN; m * n];
                gemm(cpu, &x, m, WeightOperand::row_major(w.mat()), None, &mut y).unwrap();
                ys.push(y);
                let mut y = vec![f32::NAN; m * n];
                let wt_op = WeightOperand::transposed(wt.as_mat());
                gemm(cpu, &x, m, wt_op, None, &mut y).unwrap();
                ys.push(y);
                let mut h = vec![f32::NAN; m * kept.len()];
                let act = GateActivation::Silu;
                gated_mlp(cpu, &x, m, w.mat(), u.mat(), Some(&kept), act, &mut h, None).unwrap();
                ys.push(h);
                ys
            };
            let want = run(&one);
            for rho in [1.0 / 3.0, 0.6, 1.0, 1.7, 3.0] {
                two.team().skew_next_split(rho);
                let got = run(&two);
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    let same = g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{isa:?} {m}x{k}x{n} rho {rho}: product {i} differs");
                }
            }
        }
    }
}

/// Packed once, the weights give bit-for-bit the products of packing on every call: same
/// microkernel, same blocking, same order of additions.
#[test]
fn packed_weights_give_the_same_bits() {
    use crate::cpu::{gated_mlp_packed, gemm_packed, PackedWeight};
    let cpus = cpus();
    for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, 20 + si as u64);
        let wv = rand_vec(n * k, 200 + si as u64);
        let uv = rand_vec(n * k, 300 + si as u64);
        let bias = rand_vec(n, 2000 + si as u64);
        let kept: Vec<u32> = (0..n as u32).rev().step_by(2).collect();
        for dtype in DTYPES {
            let w = Stored::new(&wv, n, k, dtype);
            let u = Stored::new(&uv, n, k, dtype);
            let wt = transpose(w.mat()).unwrap();
            for cpu in &cpus {
                let what = format!("{m}x{k}x{n} {dtype} {cpu:?}");
                let ops = [
                    WeightOperand::row_major(w.mat()),
                    WeightOperand::transposed(wt.as_mat()),
                    WeightOperand::RowMajor {
                        w: w.mat(),
                        kept_rows: Some(&kept),
                    },
                ];
                for op in ops {
                    let n_out = op.dims().1;
                    let packed = PackedWeight::pack(cpu, op).unwrap();
                    assert_eq!((packed.k(), packed.n()), op.dims());
                    let b = matches!(op, WeightOperand::Transposed { .. }).then_some(&bias[..]);
                    let (mut y0, mut y1) = (vec![0.0; m * n_out], vec![f32::NAN; m * n_out]);
                    gemm(cpu, &x, m, op, b, &mut y0).unwrap();
                    gemm_packed(cpu, &x, m, &packed, b, &mut y1).unwrap();
                    assert!(
                        y0.iter().zip(&y1).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{what} {op:?}"
                    );
                }
                for kept in [None, Some(&kept[..])] {
                    let c = kept.map_or(n, <[u32]>::len);
                    let packed = PackedWeight::pack_gated(cpu, w.mat(), u.mat(), kept).unwrap();
                    let (mut h0, mut h1) = (vec![0.0; m * c], vec![f32::NAN; m * c]);
                    let (mut e0, mut e1) = (vec![0.25; c], vec![0.25; c]);
                    let act = GateActivation::GeluTanh;
                    gated_mlp(
                        cpu,
                        &x,
                        m,
                        w.mat(),
                        u.mat(),
                        kept,
                        act,
                        &mut h0,
                        Some(&mut e0),
                    )
                    .unwrap();
                    gated_mlp_packed(cpu, &x, m, &packed, act, &mut h1, Some(&mut e1)).unwrap();
                    assert!(
                        h0.iter().zip(&h1).all(|(a, b)| a.to_bits() == b.to_bits())
                            && e0.iter().zip(&e1).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "gated {what} kept={}",
                        kept.is_some()
                    );
                }
            }
        }
    }
}

#[test]
fn packed_weights_refuse_another_isa_the_wrong_kind_and_bad_shapes() {
    use crate::cpu::{gated_mlp_packed, gemm_packed, PackedWeight};
    let wv = rand_vec(8 * 5, 1);
    let w = MatRef::new(WeightView::from_f32(&wv), 8, 5).unwrap();
    let portable = Cpu::with_isa(Isa::Portable, Some(1)).unwrap();
    let packed = PackedWeight::pack(&portable, WeightOperand::row_major(w)).unwrap();
    let gated = PackedWeight::pack_gated(&portable, w, w, None).unwrap();
    let x = vec![0.5f32; 3 * 5];
    let mut y = vec![0.0f32; 3 * 8];
    for isa in Isa::available().into_iter().filter(|&i| i != Isa::Portable) {
        let cpu = Cpu::with_isa(isa, Some(1)).unwrap();
        let err = gemm_packed(&cpu, &x, 3, &packed, None, &mut y).unwrap_err();
        assert!(err.to_string().contains("packed for portable"), "{err}");
    }
    let err = gated_mlp_packed(
        &portable,
        &x,
        3,
        &packed,
        GateActivation::Silu,
        &mut y,
        None,
    )
    .unwrap_err();
    assert!(err.to_string().contains("plain packed weight"), "{err}");
    let err = gemm_packed(&portable, &x, 3, &gated, None, &mut y).unwrap_err();
    assert!(err.to_string().contains("gated"), "{err}");
    assert!(matches!(
        gemm_packed(&portable, &x[..14], 3, &packed, None, &mut y),
        Err(KernelError::Length { operand: "x", .. })
    ));
    assert!(matches!(
        gemm_packed(&portable, &x, 3, &packed, Some(&[0.0; 7]), &mut y),
        Err(KernelError::Length {
            operand: "bias",
            ..
        })
    ));
    assert!(matches!(
        PackedWeight::pack(
            &portable,
            WeightOperand::RowMajor {
                w,
                kept_rows: Some(&[8])
            }
        ),
        Err(KernelError::IndexOutOfRange { .. })
    ));
}

/// The AVX2 A packer writes exactly the portable packer's panels (edge panels, depth
/// tails, offsets into X), for both SIMD tile heights.
#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_pack_a_equals_the_portable_packer() {
    if !std::arch::is_x86_feature_detected!("avx2") {
        return;
    }
    let (m, ldx) = (31usize, 53usize);
    let x = rand_vec(m * ldx, 77);
    for mr in [6usize, 12] {
        for rows in [0..m, 3..m, 5..17, 0..mr, 7..8] {
            for ks in [0..ldx, 5..13, 2..42, 0..8, 9..10] {
                let panels = rows.len().div_ceil(mr);
                let mut want = vec![f32::NAN; panels * mr * ks.len()];
                let mut got = vec![f32::NAN; panels * mr * ks.len()];
                super::pack::pack_a(&mut want, &x, ldx, rows.clone(), ks.clone(), mr);
                // SAFETY: AVX2 was detected; mr is even; the ranges lie inside x.
                unsafe { super::avx2::pack_a(&mut got, &x, ldx, rows.clone(), ks.clone(), mr) };
                assert!(
                    want.iter()
                        .zip(&got)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "mr {mr} rows {rows:?} ks {ks:?}"
                );
            }
        }
    }
}

/// The AVX2 `Wᵀ` packer writes exactly the portable packer's panels: every dtype, kept
/// (permuted, repeated) depth rows, full and partial last panels, blocks of more panels
/// than one pass deals, and columns offset into the stored rows.
#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_krows_packer_equals_the_portable_packer() {
    if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("f16c"))
    {
        return;
    }
    let (rows, ld) = (23usize, 16 * 21 + 5);
    let v = rand_vec(rows * ld, 91);
    let kept: Vec<usize> = (0..19).map(|i| (i * 7 + 3) % rows).collect();
    for dtype in DTYPES {
        let w = Stored::new(&v, rows, ld, dtype);
        let view = w.mat().data;
        for nr in [16usize, 32] {
            for (col0, jn, cols) in [
                (0, 1, 16),
                (0, 1, 5),
                (16, 11, 170),
                (5, 9, 9 * 16),
                (0, 20, 16 * 20),
            ] {
                let cols = cols.min(ld - col0).min(jn * nr);
                let jn = cols.div_ceil(nr);
                for kc in [1usize, 7, kept.len()] {
                    let start = |kk: usize| kept[kk] * ld + col0;
                    let mut want = vec![f32::NAN; jn * kc * nr];
                    let mut got = vec![f32::NAN; jn * kc * nr];
                    super::pack::pack_b_krows(&mut want, nr, kc, jn, view, start, cols);
                    // SAFETY: AVX2 and F16C were detected; nr is a multiple of 8.
                    unsafe { super::avx2::pack_b_krows(&mut got, nr, kc, jn, view, start, cols) };
                    assert!(
                        want.iter()
                            .zip(&got)
                            .all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{dtype} nr {nr} col0 {col0} jn {jn} cols {cols} kc {kc}"
                    );
                }
            }
        }
    }
}

/// The driver is correct for any blocking [`Blocking::normalized`] can give: the smallest
/// (one tile, depth 1), blockings that do not divide the shapes, this machine's, and the
/// largest, on every available kernel, both storage forms and the gated form.
///
/// [`Blocking::normalized`]: super::blocking::Blocking::normalized
#[test]
fn every_blocking_gives_the_product() {
    use super::blocking::Blocking;
    use super::driver::{execute_with, BSource, Epilogue, Problem};
    use super::microkernel::MicroKernel;
    let shapes = [(13, 385, 70), (50, 97, 129), (7, 1, 33), (61, 300, 5)];
    for isa in Isa::available() {
        let real = MicroKernel::for_isa(isa);
        let (mr, nr) = (real.mr, real.nr);
        let blockings = [
            Blocking {
                mc: 1,
                kc: 1,
                nc: 1,
            },
            Blocking {
                mc: 2 * mr + 1,
                kc: 37,
                nc: 3 * nr + 5,
            },
            real.fallback,
            real.blocking(),
            Blocking {
                mc: usize::MAX,
                kc: usize::MAX,
                nc: usize::MAX,
            },
        ];
        for blk in blockings {
            let blk = blk.normalized(mr, nr);
            let ker: &'static MicroKernel = Box::leak(Box::new(MicroKernel {
                mr,
                nr,
                fallback: real.fallback,
                from_caches: real.from_caches,
                blocking: blk.into(),
                run: real.run,
                edge: real.edge,
                simd_pack: real.simd_pack,
                wide_epilogue: real.wide_epilogue,
                format: real.format,
            }));
            for (si, &(m, k, n)) in shapes.iter().enumerate() {
                let x = rand_vec(m * k, 80 + si as u64);
                let wv = rand_vec(n * k, 800 + si as u64);
                let uv = rand_vec(n * k, 8000 + si as u64);
                let bias = rand_vec(n, 88 + si as u64);
                let w = Stored::new(&wv, n, k, FloatDType::BF16);
                let up = Stored::new(&uv, n, k, FloatDType::BF16);
                let wt = transpose(w.mat()).unwrap();
                let (want, scale) = reference(&x, m, k, &w.values(), n, Some(&bias));
                let (u_ref, u_sc) = reference(&x, m, k, &up.values(), n, None);
                let (g_ref, g_sc) = reference(&x, m, k, &w.values(), n, None);
                for threads in [1, 2] {
                    let cpu = Cpu::with_isa(isa, Some(threads)).unwrap();
                    let what = format!("{isa:?} {blk:?} {m}x{k}x{n} threads={threads}");
                    let epi = Epilogue::Store {
                        bias: Some(&bias),
                        bias_kept: None,
                    };
                    for b in [
                        BSource::Rows {
                            w: w.mat(),
                            kept: None,
                        },
                        BSource::KRows {
                            wt: wt.as_mat(),
                            kept: None,
                        },
                    ] {
                        let prob = Problem {
                            x: &x,
                            m,
                            k,
                            b,
                            ncols: n,
                            epi,
                        };
                        let mut y = vec![f32::NAN; m * n];
                        execute_with(ker, &cpu, &prob, &mut y);
                        assert_close(&what, &y, &want, &scale);
                    }
                    let act = GateActivation::Silu;
                    let prob = Problem {
                        x: &x,
                        m,
                        k,
                        b: BSource::Gated {
                            gate: w.mat(),
                            up: up.mat(),
                            kept: None,
                        },
                        ncols: n,
                        epi: Epilogue::Gated { act },
                    };
                    let mut h = vec![f32::NAN; m * n];
                    execute_with(ker, &cpu, &prob, &mut h);
                    for i in 0..m * n {
                        let want = act_f64(act, g_ref[i]) * u_ref[i];
                        let err = (h[i] as f64 - want).abs();
                        let tol = gated_tol(g_ref[i], g_sc[i], u_ref[i], u_sc[i], want);
                        assert!(err <= tol, "{what} gated {i}: {err:e} > {tol:e}");
                    }
                }
            }
        }
    }
}

/// The threads split the B panels at the shapes of π0.5's expert and of FastV-shortened
/// layers (so both cores are busy at M = 50), and the rows where there are too few panels
/// to go round evenly.
#[test]
fn threads_split_what_balances_their_work() {
    use super::driver::split_panels;
    let (mr, nr) = (6, 16);
    for m in [50usize, 300, 605] {
        for n in [1024, 2816, 4096, 11008] {
            assert!(split_panels(m.div_ceil(mr), n / nr, 2, mr, nr), "{m}×{n}");
            assert!(
                split_panels(m.div_ceil(mr), n / nr, 16, mr, nr),
                "{m}×{n} 16 threads"
            );
        }
    }
    // 5 panels over 2 threads is 3 against 2; 605 rows split 51 against 50 tiles.
    assert!(!split_panels(605usize.div_ceil(mr), 5, 2, mr, nr));
    // One panel: the rows; fewer row tiles than threads: the panels.
    assert!(!split_panels(43, 1, 2, mr, nr));
    assert!(split_panels(1, 8, 2, mr, nr));
    // The AVX-512 tile (12 × 32): a 128-wide ViT's out projection (261 × 128 · 128ᵀ, 4
    // panels; 2 a thread do not repay each thread packing all of A) splits the rows;
    // OFT-mini's LLM projections (600 × 512 · 512ᵀ, 16 panels) the panels.
    assert!(!split_panels(261usize.div_ceil(12), 128 / 32, 2, 12, 32));
    assert!(split_panels(600usize.div_ceil(12), 512 / 32, 2, 12, 32));
}

/// Products of one input (an attention layer's q, k and v: kept rows, a bias, stored
/// transposed or packed) run together give bit for bit what one `gemm` each gives, on
/// every ISA, on one thread and on two however unevenly the call's panels split (the
/// boundary then falls inside any of the products). The first two shapes take the
/// one-call path over a shared A, the last runs the products one by one. Products of
/// different inputs are an error.
#[test]
fn products_of_one_input_equal_separate_products() {
    use super::driver;
    use super::microkernel::MicroKernel;
    // (m, k, [n of each product]).
    let shapes: &[(usize, usize, [usize; 3])] = &[
        (130, 512, [384, 128, 128]),
        (300, 520, [512, 520, 512]),
        (37, 65, [63, 7, 7]),
    ];
    for isa in Isa::available() {
        let one = Cpu::with_isa(isa, Some(1)).unwrap();
        let two = Cpu::with_isa(isa, Some(2)).unwrap();
        let ker = MicroKernel::for_cpu(&two);
        for (si, &(m, k, ns)) in shapes.iter().enumerate() {
            let one_call = (driver::SHARED_A_MIN..=driver::SHARED_A_MAX).contains(&(m * k))
                && driver::split_panels(
                    m.div_ceil(ker.mr),
                    ns.iter().map(|n| n.div_ceil(ker.nr)).sum(),
                    2,
                    ker.mr,
                    ker.nr,
                );
            assert_eq!(one_call, si < 2, "{isa:?} {m}x{k}: not the path it tests");
            let seed = 90 + 10 * si as u64;
            let x = rand_vec(m * k, seed);
            let ws: Vec<Vec<f32>> = ns
                .iter()
                .map(|&n| rand_vec(n * k, seed + 1 + n as u64))
                .collect();
            let stored: Vec<Stored> = ns
                .iter()
                .zip(&ws)
                .map(|(&n, w)| Stored::new(w, n, k, FloatDType::BF16))
                .collect();
            let wt = transpose(stored[1].mat()).unwrap();
            let bias = rand_vec(ns[0], seed + 7);
            let [kept, _] = kept_lists(ns[0], 0.7, seed + 8);
            for cpu in [&one, &two] {
                let packed =
                    PackedWeight::pack(cpu, WeightOperand::row_major(stored[2].mat())).unwrap();
                let q = WeightOperand::RowMajor {
                    w: stored[0].mat(),
                    kept_rows: Some(&kept),
                };
                let kt = WeightOperand::transposed(wt.as_mat());
                let widths = [kept.len(), ns[1], ns[2]];
                let mut want: Vec<Vec<f32>> =
                    widths.iter().map(|n| vec![f32::NAN; m * n]).collect();
                gemm(cpu, &x, m, q, Some(&bias), &mut want[0]).unwrap();
                gemm(cpu, &x, m, kt, None, &mut want[1]).unwrap();
                gemm_packed(cpu, &x, m, &packed, None, &mut want[2]).unwrap();
                for rho in [1.0, 0.3, 2.5] {
                    let mut got: Vec<Vec<f32>> =
                        widths.iter().map(|n| vec![f32::NAN; m * n]).collect();
                    let [g0, g1, g2] = &mut got[..] else {
                        unreachable!()
                    };
                    let products = vec![
                        GemmProduct::new("test", &x, m, q, Some(&bias), g0).unwrap(),
                        GemmProduct::new("test", &x, m, kt, None, g1).unwrap(),
                        GemmProduct::packed("test", cpu, &x, m, &packed, None, g2).unwrap(),
                    ];
                    cpu.team().skew_next_split(rho);
                    gemm_shared_input(cpu, products).unwrap();
                    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                        let same = g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "{cpu:?} {m}x{k} rho {rho}: product {i} differs");
                    }
                }
            }
        }
    }
    let cpu = Cpu::with_isa(Isa::Portable, Some(2)).unwrap();
    let (x, other) = (vec![1.0f32; 8], vec![1.0f32; 8]);
    let w = Stored::new(&[1.0; 4], 2, 2, FloatDType::F32);
    let (mut y0, mut y1) = (vec![0.0f32; 8], vec![0.0f32; 8]);
    let products = vec![
        GemmProduct::new(
            "test",
            &x,
            4,
            WeightOperand::row_major(w.mat()),
            None,
            &mut y0,
        )
        .unwrap(),
        GemmProduct::new(
            "test",
            &other,
            4,
            WeightOperand::row_major(w.mat()),
            None,
            &mut y1,
        )
        .unwrap(),
    ];
    let e = gemm_shared_input(&cpu, products).unwrap_err().to_string();
    assert!(e.contains("product 1 reads another input"), "{e}");
}
