//! The elementwise, row-moving, sampler and token-cosine kernels against the CPU device on
//! awkward shapes, through sub-row views (element offsets on both sides), and their errors.
//!
//! Tolerances: `1e-6·(1 + |cpu|)` for arithmetic (one or a few f32 roundings per element;
//! a GPU compiler may fuse a multiply and an add, which moves a result by an ulp or so);
//! exact equality for pure moves (copies, gathers, fills), which must not change a bit.

use super::{assert_close, gpu, prepared, stored, values};
use crate::cpu::activation::tests::erfc_f64;
use crate::ops::{self, Activation, DdimCoefficients};
use crate::{DType, Device, KernelError, Tensor, View, ViewMut, Weight};

/// Rows × columns the tests walk: 1, 7, 63, 65 and 257 on both axes, not every pair.
const SHAPES: &[(usize, usize)] = &[
    (1, 1),
    (1, 257),
    (7, 63),
    (65, 7),
    (63, 65),
    (257, 1),
    (257, 65),
];

fn cpu() -> Device {
    Device::cpu(Some(1))
}

/// A `rows × cols` tensor of `values` on `dev`, times `amp`.
fn tensor(dev: &Device, rows: usize, cols: usize, seed: u64, amp: f32) -> Tensor {
    let v: Vec<f32> = values(rows * cols, seed).iter().map(|x| x * amp).collect();
    Tensor::from_f32(vec![rows, cols], &v)
        .unwrap()
        .to_device(dev)
        .unwrap()
}

fn vals(name: &str, v: &[f32], dev: &Device) -> Weight {
    prepared(
        Weight::values(name, Tensor::from_f32(vec![v.len()], v).unwrap()).unwrap(),
        dev,
    )
}

/// Runs `f` on the GPU and on the CPU and returns both results (GPU first), or `None`
/// where there is no GPU.
fn both<R>(f: impl Fn(&Device) -> R) -> Option<(R, R)> {
    let g = gpu()?;
    Some((f(g), f(&cpu())))
}

#[test]
fn activations_match_the_cpu() {
    // A dense grid over [−12, 12] (both GELU tails, SiLU's saturation) plus awkward
    // values, and the shapes through a view of rows 1.. of a taller tensor.
    let mut grid: Vec<f32> = (0..24_001).map(|i| -12.0 + i as f32 * 1e-3).collect();
    grid.extend([
        0.0, -0.0, 1e-30, -1e-30, 1e-7, -1e-7, 30.0, 80.0, -20.0, -100.0,
    ]);
    for act in [
        Activation::Relu,
        Activation::Silu,
        Activation::GeluErf,
        Activation::GeluTanh,
    ] {
        let Some((g, c)) = both(|d| {
            let mut t = Tensor::from_f32(vec![1, grid.len()], &grid)
                .unwrap()
                .to_device(d)
                .unwrap();
            ops::activate(d, act, t.view_mut()).unwrap();
            t.to_f32_vec().unwrap()
        }) else {
            return;
        };
        // Both backends evaluate the same formulas (the CPU's exp and erfc polynomials,
        // re-stated in WGSL): only the f32 rounding of a fused multiply-add or of the GPU's
        // division (up to 2.5 ulp in Vulkan) differs, well within 1e-6·(1 + |y|).
        assert_close(&g, &c, 1e-6, &format!("{act:?} on the grid"));
        if act == Activation::GeluErf {
            // And against erf in f64: the erfc form is good to ~1e-7 of 1 + |y| (the CPU
            // module's accuracy), so 1e-6 leaves room for the GPU's rounding only.
            let exact: Vec<f32> = grid
                .iter()
                .map(|&x| {
                    let x = x as f64;
                    let z = x / std::f64::consts::SQRT_2;
                    let y = if x >= 0.0 {
                        x * (1.0 - 0.5 * erfc_f64(z))
                    } else {
                        0.5 * x * erfc_f64(-z)
                    };
                    y as f32
                })
                .collect();
            assert_close(&g, &exact, 1e-6, "GELU-erf against f64");
        }
        for &(rows, cols) in SHAPES {
            let Some((g, c)) = both(|d| {
                let mut t = tensor(d, rows + 2, cols, 1, 6.0);
                ops::activate(d, act, t.rows_mut(1..rows + 1).unwrap()).unwrap();
                t.to_f32_vec().unwrap()
            }) else {
                return;
            };
            assert_close(&g, &c, 1e-6, &format!("{act:?} {rows}x{cols}"));
        }
    }
}

