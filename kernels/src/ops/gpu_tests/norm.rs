//! The GPU norms against the CPU device: hidden sizes off the 256-thread workgroup, row
//! ranges of larger tensors on both sides, gains in every dtype (as f32 values and in their
//! stored dtype), more rows than one grid dimension holds, and the CPU's errors.

use super::{assert_close, gpu, prepared, stored, values};
use crate::ops::{self, Gain};
use crate::{DType, Device, KernelError, Tensor, ViewMut, Weight};

const DIMS: [usize; 6] = [1, 7, 63, 65, 257, 1000];
const ROWS: [usize; 3] = [1, 7, 65];
const TOL: f32 = 1e-5;

fn on(d: &Device, shape: &[usize], v: &[f32]) -> Tensor {
    Tensor::from_f32(shape.to_vec(), v)
        .unwrap()
        .to_device(d)
        .unwrap()
}

fn scaled(n: usize, seed: u64, scale: f32, offset: f32) -> Vec<f32> {
    values(n, seed).iter().map(|v| v * scale + offset).collect()
}

/// A per-channel parameter: `Role::Values` (f32 on the GPU) or a one-row `Role::Table`
/// (kept in its stored dtype there, converted in the shader).
fn channel_weight(d: &Device, v: &[f32], dtype: DType, table: bool) -> Weight {
    let w = if table {
        Weight::table("norm.weight", stored(vec![1, v.len()], v, dtype))
    } else {
        Weight::values("norm.weight", stored(vec![v.len()], v, dtype))
    };
    prepared(w.unwrap(), d)
}

const WEIGHT_FORMS: [(DType, bool); 5] = [
    (DType::F32, false),
    (DType::BF16, false),
    (DType::F16, false),
    (DType::BF16, true),
    (DType::F16, true),
];

#[test]
fn rms_norm_matches_the_cpu_for_every_gain_form_dtype_and_row_range() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    for &dim in &DIMS {
        let wv = scaled(dim, 5 + dim as u64, 1.5, 0.0);
        for &rows in &ROWS {
            let x = scaled((rows + 3) * dim, (rows * 31 + dim) as u64, 3.0, 0.0);
            let y0 = values((rows + 2) * dim, 9);
            for (dtype, table) in WEIGHT_FORMS {
                for form in 0..3 {
                    let run = |d: &Device| {
                        let w = channel_weight(d, &wv, dtype, table);
                        let gain = match form {
                            0 => Gain::None,
                            1 => Gain::Mul(&w),
                            _ => Gain::OnePlus(&w),
                        };
                        let xd = on(d, &[rows + 3, dim], &x);
                        let mut y = on(d, &[rows + 2, dim], &y0);
                        ops::rms_norm(
                            d,
                            xd.rows(2..2 + rows).unwrap(),
                            gain,
                            1e-6,
                            y.rows_mut(1..1 + rows).unwrap(),
                        )
                        .unwrap();
                        y.to_f32_vec().unwrap()
                    };
                    assert_close(
                        &run(gpu),
                        &run(&cpu),
                        TOL,
                        &format!("rms_norm {rows}x{dim} {dtype} table={table} form={form}"),
                    );
                }
            }
        }
    }
}

#[test]
fn layer_norm_matches_the_cpu_with_and_without_affine_on_offset_data() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    for &dim in &DIMS {
        let wv = scaled(dim, 7 + dim as u64, 1.5, 0.0);
        let bv = scaled(dim, 11 + dim as u64, 1.5, 0.0);
        for &rows in &ROWS {
            // A common offset of 50, which the two-pass statistics keep out of the sums.
            let x = scaled((rows + 1) * dim, (rows * 17 + dim) as u64, 3.0, 50.0);
            let y0 = values((rows + 3) * dim, 10);
            for (dtype, table) in WEIGHT_FORMS {
                for (with_w, with_b) in [(false, false), (true, true), (true, false), (false, true)]
                {
                    let run = |d: &Device| {
                        let w = channel_weight(d, &wv, dtype, table);
                        let b = channel_weight(d, &bv, dtype, table);
                        let xd = on(d, &[rows + 1, dim], &x);
                        let mut y = on(d, &[rows + 3, dim], &y0);
                        ops::layer_norm(
                            d,
                            xd.rows(1..1 + rows).unwrap(),
                            with_w.then_some(&w),
                            with_b.then_some(&b),
                            1e-5,
                            y.rows_mut(2..2 + rows).unwrap(),
                        )
                        .unwrap();
                        y.to_f32_vec().unwrap()
                    };
                    assert_close(
                        &run(gpu),
                        &run(&cpu),
                        TOL,
                        &format!(
                            "layer_norm {rows}x{dim} {dtype} table={table} w={with_w} b={with_b}"
                        ),
                    );
                }
            }
        }
    }
}

