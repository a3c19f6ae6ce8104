//! The bf16-compute GEMM and gated MLP (the `vdpbf16ps` kernel) against the f64 reference
//! on bf16-rounded operands: X and the stored weights rounded to nearest even, the
//! products then exact in f32, so the bound is the f32 tests' (`TOL` of `Σ|x||w|`) and a
//! missed rounding, a pair from the wrong depths or a zero pad in the wrong place fails it.
//! Skipped, saying why, on a CPU without AVX-512-BF16.

use super::tests::{
    assert_close, assert_gated_close, kept_lists, rand_vec, reference, slice_rows, Stored, DTYPES,
};
use super::*;
use super::{gated_mlp, GateActivation};
use crate::Compute;

/// One- and two-thread bf16 contexts, or `None` (after saying so) where the CPU lacks
/// the features.
fn bf16_cpus(test: &str) -> Option<Vec<Cpu>> {
    let missing = Compute::Bf16.missing_features();
    if !missing.is_empty() {
        eprintln!(
            "{test}: skipped: bf16 compute needs {}, which this CPU does not report",
            missing.join(" + ")
        );
        return None;
    }
    Some(
        [1, 2]
            .map(|t| Cpu::new(Some(t)).with_compute(Compute::Bf16).unwrap())
            .into(),
    )
}

fn to_bf16(v: &[f32]) -> Vec<f32> {
    v.iter()
        .map(|&x| half::bf16::from_f32(x).to_f32())
        .collect()
}

/// Depths around the pair boundary (odd, even), across the kc = 384 block of Zen 5's
/// rule, and an odd K whose last block is odd: the zero pad of the last word.
const SHAPES: [(usize, usize, usize); 9] = [
    (1, 1, 1),
    (5, 2, 31),
    (12, 15, 32),
    (13, 16, 33),
    (7, 17, 64),
    (37, 33, 70),
    (3, 400, 45),
    (25, 777, 97),
    (130, 1031, 300),
];

#[test]
fn bf16_gemm_matches_the_reference_on_rounded_operands() {
    let Some(cpus) = bf16_cpus("bf16_gemm_matches_the_reference_on_rounded_operands") else {
        return;
    };
    for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, 10 + si as u64);
        let wv = rand_vec(n * k, 100 + si as u64);
        let bias = rand_vec(n, 1000 + si as u64);
        let xr = to_bf16(&x);
        for dtype in DTYPES {
            let w = Stored::new(&wv, n, k, dtype);
            let wt = transpose(w.mat()).unwrap();
            let (want, scale) = reference(&xr, m, k, &to_bf16(&w.values()), n, Some(&bias));
            for cpu in &cpus {
                let what = format!("bf16 compute {m}x{k}x{n} {dtype} {cpu:?}");
                for op in [
                    WeightOperand::row_major(w.mat()),
                    WeightOperand::transposed(wt.as_mat()),
                ] {
                    let mut y = vec![f32::NAN; m * n];
                    gemm(cpu, &x, m, op, Some(&bias), &mut y).unwrap();
                    assert_close(&format!("{what} {op:?}"), &y, &want, &scale);
                }
                // Kept rows and kept input channels give, bit for bit, the dense product on
                // the sliced weights: the same words in the same order.
                for kept in kept_lists(n, 0.4, 20 + si as u64) {
                    let nk = kept.len();
                    let sliced = Stored::new(&slice_rows(&wv, k, &kept), nk, k, dtype);
                    let op = WeightOperand::RowMajor {
                        w: w.mat(),
                        kept_rows: Some(&kept),
                    };
                    let (mut ys, mut yd) = (vec![f32::NAN; m * nk], vec![f32::NAN; m * nk]);
                    gemm(cpu, &x, m, op, None, &mut ys).unwrap();
                    gemm(
                        cpu,
                        &x,
                        m,
                        WeightOperand::row_major(sliced.mat()),
                        None,
                        &mut yd,
                    )
                    .unwrap();
                    assert_eq!(ys, yd, "{what} kept rows {kept:?}");
                }
                for kept in kept_lists(k, 0.4, 30 + si as u64) {
                    let kk = kept.len();
                    let xk = rand_vec(m * kk, 60 + si as u64);
                    let wt_vals = wt.as_mat().data.to_f32_vec();
                    let sliced = Stored::new(&slice_rows(&wt_vals, n, &kept), kk, n, dtype);
                    let op = WeightOperand::Transposed {
                        wt: wt.as_mat(),
                        kept_cols: Some(&kept),
                    };
                    let mut ys = vec![f32::NAN; m * n];
                    gemm(cpu, &xk, m, op, None, &mut ys).unwrap();
                    let mut yd = vec![f32::NAN; m * n];
                    let op = WeightOperand::transposed(sliced.mat());
                    gemm(cpu, &xk, m, op, None, &mut yd).unwrap();
                    assert_eq!(ys, yd, "{what} kept cols {kept:?}");
                }
            }
        }
    }
}

