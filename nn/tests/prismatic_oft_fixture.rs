//! The Prismatic preprocessing and fused vision backbone against the PyTorch/timm reference
//! of the tiny OpenVLA-OFT fixture (`adapters/openvla-oft/tests/fixtures/README.md`, written
//! by `tools/make_oft_fixture.py`): only the vision part of the checkpoint is read.
//!
//! Tolerances: `pixel_values` max abs ≤ 1e-6 (the port is bit-exact; the README's bound);
//! `vision.features` and `projector.out` max abs ≤ 1e-5 × max |reference| per tensor (the
//! reference's own f32-vs-f64 round-off is ≈ 1.3e-6 relative on the features).

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;
use ecovla_core::model::prepare;
use ecovla_core::observation::RgbImage;
use ecovla_kernels::{Device, Packing, Tensor};
use ecovla_nn::preprocess::PrismaticImageTransform;
use ecovla_nn::{PrismaticVision, PrismaticVisionConfig, PrismaticWorkspace, VitConfig};
use serde_json::Value;

const REL_TOL: f64 = 1e-5;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../adapters/openvla-oft/tests/fixtures")
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// The towers as `config.json` describes them: `timm_model_ids`, overridden by the
/// fixture's `timm_model_args` extension; the projector maps to `text_config.hidden_size`.
fn vision_config(config: &Value) -> PrismaticVisionConfig {
    let ids = config["timm_model_ids"].as_array().unwrap();
    let tower = |i: usize| {
        let id = ids[i].as_str().unwrap();
        let args = config["timm_model_args"].get(id).unwrap_or(&Value::Null);
        VitConfig::from_timm_args(id, args).unwrap()
    };
    PrismaticVisionConfig {
        dino: tower(0),
        siglip: tower(1),
        llm_hidden: config["text_config"]["hidden_size"].as_u64().unwrap() as usize,
    }
}

fn load_rgb(path: &Path) -> RgbImage {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    RgbImage {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    }
}

fn max_abs_err(got: &[f32], want: &[f32]) -> (f64, f64) {
    assert_eq!(got.len(), want.len());
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((*g as f64 - *w as f64).abs()));
    let scale = want.iter().fold(0.0f64, |m, w| m.max(w.abs() as f64));
    (err, scale)
}

fn check_fixture(name: &str) {
    let dir = fixtures().join(name);
    let config = read_json(&dir.join("config.json"));
    let cfg = vision_config(&config);
    let transform = PrismaticImageTransform::from_preprocessor_config(&read_json(
        &dir.join("preprocessor_config.json"),
    ))
    .unwrap();
    let ckpt = Checkpoint::open(&dir).unwrap();
    let mut model = PrismaticVision::load(&ckpt, cfg).unwrap();
    let dev = Device::cpu(None);
    prepare(&mut model, &dev, Packing::InPlace).unwrap();
    // Preprocessing does not depend on the weights: pixel_values live in the f32 fixture.
    let pixel_golden = fixtures().join("expected/tiny-oft");
    // One workspace for every observation, as a policy keeps it across steps.
    let mut ws = PrismaticWorkspace::default();

    for obs in ["obs0", "obs1", "obs2"] {
        let obs_dir = fixtures().join("obs");
        let spec = read_json(&obs_dir.join(format!("{obs}.json")));
        let images: Vec<RgbImage> = spec["images"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| load_rgb(&obs_dir.join(p.as_str().unwrap())))
            .collect();
        let mut pixels = Vec::new();
        transform.apply_all(&images, &mut pixels);
        let want_px = Checkpoint::open(pixel_golden.join(format!("{obs}.safetensors"))).unwrap();
        let (err, _) = max_abs_err(
            &pixels,
            &want_px.get("pixel_values").unwrap().to_f32_vec().unwrap(),
        );
        assert!(
            err <= 1e-6,
            "{name}/{obs} pixel_values: max abs error {err:e}"
        );

        let expected_file = fixtures()
            .join("expected")
            .join(name)
            .join(format!("{obs}.safetensors"));
        let expected = Checkpoint::open(expected_file).unwrap();
        let (mut features, mut projected) = (Tensor::default(), Tensor::default());
        let size = cfg.dino.img_size;
        let pixel_values = Tensor::from_f32(vec![6 * images.len(), size, size], &pixels).unwrap();
        model
            .forward(
                &dev,
                &pixel_values,
                images.len(),
                &mut ws,
                &mut features,
                &mut projected,
            )
            .unwrap();
        let (features, projected) = (
            features.to_f32_vec().unwrap(),
            projected.to_f32_vec().unwrap(),
        );
        for (tensor, got) in [
            ("vision.features", &features),
            ("projector.out", &projected),
        ] {
            let want = expected.get(tensor).unwrap().to_f32_vec().unwrap();
            let (err, scale) = max_abs_err(got, &want);
            eprintln!("{name}/{obs} {tensor}: max abs error {err:.2e}, max |ref| {scale:.3}");
            assert!(
                err <= REL_TOL * scale,
                "{name}/{obs} {tensor}: max abs error {err:.3e} > {REL_TOL:e} × max |ref| {scale:.3}"
            );
        }
    }
}

#[test]
fn f32_fixture_vision_matches_timm() {
    check_fixture("tiny-oft");
}

#[test]
fn bf16_fixture_vision_matches_timm() {
    check_fixture("tiny-oft-bf16");
}
