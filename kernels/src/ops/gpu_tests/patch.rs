//! The GPU patch embedding against the CPU device: grids with trailing pixels, one-pixel
//! patches, a full 224² image, D off the 64-wide block, weights in every dtype, biases as
//! f32 values and in their stored dtype, row ranges on both sides, and the CPU's errors.

use super::{assert_close, gpu, prepared, stored, values};
use crate::ops::{self, PatchGrid};
use crate::{DType, Device, KernelError, Tensor, Weight};

fn on(d: &Device, shape: &[usize], v: &[f32]) -> Tensor {
    Tensor::from_f32(shape.to_vec(), v)
        .unwrap()
        .to_device(d)
        .unwrap()
}

const fn grid(channels: usize, height: usize, width: usize, patch: usize) -> PatchGrid {
    PatchGrid {
        channels,
        height,
        width,
        patch,
    }
}

/// `Σ_t |W[d, t] · patch_n(t)| + |b[d]|` for every output of `[1 + num_patches + 1] × D`
/// (zero on the rows the op does not write).
fn magnitudes(g: &PatchGrid, img: &[f32], w: &[f32], b: &[f32], dim: usize) -> Vec<f32> {
    let (gh, gw) = g.grid();
    let (p, k) = (g.patch, g.patch_len());
    let mut mag = vec![0.0f32; (g.num_patches() + 2) * dim];
    for gy in 0..gh {
        for gx in 0..gw {
            let n = gy * gw + gx;
            for d in 0..dim {
                let mut m = b[d].abs() as f64;
                for t in 0..k {
                    let (c, ky, kx) = (t / (p * p), t / p % p, t % p);
                    let x = img[(c * g.height + gy * p + ky) * g.width + gx * p + kx];
                    m += (w[d * k + t] * x).abs() as f64;
                }
                mag[(1 + n) * dim + d] = m as f32;
            }
        }
    }
    mag
}

/// For a long reduction (K = C·p·p of hundreds) two f32 sums in different orders differ by
/// rounding relative to the sum of the terms' magnitudes, not to the (cancelling) result:
/// `|gpu − cpu| ≤ 1e-5·(1 + |cpu|) + 1e-6·Σ|terms|`. One wrong term is ~1e4× that.
fn close_to_magnitude(got: &[f32], want: &[f32], mag: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, ((g, w), m)) in got.iter().zip(want).zip(mag).enumerate() {
        assert!(
            (g - w).abs() <= 1e-5 * (1.0 + w.abs()) + 1e-6 * m,
            "{what}: element {i}: gpu {g}, cpu {w}, Σ|terms| {m}"
        );
    }
}

#[test]
fn patch_embed_matches_the_cpu_for_every_grid_dtype_and_bias() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    for &(g, dim) in &[
        (grid(3, 28, 28, 14), 7),
        // Trailing rows and columns that fill no patch are ignored.
        (grid(2, 30, 17, 7), 65),
        (grid(1, 5, 3, 1), 1),
        (grid(3, 9, 257, 4), 63),
        // SigLIP / DINOv2: 16 × 16 patches of 3 · 14 · 14 = 588, D past two blocks.
        (grid(3, 224, 224, 14), 130),
    ] {
        let (np, k) = (g.num_patches(), g.patch_len());
        // The image sits in rows 1.. of a larger tensor (rows of `width` pixels).
        let img_rows = g.channels * g.height;
        let img = values((img_rows + 1) * g.width, 1 + g.width as u64);
        let wv = values(dim * k, 2);
        let bv = values(dim, 3);
        let out0 = values((np + 2) * dim, 4);
        let mag = magnitudes(&g, &img[g.width..], &wv, &bv, dim);
        for wdt in [DType::F32, DType::BF16, DType::F16] {
            // None, f32 values, and a one-row table kept in bf16 on the GPU.
            for bias_form in 0..3 {
                let run = |d: &Device| {
                    let w = prepared(
                        Weight::linear("patch.weight", stored(vec![dim, k], &wv, wdt)).unwrap(),
                        d,
                    );
                    let b = prepared(
                        if bias_form == 2 {
                            Weight::table("patch.bias", stored(vec![1, dim], &bv, DType::BF16))
                        } else {
                            Weight::values("patch.bias", stored(vec![dim], &bv, DType::F32))
                        }
                        .unwrap(),
                        d,
                    );
                    let im = on(d, &[img_rows + 1, g.width], &img);
                    let mut out = on(d, &[np + 2, dim], &out0);
                    ops::patch_embed(
                        d,
                        im.rows(1..1 + img_rows).unwrap(),
                        &g,
                        &w,
                        (bias_form > 0).then_some(&b),
                        out.rows_mut(1..1 + np).unwrap(),
                    )
                    .unwrap();
                    out.to_f32_vec().unwrap()
                };
                let what = format!("patch_embed {g:?} D={dim} {wdt} bias={bias_form}");
                let (got, want) = (run(gpu), run(&cpu));
                if k <= 64 {
                    assert_close(&got, &want, 1e-5, &what);
                } else {
                    close_to_magnitude(&got, &want, &mag, &what);
                }
            }
        }
    }
}

