//! The GEMM, the gated MLP and the channel energy on the GPU against the CPU on awkward
//! shapes; the GPU tensor's storage; the errors for operands of another device.

use super::{assert_close, gpu, prepared, stored, values};
use crate::ops::{self, GateActivation};
use crate::wgpu::gemm::{with_path, Path};
use crate::wgpu::AdapterRequest;
use crate::{DType, Device, GateUp, Indices, KernelError, Tensor, Weight};

/// Runs `check` (given the path's name for messages) on the subgroup path, its
/// partial-subgroup fallback and the shared-memory path; says SKIPPED on stderr and runs
/// nothing where `gpu` was opened without subgroup operations.
fn on_every_path(gpu: &Device, op: &str, check: impl Fn(&str)) {
    let entry = gpu.gpu_adapter().expect("a wgpu device");
    if !entry.subgroups {
        eprintln!(
            "SKIPPED: {} was opened without subgroup operations (no {op} subgroup path)",
            entry.name
        );
        return;
    }
    for (path, what) in [
        (Path::Subgroup, "subgroup: "),
        (Path::SubgroupPartial, "partial-subgroup fallback: "),
        (Path::Shared, "shared: "),
    ] {
        with_path(path, || check(what));
    }
}

/// Odd M, K off the 16-wide tile, N = 7 and past one 64-wide block.
const LINEAR_SHAPES: &[(usize, usize, usize)] =
    &[(1, 1, 7), (7, 17, 7), (65, 63, 65), (3, 130, 129)];

/// `linear` on `gpu` against the CPU for `(m, k, n)` in every role, dtype, kept form and
/// with and without bias; x read from row `x_at` of its tensor, shifted `x_shift` elements
/// further (x's element offset need not be a multiple of its row), and y written from row
/// `y_at` of one whose other rows must keep their values.
fn check_linear(
    gpu: &Device,
    (m, k, n): (usize, usize, usize),
    (x_at, x_shift, y_at): (usize, usize, usize),
    what: &str,
) {
    let cpu = Device::cpu(Some(1));
    let w_vals = values(n * k, 2);
    let b_vals = values(n.max(k), 3);
    for dtype in [DType::F32, DType::BF16, DType::F16] {
        for transposed in [false, true] {
            let w = stored(vec![n, k], &w_vals, dtype);
            let make = || {
                if transposed {
                    Weight::linear_transposed("w", w.clone()).unwrap()
                } else {
                    Weight::linear("w", w.clone()).unwrap()
                }
            };
            let (wc, wg) = (prepared(make(), &cpu), prepared(make(), gpu));
            // A linear weight keeps output rows; a transposed one input channels.
            let (dim, out_full) = if transposed { (k, n) } else { (n, n) };
            let bias_of = |d: &Device| {
                prepared(
                    Weight::values(
                        "b",
                        Tensor::from_f32(vec![out_full], &b_vals[..out_full]).unwrap(),
                    )
                    .unwrap(),
                    d,
                )
            };
            let (bc, bg) = (bias_of(&cpu), bias_of(gpu));
            let kept_list: Vec<u32> = (0..dim as u32).rev().filter(|i| i % 3 != 1).collect();
            for kept in [None, Some(kept_list.clone())] {
                for with_bias in [false, true] {
                    let cols_in = if transposed {
                        kept.as_ref().map_or(k, Vec::len)
                    } else {
                        k
                    };
                    let cols_out = if transposed {
                        n
                    } else {
                        kept.as_ref().map_or(n, Vec::len)
                    };
                    // x flat, one element a row, so its region may start anywhere.
                    let x_len = (x_at + m + 1) * cols_in + x_shift;
                    let x_from = x_at * cols_in + x_shift;
                    let xin = Tensor::from_f32(vec![x_len, 1], &values(x_len, 4)).unwrap();
                    let y_rows = y_at + m + 1;
                    let y0 =
                        Tensor::from_f32(vec![y_rows, cols_out], &values(y_rows * cols_out, 5))
                            .unwrap();
                    let run = |d: &Device, w: &Weight, b: &Weight| {
                        let idx = kept.as_ref().map(|k| Indices::new(d, k));
                        let xd = xin.to_device(d).unwrap();
                        let mut y = y0.to_device(d).unwrap();
                        ops::linear(
                            d,
                            xd.rows(x_from..x_from + m * cols_in)
                                .unwrap()
                                .reshape(m, cols_in)
                                .unwrap(),
                            w,
                            with_bias.then_some(b),
                            idx.as_ref(),
                            y.rows_mut(y_at..y_at + m).unwrap(),
                        )
                        .unwrap();
                        y.to_f32_vec().unwrap()
                    };
                    let want = run(&cpu, &wc, &bc);
                    let got = run(gpu, &wg, &bg);
                    assert_close(
                        &got,
                        &want,
                        1e-5,
                        &format!(
                            "{what}m{m} k{k} n{n} x at {x_from} {dtype} transposed={transposed} kept={} bias={with_bias}",
                            kept.is_some()
                        ),
                    );
                }
            }
        }
    }
}

