//! Parity against the PyTorch reference (`tools/make_oft_fixture.py`: timm ViT blocks,
//! transformers' Llama with non-causal attention, the OFT MLPResNet head and projectors) on
//! tiny checkpoints in the exact OFT layout.
//!
//! Stated tolerances (max |Δ| over the tensor; `scale` = max(1, max |reference|)):
//!
//! | tensor | limit |
//! |---|---|
//! | `tokens.ids` | equal |
//! | `pixel_values` | 1e-5 |
//! | `vision.features`, `projector.out` | 2e-5 · scale |
//! | `llm.hidden_last`, `head.input` | 2e-5 · scale |
//! | `actions.normalized`, `actions` | 1e-4 |
//!
//! The reference runs in float32 for both fixtures (the bf16 fixture stores its
//! safetensors weights as bf16 and the reference computes in f32 on those same rounded
//! values), and this port keeps bf16 weights bf16 while computing in f32 — so both fixtures
//! differ from the reference only by summation order (≈1e-6 relative) and share one set of
//! limits, an order of magnitude above that, not more. (Upstream OFT runs pure bf16;
//! matching that rounding op by op is not attempted here.)

mod common;

use std::path::Path;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::model::Policy;
use ecovla_kernels::tensor::{DType, Tensor};
use ecovla_kernels::wgpu::testing::device_or_skip;
use ecovla_kernels::Device;

use common::*;

#[derive(Clone, Copy)]
struct Tol {
    pixels: f32,
    vision: f32,
    hidden: f32,
    actions_abs: Option<f32>,
    actions_rel: f32,
}

const FP32: Tol = Tol {
    pixels: 1e-5,
    vision: 2e-5,
    hidden: 2e-5,
    actions_abs: Some(1e-4),
    actions_rel: 0.0,
};

const BF16: Tol = FP32;

/// `[model] compute = "bf16"` on the bf16 checkpoint: X rounded to bf16 (2⁻⁹ relative) at
/// every GEMM of the towers, the projector, the LLM and the head; attention, norms and
/// activations in f32. Measured on AVX-512-BF16 (Zen 5) over the three observations:
/// vision 6.8e-3 · scale, projector 6.6e-3, LLM / head input 1.9e-2, actions 4.1e-2
/// (normalized) and 2.3e-2 absolute. The limits are about twice that; pairs of the wrong
/// depths or a missed rounding give errors of the order of the values.
const BF16_COMPUTE: Tol = Tol {
    pixels: 1e-5,
    vision: 1.5e-2,
    hidden: 4e-2,
    actions_abs: Some(8e-2),
    actions_rel: 0.0,
};

fn max_abs(a: &[f32]) -> f32 {
    a.iter().fold(0.0f32, |m, x| m.max(x.abs()))
}

fn max_err(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}

/// Rows `[first, end)` (as `rows` holds them) of a row-major buffer of `cols` columns.
fn rows_of(v: &[f32], cols: usize, rows: &Tensor) -> Vec<f32> {
    let r = rows.to_i64_vec().unwrap();
    v[r[0] as usize * cols..r[1] as usize * cols].to_vec()
}