/// adaRMS, modulate and the gated residual read their per-channel rows from one
/// conditioning tensor (`[3 × dim]`: scale, shift, gate), at row offsets.
#[test]
fn ada_rms_modulate_and_gated_residual_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    for &dim in &DIMS {
        let cond = scaled(3 * dim, 40 + dim as u64, 0.5, 0.0);
        for &rows in &[1usize, 7, 65, 257] {
            let x = scaled((rows + 2) * dim, (rows * 13 + dim) as u64, 2.0, 0.0);
            let branch = values(rows * dim, 41);
            let y0 = values((rows + 1) * dim, 42);
            let run = |d: &Device| {
                let c = on(d, &[3, dim], &cond);
                let (scale, shift, gate) = (
                    c.rows(0..1).unwrap(),
                    c.rows(1..2).unwrap(),
                    c.rows(2..3).unwrap(),
                );
                let xd = on(d, &[rows + 2, dim], &x);
                let xv = xd.rows(1..1 + rows).unwrap();
                let mut y = on(d, &[rows + 1, dim], &y0);
                ops::ada_rms_norm(d, xv, scale, shift, 1e-6, y.rows_mut(1..1 + rows).unwrap())
                    .unwrap();
                let mut m = on(d, &[rows + 2, dim], &x);
                ops::modulate(d, m.rows_mut(1..1 + rows).unwrap(), scale, shift).unwrap();
                let bd = on(d, &[rows, dim], &branch);
                let mut h = on(d, &[rows + 2, dim], &x);
                ops::gated_residual_add(d, h.rows_mut(2..2 + rows).unwrap(), bd.view(), gate)
                    .unwrap();
                [y, m, h].map(|t| t.to_f32_vec().unwrap())
            };
            let (got, want) = (run(gpu), run(&cpu));
            for (i, name) in ["ada_rms_norm", "modulate", "gated_residual_add"]
                .iter()
                .enumerate()
            {
                assert_close(&got[i], &want[i], TOL, &format!("{name} {rows}x{dim}"));
            }
        }
    }
}

/// Host memory on both sides (uploaded for the op, the output read back).
#[test]
fn norms_read_and_write_host_memory() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (rows, dim) = (5, 300);
    let x = scaled(rows * dim, 3, 2.0, 0.5);
    let s = scaled(dim, 4, 0.5, 0.0);
    let run = |d: &Device| {
        let w = channel_weight(d, &s, DType::BF16, true);
        let mut y = vec![0.25f32; rows * dim];
        ops::rms_norm(
            d,
            crate::View::host(&x, dim).unwrap(),
            Gain::OnePlus(&w),
            1e-6,
            ViewMut::host(&mut y, dim).unwrap(),
        )
        .unwrap();
        let mut m = x.clone();
        ops::modulate(
            d,
            ViewMut::host(&mut m, dim).unwrap(),
            crate::View::host(&s, dim).unwrap(),
            crate::View::host(&s, dim).unwrap(),
        )
        .unwrap();
        (y, m)
    };
    let ((yg, mg), (yc, mc)) = (run(gpu), run(&cpu));
    assert_close(&yg, &yc, TOL, "rms_norm host");
    assert_close(&mg, &mc, TOL, "modulate host");
}

/// More rows than one grid dimension holds (65535 workgroups): the rest run on the y axis,
/// and so do the elements of the per-channel kernels past 65535 · 256.
#[test]
fn rows_past_one_grid_dimension_are_all_normalised() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (rows, dim) = (66_000, 3);
    let x = scaled(rows * dim, 77, 2.0, 0.0);
    let run = |d: &Device| {
        let xd = on(d, &[rows, dim], &x);
        let mut y = Tensor::zeros(d, &[rows, dim]).unwrap();
        ops::rms_norm(d, xd.view(), Gain::None, 1e-6, y.view_mut()).unwrap();
        y.to_f32_vec().unwrap()
    };
    assert_close(&run(gpu), &run(&cpu), TOL, "rms_norm 66000 rows");
    // One row (64 elements) past 65535 workgroups of 256 for the elementwise grid.
    let (rows, dim) = (65_535 * 256 / 64 + 1, 64);
    let x = scaled(rows * dim, 78, 2.0, 0.0);
    let c = scaled(2 * dim, 79, 0.5, 0.0);
    let run = |d: &Device| {
        let cd = on(d, &[2, dim], &c);
        let mut m = on(d, &[rows, dim], &x);
        ops::modulate(
            d,
            m.view_mut(),
            cd.rows(0..1).unwrap(),
            cd.rows(1..2).unwrap(),
        )
        .unwrap();
        m.to_f32_vec().unwrap()
    };
    assert_close(
        &run(gpu),
        &run(&cpu),
        TOL,
        "modulate past one grid dimension",
    );
}