#[test]
fn linear_matches_the_cpu_for_every_role_dtype_and_kept_list() {
    let Some(gpu) = gpu() else { return };
    for &shape in LINEAR_SHAPES {
        check_linear(gpu, shape, (0, 0, 0), "");
    }
}

#[test]
fn linear_matches_the_cpu_on_the_subgroup_and_the_shared_memory_path() {
    let Some(gpu) = gpu() else { return };
    on_every_path(gpu, "GEMM", |what| {
        // M past two blocks, and K past several tiles off their multiple.
        for &shape in LINEAR_SHAPES.iter().chain(&[(129, 47, 70)]) {
            check_linear(gpu, shape, (3, 0, 2), what);
        }
    });
}

/// Where the vector loads are taken: k and n multiples of 4 (x as vec4 from an aligned
/// offset, the stored rows, k or n long, as 4-element vectors), past one block and tile.
const VEC_SHAPES: &[(usize, usize, usize)] = &[(5, 64, 68), (65, 132, 36)];

#[test]
fn linear_with_and_without_vector_loads_matches_the_cpu_on_every_path() {
    let Some(gpu) = gpu() else { return };
    on_every_path(gpu, "GEMM", |what| {
        for &shape in VEC_SHAPES {
            // x from row 2 (a multiple of 4 elements): vector x and weight loads.
            check_linear(gpu, shape, (2, 0, 1), what);
            // x from an odd element, then from one 2 past a multiple of 4: x scalar, the
            // weight still vectors.
            check_linear(gpu, shape, (1, 1, 1), what);
            check_linear(gpu, shape, (0, 2, 3), what);
        }
        // k = 66: neither x nor a [n, k] weight vectorized (a transposed one, n = 68, is);
        // k odd with x from row 3, an odd offset.
        for &shape in &[(7, 66, 68), (5, 33, 68)] {
            check_linear(gpu, shape, (3, 0, 2), what);
        }
    });
}

/// Odd M and K, K off the 16-wide tile, C past one 64-wide block.
const MLP_SHAPES: &[(usize, usize, usize)] = &[(1, 7, 9), (17, 33, 70), (66, 64, 130)];

/// `gated_mlp` on `gpu` against the CPU, with its energies, on `(m, d, c)` for every
/// dtype, activation and kept form; x read from row `x_at` of its tensor shifted `x_shift`
/// elements further, and h written from row `h_at` of one whose other rows must keep
/// their values.
fn check_gated_mlp(
    gpu: &Device,
    shapes: &[(usize, usize, usize)],
    (x_at, x_shift, h_at): (usize, usize, usize),
    what: &str,
) {
    let cpu = Device::cpu(Some(1));
    for &(m, d, c) in shapes {
        // x flat, one element a row, so its region may start anywhere.
        let x_len = (x_at + m + 1) * d + x_shift;
        let x_from = x_at * d + x_shift;
        let x = Tensor::from_f32(vec![x_len, 1], &values(x_len, 11)).unwrap();
        let (gv, uv) = (values(c * d, 12), values(c * d, 13));
        for dtype in [DType::F32, DType::BF16, DType::F16] {
            let make = |dev: &Device| {
                prepared(
                    GateUp::new(
                        Weight::linear("gate", stored(vec![c, d], &gv, dtype)).unwrap(),
                        Weight::linear("up", stored(vec![c, d], &uv, dtype)).unwrap(),
                    )
                    .unwrap(),
                    dev,
                )
            };
            let (wc, wg) = (make(&cpu), make(gpu));
            let kept_list: Vec<u32> = (0..c as u32).filter(|i| i % 4 != 2).collect();
            for act in [GateActivation::Silu, GateActivation::GeluTanh] {
                for kept in [None, Some(kept_list.clone())] {
                    let cols = kept.as_ref().map_or(c, Vec::len);
                    let h_rows = h_at + m + 1;
                    let h0 =
                        Tensor::from_f32(vec![h_rows, cols], &values(h_rows * cols, 14)).unwrap();
                    let run = |dev: &Device, w: &GateUp| {
                        let idx = kept.as_ref().map(|k| Indices::new(dev, k));
                        let xd = x.to_device(dev).unwrap();
                        let mut h = h0.to_device(dev).unwrap();
                        // Energies accumulate into host memory the engine owns.
                        let mut energy = vec![0.5f32; cols];
                        ops::gated_mlp(
                            dev,
                            xd.rows(x_from..x_from + m * d)
                                .unwrap()
                                .reshape(m, d)
                                .unwrap(),
                            w,
                            act,
                            idx.as_ref(),
                            h.rows_mut(h_at..h_at + m).unwrap(),
                            Some(crate::ViewMut::host(&mut energy, cols).unwrap()),
                        )
                        .unwrap();
                        (h.to_f32_vec().unwrap(), energy)
                    };
                    let (hc, ec) = run(&cpu, &wc);
                    let (hg, eg) = run(gpu, &wg);
                    let what = format!(
                        "{what}m{m} d{d} c{c} x at {x_from} {dtype} {act:?} kept={}",
                        kept.is_some()
                    );
                    assert_close(&hg, &hc, 1e-5, &format!("{what}: h"));
                    assert_close(&eg, &ec, 1e-4, &format!("{what}: energy"));
                }
            }
        }
    }
}