#[test]
fn residual_ops_match_the_cpu() {
    for &(rows, cols) in SHAPES {
        let what = |op: &str| format!("{op} {rows}x{cols}");
        let scale_v = values(cols, 7);
        let pos_v = values(rows * cols, 8);
        // x: rows 2.. of a tensor 3 rows taller; y: rows 1.. of another.
        let Some((g, c)) = both(|d| {
            let (s, pos) = (vals("s", &scale_v, d), vals("pos", &pos_v, d));
            let mut x = tensor(d, rows + 3, cols, 2, 1.0);
            let y = tensor(d, rows + 1, cols, 3, 1.0);
            let yv = || y.rows(1..rows + 1).unwrap();
            fn xv(x: &mut Tensor, rows: usize) -> ViewMut<'_> {
                x.rows_mut(2..rows + 2).unwrap()
            }
            let mut out = Vec::new();
            ops::add(d, xv(&mut x, rows), yv()).unwrap();
            out.push(x.to_f32_vec().unwrap());
            ops::add_scaled(d, xv(&mut x, rows), yv(), &s).unwrap();
            out.push(x.to_f32_vec().unwrap());
            ops::add_values(d, xv(&mut x, rows), &pos).unwrap();
            out.push(x.to_f32_vec().unwrap());
            ops::axpy(d, -0.37, yv(), xv(&mut x, rows)).unwrap();
            out.push(x.to_f32_vec().unwrap());
            ops::scale(d, xv(&mut x, rows), 1.0 / 3.0).unwrap();
            out.push(x.to_f32_vec().unwrap());
            out
        }) else {
            return;
        };
        for (i, op) in ["add", "add_scaled", "add_values", "axpy", "scale"]
            .iter()
            .enumerate()
        {
            assert_close(&g[i], &c[i], 1e-6, &what(op));
        }
        // Moves: exact.
        let Some((g, c)) = both(|d| {
            let learned = vals("tokens", &pos_v, d);
            let mut x = tensor(d, rows + 3, cols, 4, 1.0);
            let src = tensor(d, rows + 1, cols, 5, 1.0);
            let mut out = Vec::new();
            ops::copy(
                d,
                src.rows(1..rows + 1).unwrap(),
                x.rows_mut(2..rows + 2).unwrap(),
            )
            .unwrap();
            out.push(x.to_f32_vec().unwrap());
            ops::copy_values(d, &learned, x.rows_mut(1..rows + 1).unwrap()).unwrap();
            out.push(x.to_f32_vec().unwrap());
            ops::fill(d, x.rows_mut(3..rows + 3).unwrap(), -2.5).unwrap();
            out.push(x.to_f32_vec().unwrap());
            out
        }) else {
            return;
        };
        assert_eq!(g, c, "{}", what("copy, copy_values, fill"));
    }
}

#[test]
fn ops_read_and_write_host_memory_too() {
    // A host output is uploaded, updated and read back; a host input is uploaded.
    let Some(g) = gpu() else { return };
    let (rows, cols) = (7, 65);
    let y = values(rows * cols, 11);
    let run = |d: &Device| {
        let mut x = values(rows * cols, 12);
        ops::axpy(
            d,
            0.5,
            View::host(&y, cols).unwrap(),
            ViewMut::host(&mut x, cols).unwrap(),
        )
        .unwrap();
        ops::activate(d, Activation::Silu, ViewMut::host(&mut x, cols).unwrap()).unwrap();
        x
    };
    assert_close(&run(g), &run(&cpu()), 1e-6, "host axpy + silu");
}