#[test]
fn bf16_gated_mlp_matches_the_reference_on_rounded_operands() {
    let Some(cpus) = bf16_cpus("bf16_gated_mlp_matches_the_reference_on_rounded_operands") else {
        return;
    };
    for (si, &(m, k, c)) in SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, 40 + si as u64);
        let gv: Vec<f32> = rand_vec(c * k, 400 + si as u64)
            .iter()
            .map(|v| v * 3.0 / (k as f32).sqrt())
            .collect();
        let uv = rand_vec(c * k, 4000 + si as u64);
        let xr = to_bf16(&x);
        for dtype in DTYPES {
            let gate = Stored::new(&gv, c, k, dtype);
            let up = Stored::new(&uv, c, k, dtype);
            let (g_ref, g_sc) = reference(&xr, m, k, &to_bf16(&gate.values()), c, None);
            let (u_ref, u_sc) = reference(&xr, m, k, &to_bf16(&up.values()), c, None);
            for act in [GateActivation::Silu, GateActivation::GeluTanh] {
                for cpu in &cpus {
                    let what = format!("bf16 gated {m}x{k}x{c} {dtype} {act:?} {cpu:?}");
                    let mut h = vec![f32::NAN; m * c];
                    gated_mlp(cpu, &x, m, gate.mat(), up.mat(), None, act, &mut h, None).unwrap();
                    assert_gated_close(&what, &h, act, (&g_ref, &g_sc), (&u_ref, &u_sc));
                }
            }
        }
    }
}

/// Packed once in bf16 pairs (half the f32 panels' bytes), the weights give the bits of
/// packing on every call; an f32 context refuses them, and a bf16 one refuses f32 panels.
#[test]
fn bf16_packed_weights_give_the_same_bits_and_refuse_f32_contexts() {
    use crate::cpu::{gated_mlp_packed, gemm_packed, PackedWeight};
    let Some(cpus) = bf16_cpus("bf16_packed_weights_give_the_same_bits_and_refuse_f32_contexts")
    else {
        return;
    };
    let f32_cpu = Cpu::new(Some(1));
    for (si, &(m, k, n)) in SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, 50 + si as u64);
        let wv = rand_vec(n * k, 500 + si as u64);
        let uv = rand_vec(n * k, 600 + si as u64);
        for dtype in DTYPES {
            let w = Stored::new(&wv, n, k, dtype);
            let u = Stored::new(&uv, n, k, dtype);
            let wt = transpose(w.mat()).unwrap();
            for cpu in &cpus {
                let what = format!("bf16 packed {m}x{k}x{n} {dtype} {cpu:?}");
                for op in [
                    WeightOperand::row_major(w.mat()),
                    WeightOperand::transposed(wt.as_mat()),
                ] {
                    let packed = PackedWeight::pack(cpu, op).unwrap();
                    assert_eq!(packed.compute(), Compute::Bf16);
                    let f32_packed = PackedWeight::pack(&f32_cpu, op).unwrap();
                    // ⌈k/2⌉ words deep where the f32 panels are k (the same 32-wide panels).
                    assert_eq!(
                        packed.size_bytes() * k,
                        f32_packed.size_bytes() * k.div_ceil(2),
                        "{what}"
                    );
                    let (mut y0, mut y1) = (vec![0.0; m * n], vec![f32::NAN; m * n]);
                    gemm(cpu, &x, m, op, None, &mut y0).unwrap();
                    gemm_packed(cpu, &x, m, &packed, None, &mut y1).unwrap();
                    assert!(
                        y0.iter().zip(&y1).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{what} {op:?}"
                    );
                    let refused = gemm_packed(&f32_cpu, &x, m, &packed, None, &mut y1);
                    assert!(
                        refused.is_err_and(|e| e.to_string().contains("bf16 compute")),
                        "{what}"
                    );
                    let refused = gemm_packed(cpu, &x, m, &f32_packed, None, &mut y1);
                    assert!(refused.is_err(), "{what}: f32 panels on a bf16 context");
                }
                let packed = PackedWeight::pack_gated(cpu, w.mat(), u.mat(), None).unwrap();
                let (mut h0, mut h1) = (vec![0.0; m * n], vec![f32::NAN; m * n]);
                let act = GateActivation::Silu;
                gated_mlp(cpu, &x, m, w.mat(), u.mat(), None, act, &mut h0, None).unwrap();
                gated_mlp_packed(cpu, &x, m, &packed, act, &mut h1, None).unwrap();
                assert!(
                    h0.iter().zip(&h1).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "gated {what}"
                );
            }
        }
    }
}