#[test]
fn gated_mlp_and_its_energies_match_the_cpu() {
    let Some(gpu) = gpu() else { return };
    check_gated_mlp(gpu, MLP_SHAPES, (0, 0, 0), "");
}

#[test]
fn gated_mlp_matches_the_cpu_on_the_subgroup_and_the_shared_memory_path() {
    let Some(gpu) = gpu() else { return };
    on_every_path(gpu, "gated-MLP", |what| {
        check_gated_mlp(gpu, MLP_SHAPES, (2, 0, 3), what)
    });
}

#[test]
fn gated_mlp_with_and_without_vector_loads_matches_the_cpu_on_every_path() {
    let Some(gpu) = gpu() else { return };
    on_every_path(gpu, "gated-MLP", |what| {
        // d a multiple of 4: vector x (from row 2) and weight loads; then x from an odd
        // element (x scalar, weights vectors).
        check_gated_mlp(gpu, VEC_SHAPES, (2, 0, 1), what);
        check_gated_mlp(gpu, VEC_SHAPES, (1, 1, 1), what);
        // d = 66: no vectors.
        check_gated_mlp(gpu, &[(7, 66, 68)], (3, 0, 2), what);
    });
}

#[test]
fn channel_energy_adds_to_a_device_tensor_and_to_rows_of_one() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let (rows, cols) = (37, 65);
    let x = Tensor::from_f32(vec![rows, cols], &values(rows * cols, 21)).unwrap();
    let run = |dev: &Device| {
        let xd = x.to_device(dev).unwrap();
        let mut e = Tensor::from_f32(vec![3, cols], &values(3 * cols, 22))
            .unwrap()
            .to_device(dev)
            .unwrap();
        // Rows 5.. of x into row 1 of e: offsets on both sides.
        ops::channel_energy(dev, xd.rows(5..rows).unwrap(), e.rows_mut(1..2).unwrap()).unwrap();
        e.to_f32_vec().unwrap()
    };
    assert_close(&run(gpu), &run(&cpu), 1e-5, "energy");
}

#[test]
fn a_gpu_tensor_resizes_clones_narrows_and_comes_back() {
    let Some(gpu) = gpu() else { return };
    let v = values(40, 31);
    let mut t = Tensor::from_f32(vec![4, 10], &v)
        .unwrap()
        .to_device(gpu)
        .unwrap();
    assert!(t.is_on_gpu() && t.is_writable());
    assert_eq!(t.to_f32_vec().unwrap(), v);
    // Down and up within the buffer: kept elements keep their values, new ones are zero.
    t.resize(gpu, &[2, 10]).unwrap();
    t.resize(gpu, &[3, 10]).unwrap();
    let mut want = v[..20].to_vec();
    want.extend([0.0; 10]);
    assert_eq!(t.to_f32_vec().unwrap(), want);
    // Past the buffer: a new one, with the old elements copied.
    t.resize(gpu, &[5, 10]).unwrap();
    want.extend([0.0; 20]);
    assert_eq!(t.to_f32_vec().unwrap(), want);
    // A clone is a copy: clearing one (down to nothing and up again) leaves the other.
    let c = t.clone();
    t.resize(gpu, &[0]).unwrap();
    t.resize(gpu, &[5, 10]).unwrap();
    assert_eq!(t.to_f32_vec().unwrap(), vec![0.0; 50]);
    assert_eq!(c.to_f32_vec().unwrap(), want);
    let rows = c.narrow_rows(1..3).unwrap();
    assert_eq!(rows.to_f32_vec().unwrap(), want[10..30]);
    assert_eq!(rows.to_host().unwrap().shape(), &[2, 10]);
    assert!(!rows.to_device(&Device::cpu(Some(1))).unwrap().is_on_gpu());
}