#[test]
fn row_moves_match_the_cpu() {
    for &(rows, cols) in SHAPES {
        let n = rows + 4;
        // Repeats, reversed order, the first and the last row of the 4-row-taller source.
        let picked: Vec<usize> = (0..rows)
            .map(|i| (i * 5 + 3) % n)
            .chain([0, n - 1, n - 1])
            .collect();
        let Some((g, c)) = both(|d| {
            let src = tensor(d, n + 1, cols, 20, 1.0);
            let mut out = tensor(d, picked.len() + 2, cols, 21, 1.0);
            ops::select_rows(
                d,
                src.rows(1..n + 1).unwrap(),
                &picked,
                out.rows_mut(1..picked.len() + 1).unwrap(),
            )
            .unwrap();
            out.to_f32_vec().unwrap()
        }) else {
            return;
        };
        assert_eq!(g, c, "select_rows {rows}x{cols}");

        // Scatter into a taller destination at rows spread over it, reversed.
        let targets: Vec<usize> = (0..rows).rev().map(|i| i * 2 + 1).collect();
        let Some((g, c)) = both(|d| {
            let src = tensor(d, rows + 1, cols, 24, 1.0);
            let mut out = tensor(d, 2 * rows + 2, cols, 25, 1.0);
            ops::scatter_rows(
                d,
                src.rows(1..rows + 1).unwrap(),
                &targets,
                out.rows_mut(1..2 * rows + 2).unwrap(),
            )
            .unwrap();
            out.to_f32_vec().unwrap()
        }) else {
            return;
        };
        assert_eq!(g, c, "scatter_rows {rows}x{cols}");

        // Three parts of 1, `cols` and 2 columns, one of them host memory.
        let host_part = values(rows * 2, 22);
        let Some((g, c)) = both(|d| {
            let a = tensor(d, rows + 1, 1, 23, 1.0);
            let b = tensor(d, rows + 2, cols, 24, 1.0);
            let width = 1 + cols + 2;
            let mut out = tensor(d, rows + 1, width, 25, 1.0);
            let parts = [
                a.rows(1..rows + 1).unwrap(),
                b.rows(2..rows + 2).unwrap(),
                View::host(&host_part, 2).unwrap(),
            ];
            ops::concat_cols(d, &parts, out.rows_mut(1..rows + 1).unwrap()).unwrap();
            out.to_f32_vec().unwrap()
        }) else {
            return;
        };
        assert_eq!(g, c, "concat_cols {rows}x{cols}");
    }
}

#[test]
fn embedding_gathers_rows_of_every_table_dtype() {
    for &(vocab, cols) in &[(1usize, 1usize), (7, 63), (65, 7), (257, 65), (63, 257)] {
        let table_v = values(vocab * cols, 30);
        let ids: Vec<i64> = (0..9).map(|i| (i * 37 % vocab) as i64).collect();
        for dtype in [DType::F32, DType::BF16, DType::F16] {
            for scale in [None, Some(8.0f32.sqrt())] {
                let Some((g, c)) = both(|d| {
                    let table = prepared(
                        Weight::table("embed", stored(vec![vocab, cols], &table_v, dtype)).unwrap(),
                        d,
                    );
                    let mut out = tensor(d, ids.len() + 3, cols, 31, 1.0);
                    ops::embedding(
                        d,
                        &table,
                        &ids,
                        scale,
                        out.rows_mut(2..ids.len() + 2).unwrap(),
                    )
                    .unwrap();
                    out.to_f32_vec().unwrap()
                }) else {
                    return;
                };
                // A conversion (exact) and at most one product, rounded once on both.
                assert_eq!(g, c, "embedding {vocab}x{cols} {dtype} scale={scale:?}");
            }
        }
    }
}