/// Every shape error of the CPU kernels is the same error on the GPU, before anything runs.
#[test]
fn bad_operands_give_the_cpu_errors() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let errors = |d: &Device| -> Vec<KernelError> {
        let x = on(d, &[3, 4], &values(12, 1));
        let empty = Tensor::zeros(d, &[3, 0]).unwrap();
        let w4 = channel_weight(d, &values(4, 2), DType::F32, false);
        let w5 = channel_weight(d, &values(5, 3), DType::BF16, true);
        let v4 = on(d, &[1, 4], &values(4, 4));
        let v5 = on(d, &[1, 5], &values(5, 5));
        let mut y = Tensor::zeros(d, &[3, 4]).unwrap();
        let mut short = Tensor::zeros(d, &[2, 4]).unwrap();
        let mut h = on(d, &[3, 4], &values(12, 6));
        let branch = on(d, &[2, 4], &values(8, 7));
        vec![
            // rms_norm: a wrong output, a wrong gain, no columns.
            ops::rms_norm(d, x.view(), Gain::None, 1e-6, short.view_mut()).unwrap_err(),
            ops::rms_norm(d, x.view(), Gain::Mul(&w5), 1e-6, y.view_mut()).unwrap_err(),
            ops::rms_norm(d, x.view(), Gain::OnePlus(&w5), 1e-6, y.view_mut()).unwrap_err(),
            ops::rms_norm(d, empty.view(), Gain::Mul(&w4), 1e-6, y.view_mut()).unwrap_err(),
            // layer_norm: a wrong weight, a wrong bias, a wrong output.
            ops::layer_norm(d, x.view(), Some(&w5), None, 1e-6, y.view_mut()).unwrap_err(),
            ops::layer_norm(d, x.view(), Some(&w4), Some(&w5), 1e-6, y.view_mut()).unwrap_err(),
            ops::layer_norm(d, x.view(), None, None, 1e-6, short.view_mut()).unwrap_err(),
            // ada_rms_norm: a wrong scale, a wrong shift, a wrong output.
            ops::ada_rms_norm(d, x.view(), v5.view(), v4.view(), 1e-6, y.view_mut()).unwrap_err(),
            ops::ada_rms_norm(d, x.view(), v4.view(), v5.view(), 1e-6, y.view_mut()).unwrap_err(),
            ops::ada_rms_norm(d, x.view(), v4.view(), v4.view(), 1e-6, short.view_mut())
                .unwrap_err(),
            // modulate: a wrong scale, a wrong shift, no columns.
            ops::modulate(d, h.view_mut(), v5.view(), v4.view()).unwrap_err(),
            ops::modulate(d, h.view_mut(), v4.view(), v5.view()).unwrap_err(),
            ops::modulate(
                d,
                Tensor::zeros(d, &[2, 0]).unwrap().view_mut(),
                v4.view(),
                v4.view(),
            )
            .unwrap_err(),
            // gated_residual_add: a wrong branch, a wrong gate.
            ops::gated_residual_add(d, h.view_mut(), branch.view(), v4.view()).unwrap_err(),
            ops::gated_residual_add(d, h.view_mut(), x.view(), v5.view()).unwrap_err(),
        ]
    };
    let (got, want) = (errors(gpu), errors(&cpu));
    assert_eq!(got.len(), want.len());
    for (i, (g, c)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g, c, "error case {i}");
    }
    assert!(matches!(got[0], KernelError::Length { operand: "y", .. }));
    assert!(matches!(got[3], KernelError::Shape { .. }));
    // The operands were left alone: h is still its initial values.
    let mut h = on(gpu, &[3, 4], &values(12, 6));
    let v5 = on(gpu, &[1, 5], &values(5, 5));
    assert!(ops::gated_residual_add(gpu, h.view_mut(), v5.view(), v5.view()).is_err());
    assert_eq!(h.to_f32_vec().unwrap(), values(12, 6));
    gpu.synchronize().unwrap();
}

/// A gain prepared for the CPU only is refused by name on the GPU.
#[test]
fn a_gain_not_prepared_for_the_gpu_is_named() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let w = channel_weight(&cpu, &values(4, 2), DType::F32, false);
    let x = on(gpu, &[3, 4], &values(12, 1));
    let mut y = Tensor::zeros(gpu, &[3, 4]).unwrap();
    let e = ops::rms_norm(gpu, x.view(), Gain::Mul(&w), 1e-6, y.view_mut()).unwrap_err();
    assert!(matches!(e, KernelError::NotPrepared { .. }), "{e}");
    assert!(e.to_string().contains("norm.weight"), "{e}");
    let e = ops::layer_norm(gpu, x.view(), None, Some(&w), 1e-6, y.view_mut()).unwrap_err();
    assert!(matches!(e, KernelError::NotPrepared { .. }), "{e}");
}