#[test]
fn ops_refuse_what_is_not_on_their_device_by_name() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let w_cpu = prepared(
        Weight::linear(
            "layers.0.q_proj.weight",
            Tensor::from_f32(vec![3, 2], &[0.0; 6]).unwrap(),
        )
        .unwrap(),
        &cpu,
    );
    let x = Tensor::from_f32(vec![1, 2], &[1.0, 2.0])
        .unwrap()
        .to_device(gpu)
        .unwrap();
    let mut y = Tensor::zeros(gpu, &[1, 3]).unwrap();
    // A weight prepared for the CPU only.
    let e = ops::linear(gpu, x.view(), &w_cpu, None, None, y.view_mut()).unwrap_err();
    assert!(matches!(e, KernelError::NotPrepared { .. }), "{e}");
    assert!(e.to_string().contains("layers.0.q_proj.weight"), "{e}");
    // A GPU tensor given to a CPU op.
    let mut yc = Tensor::zeros(&cpu, &[1, 3]).unwrap();
    let e = ops::linear(&cpu, x.view(), &w_cpu, None, None, yc.view_mut()).unwrap_err();
    assert!(e.to_string().contains("GPU memory"), "{e}");
    // A kept list built for the CPU, used on the GPU.
    let w_gpu = prepared(
        Weight::linear("w", Tensor::from_f32(vec![3, 2], &[0.0; 6]).unwrap()).unwrap(),
        gpu,
    );
    let kept = Indices::new(&cpu, &[0, 2]);
    let mut y2 = Tensor::zeros(gpu, &[1, 2]).unwrap();
    let e = ops::linear(gpu, x.view(), &w_gpu, None, Some(&kept), y2.view_mut()).unwrap_err();
    assert!(e.to_string().contains("kept"), "{e}");
    // An index out of range is checked before anything runs.
    let kept = Indices::new(gpu, &[0, 3]);
    let e = ops::linear(gpu, x.view(), &w_gpu, None, Some(&kept), y2.view_mut()).unwrap_err();
    assert!(
        matches!(e, KernelError::IndexOutOfRange { index: 3, .. }),
        "{e}"
    );
    // A bias that is not a values parameter (it would stay bf16 on the GPU).
    let not_values = prepared(
        Weight::linear(
            "layers.0.q_proj.bias",
            Tensor::from_f32(vec![1, 3], &[0.0; 3]).unwrap(),
        )
        .unwrap(),
        gpu,
    );
    let e = ops::linear(gpu, x.view(), &w_gpu, Some(&not_values), None, y.view_mut()).unwrap_err();
    assert!(
        e.to_string().contains("layers.0.q_proj.bias") && e.to_string().contains("values"),
        "{e}"
    );
    // A wrong output shape.
    let mut bad = Tensor::zeros(gpu, &[1, 4]).unwrap();
    let e = ops::linear(gpu, x.view(), &w_gpu, None, None, bad.view_mut()).unwrap_err();
    assert!(matches!(e, KernelError::Length { operand: "y", .. }), "{e}");
    gpu.synchronize().unwrap();
}

#[test]
fn an_adapter_name_that_matches_nothing_lists_what_was_found() {
    let e = Device::wgpu(&AdapterRequest {
        name_contains: Some("no such adapter 1234".into()),
        ..Default::default()
    })
    .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("no such adapter 1234") && msg.contains("wgpu found"),
        "{msg}"
    );
}

#[test]
fn a_cloned_kept_list_is_a_copy_on_the_gpu_too() {
    let Some(gpu) = gpu() else { return };
    let (m, k, n) = (3, 5, 6);
    let w = prepared(
        Weight::linear(
            "w",
            Tensor::from_f32(vec![n, k], &values(n * k, 41)).unwrap(),
        )
        .unwrap(),
        gpu,
    );
    let x = Tensor::from_f32(vec![m, k], &values(m * k, 42))
        .unwrap()
        .to_device(gpu)
        .unwrap();
    let run = |kept: &Indices| {
        let mut y = Tensor::zeros(gpu, &[m, kept.len()]).unwrap();
        ops::linear(gpu, x.view(), &w, None, Some(kept), y.view_mut()).unwrap();
        y.to_f32_vec().unwrap()
    };
    let original = Indices::new(gpu, &[5, 0, 2]);
    let want = run(&original);
    // Setting a clone (as a pattern double buffer does) must not change the original's
    // device copy.
    let mut copy = original.clone();
    copy.set(gpu, &[1, 3, 4]);
    assert_eq!(run(&original), want);
    assert_ne!(run(&copy), want);
}