#[test]
fn sampler_updates_match_the_cpu() {
    let coefficients = DdimCoefficients {
        sqrt_recip_alpha_bar: 1.7,
        sqrt_recipm1_alpha_bar: 1.3,
        sqrt_alpha_bar_prev: 0.8,
        sqrt_one_minus_alpha_bar_prev: 0.6,
    };
    for &(rows, cols) in SHAPES {
        let Some((g, c)) = both(|d| {
            let mut x = tensor(d, rows + 2, cols, 40, 2.0);
            let eps = tensor(d, rows + 1, cols, 41, 1.0);
            ops::ddim_step(
                d,
                coefficients,
                eps.rows(1..rows + 1).unwrap(),
                x.rows_mut(1..rows + 1).unwrap(),
            )
            .unwrap();
            let cond = tensor(d, rows + 3, cols, 42, 1.0);
            let mut out = tensor(d, rows + 1, cols, 43, 1.0);
            ops::cfg_combine(
                d,
                1.5,
                cond.rows(3..rows + 3).unwrap(),
                x.rows(1..rows + 1).unwrap(),
                out.rows_mut(0..rows).unwrap(),
            )
            .unwrap();
            (x.to_f32_vec().unwrap(), out.to_f32_vec().unwrap())
        }) else {
            return;
        };
        assert_close(&g.0, &c.0, 1e-6, &format!("ddim_step {rows}x{cols}"));
        assert_close(&g.1, &c.1, 1e-6, &format!("cfg_combine {rows}x{cols}"));
    }
}

#[test]
fn token_cosine_matches_the_cpu_and_defines_zero_rows() {
    // The last shape has more tokens (one workgroup each) than a grid dimension holds.
    for &(n, dim) in &[
        (1usize, 1usize),
        (7, 24),
        (65, 63),
        (257, 257),
        (63, 2176),
        (65_600, 2),
    ] {
        let av = values(n * dim, n as u64);
        let mut bv = values(n * dim, 1000 + n as u64);
        // Some tokens nearly parallel to a's, one exactly opposite.
        for t in (0..n).step_by(3) {
            for c in 0..dim {
                bv[t * dim + c] = av[t * dim + c] * 1.5 + 1e-3 * bv[t * dim + c];
            }
        }
        if n > 1 {
            for c in 0..dim {
                bv[dim + c] = -2.0 * av[dim + c];
            }
        }
        let Some((g, c)) = both(|d| {
            // a: rows 1.. of a taller tensor; b: a whole one.
            let mut padded = vec![0.5f32; dim];
            padded.extend(&av);
            let a = Tensor::from_f32(vec![n + 1, dim], &padded)
                .unwrap()
                .to_device(d)
                .unwrap();
            let b = Tensor::from_f32(vec![n, dim], &bv)
                .unwrap()
                .to_device(d)
                .unwrap();
            let mut scratch = Tensor::default();
            let mean =
                ops::token_cosine(d, a.rows(1..n + 1).unwrap(), b.view(), &mut scratch).unwrap();
            (mean, scratch.to_f32_vec().unwrap())
        }) else {
            return;
        };
        // Three f32 sums of `dim` terms in a different order on each side (the CPU: 16
        // lanes folded in f64; the GPU: 256 strided partial sums folded pairwise in f32),
        // then a quotient: a few ulp of the sums, 2e-6 absolute for dim ≤ 2176 as in the
        // CPU kernel's own f64 comparison.
        assert_close(&g.1, &c.1, 2e-6, &format!("token_cosine {n}x{dim}"));
        assert!(
            (g.0 - c.0).abs() <= 2e-6,
            "token_cosine mean {n}x{dim}: gpu {} cpu {}",
            g.0,
            c.0
        );
    }
    // Zero rows: both zero → 1, one zero → 0; exactly opposite → −1.
    let Some((g, c)) = both(|d| {
        let a = Tensor::from_f32(vec![4, 2], &[0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 3.0, 4.0])
            .unwrap()
            .to_device(d)
            .unwrap();
        let b = Tensor::from_f32(vec![4, 2], &[0.0, 0.0, 0.0, 0.0, 5.0, 1.0, -3.0, -4.0])
            .unwrap()
            .to_device(d)
            .unwrap();
        let mut scratch = Tensor::default();
        let mean = ops::token_cosine(d, a.view(), b.view(), &mut scratch).unwrap();
        (mean, scratch.to_f32_vec().unwrap())
    }) else {
        return;
    };
    assert_eq!(g, (0.0, vec![1.0, 0.0, 0.0, -1.0]));
    assert_eq!(g, c);
}