#[test]
fn bad_operands_give_the_cpu_errors() {
    let Some(gpu) = gpu() else { return };
    let cpu = Device::cpu(Some(1));
    let g = grid(3, 4, 4, 2);
    let errors = |d: &Device| -> Vec<KernelError> {
        let img = on(d, &[48], &values(48, 1));
        let short_img = on(d, &[47], &values(47, 1));
        let w = prepared(
            Weight::linear("w", stored(vec![2, 12], &values(24, 2), DType::BF16)).unwrap(),
            d,
        );
        let bad_w = prepared(
            Weight::linear("w", stored(vec![3, 8], &values(24, 2), DType::F32)).unwrap(),
            d,
        );
        let b3 = prepared(
            Weight::values("b", stored(vec![3], &[0.0; 3], DType::F32)).unwrap(),
            d,
        );
        let mut out = Tensor::zeros(d, &[4, 2]).unwrap();
        let mut short_out = Tensor::zeros(d, &[7]).unwrap();
        vec![
            ops::patch_embed(d, short_img.view(), &g, &w, None, out.view_mut()).unwrap_err(),
            ops::patch_embed(d, img.view(), &g, &w, None, short_out.view_mut()).unwrap_err(),
            ops::patch_embed(d, img.view(), &g, &bad_w, None, out.view_mut()).unwrap_err(),
            ops::patch_embed(d, img.view(), &g, &w, Some(&b3), out.view_mut()).unwrap_err(),
            ops::patch_embed(
                d,
                img.view(),
                &PatchGrid { height: 1, ..g },
                &w,
                None,
                out.view_mut(),
            )
            .unwrap_err(),
            ops::patch_embed(
                d,
                img.view(),
                &PatchGrid { patch: 0, ..g },
                &w,
                None,
                out.view_mut(),
            )
            .unwrap_err(),
        ]
    };
    let (got, want) = (errors(gpu), errors(&cpu));
    assert_eq!(got, want);
    assert!(matches!(
        got[0],
        KernelError::Length {
            operand: "image",
            ..
        }
    ));
    assert!(matches!(got[2], KernelError::Shape { .. }));
    // A weight prepared for the CPU only is refused by name.
    let w_cpu = prepared(
        Weight::linear(
            "vision.patch.weight",
            stored(vec![2, 12], &[0.0; 24], DType::F32),
        )
        .unwrap(),
        &cpu,
    );
    let img = on(gpu, &[48], &values(48, 1));
    let mut out = Tensor::zeros(gpu, &[4, 2]).unwrap();
    let e = ops::patch_embed(gpu, img.view(), &g, &w_cpu, None, out.view_mut()).unwrap_err();
    assert!(
        matches!(e, KernelError::NotPrepared { .. }) && e.to_string().contains("vision.patch"),
        "{e}"
    );
    gpu.synchronize().unwrap();
}