/// Runs every observation of `fixture` on `device` and checks each tensor; returns the
/// report lines.
fn check_fixture(fixture: &str, tol: Tol, device: Device) -> Vec<String> {
    let dir = fixtures().join(fixture);
    if !dir.is_dir() {
        panic!("fixture {} is missing", dir.display());
    }
    let cfg = config(Some(&dir), "[pruning]\nmethod = \"none\"");
    let mut policy = ecovla_openvla_oft::build_oft_policy(&cfg, device).unwrap();
    let mut report = Vec::new();
    let mut failures = Vec::new();
    let obs_files = observations(&fixtures().join("obs"));
    assert!(!obs_files.is_empty(), "no obs*.json in tests/fixtures/obs");
    for obs_path in obs_files {
        let stem = obs_path.file_stem().unwrap().to_string_lossy().to_string();
        let obs = read_observation(&obs_path);
        let got: Vec<(String, Tensor)> = policy.inspect(&obs).unwrap();
        let expected_path = fixtures()
            .join("expected")
            .join(fixture)
            .join(format!("{stem}.safetensors"));
        let expected = Checkpoint::open(&expected_path).unwrap();
        let find = |name: &str| -> &Tensor {
            &got.iter()
                .find(|(n, _)| n == name)
                .unwrap_or_else(|| panic!("the port does not export `{name}`"))
                .1
        };
        for name in expected.names() {
            let want = expected.get(name).unwrap();
            let have = find(name);
            if name == "tokens.ids" {
                let (w, h) = (want.to_i64_vec().unwrap(), have.to_i64_vec().unwrap());
                report.push(format!(
                    "{fixture}/{stem} {name}: {} ids, equal = {}",
                    w.len(),
                    w == h
                ));
                if w != h {
                    failures.push(format!("{stem} {name}: expected {w:?}, got {h:?}"));
                }
                continue;
            }
            let (mut w, h) = (want.to_f32_vec().unwrap(), have.to_f32_vec().unwrap());
            if name == "llm.hidden_last" {
                // The port computes the last layer at the rows the head reads only.
                w = rows_of(&w, want.shape()[1], find("llm.hidden_last.rows"));
            }
            assert_eq!(
                w.len(),
                h.len(),
                "{stem} {name}: reference shape {:?}, port shape {:?}",
                want.shape(),
                have.shape()
            );
            let scale = max_abs(&w).max(1.0);
            let err = max_err(&w, &h);
            let limit = match name {
                "pixel_values" => tol.pixels,
                "vision.features" | "projector.out" => tol.vision * scale,
                "llm.hidden_last" | "head.input" => tol.hidden * scale,
                "actions.normalized" | "actions" => {
                    tol.actions_abs.unwrap_or(tol.actions_rel * scale)
                }
                _ => continue,
            };
            report.push(format!(
                "{fixture}/{stem} {name}: max|Δ| = {err:.3e} (max|ref| = {:.3}, limit {limit:.1e})",
                max_abs(&w)
            ));
            if err > limit || err.is_nan() {
                failures.push(format!("{stem} {name}: max|Δ| {err:.3e} > {limit:.1e}"));
            }
        }
        let _ = DType::F32;
    }
    for line in &report {
        eprintln!("{line}");
    }
    assert!(
        failures.is_empty(),
        "parity failures:\n{}",
        failures.join("\n")
    );
    report
}

#[test]
fn fp32_fixture_matches_the_pytorch_reference() {
    check_fixture("tiny-oft", FP32, cpu());
}

/// The same checkpoint and limits on a GPU: the reference, not the CPU port, is the bar.
#[test]
fn fp32_fixture_on_wgpu_matches_the_pytorch_reference() {
    let Some(gpu) = device_or_skip("the OFT fixture on wgpu") else {
        return;
    };
    check_fixture("tiny-oft", FP32, gpu);
}

#[test]
fn bf16_fixture_on_wgpu_matches_the_pytorch_reference() {
    let Some(gpu) = device_or_skip("the OFT bf16 fixture on wgpu") else {
        return;
    };
    check_fixture("tiny-oft-bf16", BF16, gpu);
}

#[test]
fn bf16_fixture_matches_the_pytorch_reference() {
    if !Path::new(&fixtures().join("tiny-oft-bf16")).is_dir() {
        panic!("fixture tiny-oft-bf16 is missing");
    }
    check_fixture("tiny-oft-bf16", BF16, cpu());
}

#[test]
fn bf16_compute_stays_near_the_pytorch_reference() {
    let what = "the OFT bf16 fixture with bf16 compute";
    let Some(cpu) = ecovla_kernels::cpu::testing::bf16_compute_or_skip(what, 2) else {
        return;
    };
    check_fixture("tiny-oft-bf16", BF16_COMPUTE, cpu);
}