#[test]
fn element_counts_past_one_grid_row_are_covered() {
    // More workgroups of 256 than one grid dimension holds (65 535): the 2-D grid must
    // reach the last element, and element offsets still apply.
    let Some(g) = gpu() else { return };
    let n = 65_535 * 256 + 777;
    let mut x = Tensor::zeros(g, &[n + 1, 1]).unwrap();
    ops::fill(g, x.rows_mut(1..n + 1).unwrap(), 2.0).unwrap();
    ops::scale(g, x.rows_mut(1..n + 1).unwrap(), 0.25).unwrap();
    let v = x.to_f32_vec().unwrap();
    assert_eq!(v[0], 0.0, "the row before the view");
    assert!(
        v[1..].iter().all(|&e| e == 0.5),
        "first wrong at {:?}",
        v[1..].iter().position(|&e| e != 0.5)
    );
}

/// The error of `f` on the GPU and on the CPU.
fn errors(f: impl Fn(&Device) -> Result<(), KernelError>) -> Option<(KernelError, KernelError)> {
    let (g, c) = both(|d| f(d).expect_err("a bad operand is an error"))?;
    Some((g, c))
}

/// `f` fails the same way on both devices.
fn same_error(what: &str, f: impl Fn(&Device) -> Result<(), KernelError>) {
    if let Some((g, c)) = errors(f) {
        assert_eq!(g, c, "{what}");
    }
}

#[test]
fn bad_operands_give_the_cpu_errors() {
    let t = |d: &Device, r: usize, c: usize| tensor(d, r, c, 50, 1.0);
    // A read-only (checkpoint) tensor where an output is needed.
    let read_only = || Tensor::from_bytes(vec![2, 3], DType::F32, vec![0; 24]).unwrap();
    same_error("activate read-only", |d| {
        ops::activate(d, Activation::Silu, read_only().view_mut())
    });
    same_error("fill read-only", |d| {
        ops::fill(d, read_only().view_mut(), 1.0)
    });
    same_error("scale read-only", |d| {
        ops::scale(d, read_only().view_mut(), 1.0)
    });
    same_error("add", |d| {
        ops::add(d, t(d, 2, 3).view_mut(), t(d, 1, 3).view())
    });
    same_error("axpy", |d| {
        ops::axpy(d, 1.0, t(d, 3, 3).view(), t(d, 2, 3).view_mut())
    });
    same_error("copy", |d| {
        ops::copy(d, t(d, 3, 3).view(), t(d, 2, 3).view_mut())
    });
    same_error("add_scaled scale length", |d| {
        let s = vals("s", &[1.0; 4], d);
        ops::add_scaled(d, t(d, 2, 3).view_mut(), t(d, 2, 3).view(), &s)
    });
    same_error("add_scaled y length", |d| {
        let s = vals("s", &[1.0; 3], d);
        ops::add_scaled(d, t(d, 2, 3).view_mut(), t(d, 1, 3).view(), &s)
    });
    same_error("add_scaled with a table", |d| {
        let s = prepared(
            Weight::table("emb", Tensor::from_f32(vec![1, 3], &[1.0; 3]).unwrap()).unwrap(),
            d,
        );
        ops::add_scaled(d, t(d, 2, 3).view_mut(), t(d, 2, 3).view(), &s)
    });
    same_error("add_values", |d| {
        ops::add_values(d, t(d, 2, 3).view_mut(), &vals("pos", &[1.0; 5], d))
    });
    same_error("copy_values", |d| {
        ops::copy_values(d, &vals("tok", &[1.0; 5], d), t(d, 2, 3).view_mut())
    });
    same_error("select_rows row outside", |d| {
        ops::select_rows(d, t(d, 4, 3).view(), &[1, 4], t(d, 2, 3).view_mut())
    });
    same_error("select_rows out length", |d| {
        ops::select_rows(d, t(d, 4, 3).view(), &[1], t(d, 2, 3).view_mut())
    });
    same_error("scatter_rows row outside", |d| {
        ops::scatter_rows(d, t(d, 2, 3).view(), &[1, 4], t(d, 4, 3).view_mut())
    });
    same_error("scatter_rows src length", |d| {
        ops::scatter_rows(d, t(d, 2, 3).view(), &[1], t(d, 4, 3).view_mut())
    });
    same_error("select_rows widths", |d| {
        ops::select_rows(d, t(d, 4, 3).view(), &[1], t(d, 1, 2).view_mut())
    });
    same_error("concat_cols rows", |d| {
        let (a, b) = (t(d, 2, 1), t(d, 3, 2));
        ops::concat_cols(d, &[a.view(), b.view()], t(d, 2, 3).view_mut())
    });
    same_error("concat_cols no columns", |d| {
        ops::concat_cols(d, &[], t(d, 2, 3).view_mut())
    });
    same_error("concat_cols width", |d| {
        let (a, b) = (t(d, 2, 1), t(d, 2, 1));
        ops::concat_cols(d, &[a.view(), b.view()], t(d, 2, 3).view_mut())
    });
    for ids in [&[0i64, 3][..], &[-1], &[i64::MAX]] {
        same_error("embedding id outside", |d| {
            let table = prepared(
                Weight::table("emb", Tensor::from_f32(vec![3, 2], &[1.0; 6]).unwrap()).unwrap(),
                d,
            );
            ops::embedding(d, &table, ids, None, t(d, ids.len(), 2).view_mut())
        });
    }
    same_error("embedding out length", |d| {
        let table = prepared(
            Weight::table("emb", Tensor::from_f32(vec![3, 2], &[1.0; 6]).unwrap()).unwrap(),
            d,
        );
        ops::embedding(d, &table, &[0, 1], None, t(d, 1, 2).view_mut())
    });
    same_error("embedding without columns", |d| {
        let table = prepared(
            Weight::table("emb", Tensor::from_f32(vec![3, 0], &[]).unwrap()).unwrap(),
            d,
        );
        ops::embedding(d, &table, &[0], None, t(d, 1, 2).view_mut())
    });
    let c = DdimCoefficients {
        sqrt_recip_alpha_bar: 1.0,
        sqrt_recipm1_alpha_bar: 1.0,
        sqrt_alpha_bar_prev: 1.0,
        sqrt_one_minus_alpha_bar_prev: 0.0,
    };
    same_error("ddim_step", |d| {
        ops::ddim_step(d, c, t(d, 1, 3).view(), t(d, 2, 3).view_mut())
    });
    same_error("cfg_combine cond", |d| {
        ops::cfg_combine(
            d,
            1.5,
            t(d, 1, 3).view(),
            t(d, 2, 3).view(),
            t(d, 2, 3).view_mut(),
        )
    });
    same_error("cfg_combine uncond", |d| {
        ops::cfg_combine(
            d,
            1.5,
            t(d, 2, 3).view(),
            t(d, 1, 3).view(),
            t(d, 2, 3).view_mut(),
        )
    });
    same_error("token_cosine no tokens", |d| {
        let a = t(d, 0, 3);
        ops::token_cosine(d, a.view(), a.view(), &mut Tensor::default()).map(|_| ())
    });
    same_error("token_cosine b", |d| {
        let (a, b) = (t(d, 2, 3), t(d, 2, 2));
        ops::token_cosine(d, a.view(), b.view(), &mut Tensor::default()).map(|_| ())
    });
    // A weight prepared only for the CPU, on the GPU: named, not a panic.
    if let Some(g) = gpu() {
        let s = vals("layer_scale", &[1.0; 3], &cpu());
        let e = ops::add_scaled(g, t(g, 2, 3).view_mut(), t(g, 2, 3).view(), &s).unwrap_err();
        assert!(
            matches!(&e, KernelError::NotPrepared { name, .. } if name == "layer_scale"),
            "{e}"
        );
        g.synchronize().unwrap();
    }
}
