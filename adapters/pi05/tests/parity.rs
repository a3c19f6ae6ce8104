//! Parity with LeRobot's π0.5 (`tools/make_pi05_fixture.py`): the tiny checkpoint in the real
//! LeRobot layout, two observations (one with a masked camera and a truncated prompt) and the
//! initial noise; every named intermediate of `Policy::inspect` against the reference.
//!
//! Tolerances (fp32 on both sides; the reference runs PyTorch's eager kernels on one
//! thread, we run our own GEMMs and attention, so the sums differ in order): token ids
//! exact; vision features, projector output and prefix K/V 1e-5 relative to the tensor's
//! max magnitude (or absolute below 1); the first velocity and the actions 1e-5 absolute —
//! ten times tighter than the 1e-4 target for actions, and about five times what
//! was measured (≤ 3e-6 on K/V, ≤ 8e-7 on velocity and actions, AVX2 and AVX-512).

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;
use ecovla_core::config::Config;
use ecovla_episode::read_observation;
use ecovla_kernels::tensor::Tensor;
use ecovla_kernels::Device;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn config() -> Config {
    let text = format!(
        "[model]\nadapter = \"pi05\"\npath = \"{}\"\n",
        fixtures().join("tiny-pi05").display()
    );
    Config::parse(&text, Path::new("parity.toml")).unwrap()
}

fn max_abs(t: &[f32]) -> f32 {
    t.iter().fold(0.0f32, |m, x| m.max(x.abs()))
}

fn max_err(got: &[f32], want: &[f32]) -> f32 {
    got.iter()
        .zip(want)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()))
}

fn check(name: &str, got: &Tensor, want: &Tensor, tol: f32, relative: bool) -> f32 {
    let (g, w) = (got.to_f32_vec().unwrap(), want.to_f32_vec().unwrap());
    assert_eq!(
        got.shape(),
        want.shape(),
        "{name}: shape {:?} vs reference {:?}",
        got.shape(),
        want.shape()
    );
    let err = max_err(&g, &w);
    let scale = if relative { max_abs(&w).max(1.0) } else { 1.0 };
    assert!(
        err <= tol * scale,
        "{name}: max abs error {err:e} > {:e} (reference max |x| {})",
        tol * scale,
        max_abs(&w)
    );
    err
}

#[test]
fn inspect_matches_lerobot_on_the_tiny_checkpoint() {
    inspect_matches_lerobot_on(Device::cpu(Some(2)), 1.0);
}

/// `[model] compute = "bf16"`: X rounded to bf16 at every GEMM (SigLIP, the projector,
/// Gemma and the expert); attention, norms and activations in f32. The limits are the f32
/// ones times BF16_COMPUTE_FACTOR, about twice the largest difference measured on
/// AVX-512-BF16 (Zen 5).
#[test]
fn bf16_compute_stays_near_lerobot() {
    let what = "the π0.5 fixture with bf16 compute";
    let Some(cpu) = ecovla_kernels::cpu::testing::bf16_compute_or_skip(what, 2) else {
        return;
    };
    inspect_matches_lerobot_on(cpu, BF16_COMPUTE_FACTOR);
}

/// Measured (max |Δ|): vision 1.4e-3, projector 1.6e-3, prefix K/V 1.3e-2 (layer 0) and
/// 2.5e-2 (layer 2), the first velocity 1.8e-2, actions 7.2e-3 (normalized) and 3.4e-3:
/// at most 2.5e3 times the f32 limits.
const BF16_COMPUTE_FACTOR: f32 = 5e3;

/// The same checkpoint and limits on a GPU: the reference, not the CPU port, is the bar.
#[test]
fn inspect_on_wgpu_matches_lerobot_on_the_tiny_checkpoint() {
    let Some(gpu) = ecovla_kernels::wgpu::testing::device_or_skip("the π0.5 fixture on wgpu")
    else {
        return;
    };
    inspect_matches_lerobot_on(gpu, 1.0);
}

/// Every intermediate within its f32 limit times `factor`.
fn inspect_matches_lerobot_on(device: Device, factor: f32) {
    let mut policy = ecovla_pi05::build_policy(&config(), device).unwrap();
    for n in 0..2 {
        let obs = read_observation(&fixtures().join(format!("obs/obs{n}.json"))).unwrap();
        let noise = Checkpoint::open(fixtures().join(format!("obs/noise{n}.safetensors")))
            .unwrap()
            .get("noise")
            .unwrap()
            .clone();
        let want =
            Checkpoint::open(fixtures().join(format!("expected/obs{n}.safetensors"))).unwrap();
        policy.set_initial_noise(&noise).unwrap();
        let got: std::collections::HashMap<String, Tensor> =
            policy.inspect(&obs).unwrap().into_iter().collect();
        let get = |name: &str| {
            got.get(name)
                .unwrap_or_else(|| panic!("obs{n}: no `{name}` in the dump"))
        };

        // The valid prompt tokens, exactly.
        let mask = want.get("tokens.mask").unwrap().to_i64_vec().unwrap();
        let ids = want.get("tokens.ids").unwrap().to_i64_vec().unwrap();
        let valid: Vec<i64> = ids
            .iter()
            .zip(&mask)
            .filter(|(_, m)| **m != 0)
            .map(|(i, _)| *i)
            .collect();
        assert_eq!(
            get("tokens.ids").to_i64_vec().unwrap(),
            valid,
            "obs{n}: tokens"
        );

        let mut report = Vec::new();
        for (name, tol, relative) in [
            ("vision.features", 1e-5, true),
            ("projector.out", 1e-5, true),
            ("prefix.kv.layer0.k", 1e-5, true),
            ("prefix.kv.layer0.v", 1e-5, true),
            ("prefix.kv.layer2.k", 1e-5, true),
            ("prefix.kv.layer2.v", 1e-5, true),
            ("expert.velocity.step0", 1e-5, false),
            ("actions.normalized", 1e-5, false),
            ("actions", 1e-5, false),
        ] {
            let err = check(
                &format!("obs{n} {name}"),
                get(name),
                want.get(name).unwrap(),
                tol * factor,
                relative,
            );
            report.push(format!("{name} {err:.2e}"));
        }
        println!("obs{n}: {}", report.join(", "));
    }
}

#[test]
fn the_noise_must_fit_the_chunk() {
    let cpu = Device::cpu(Some(1));
    let mut policy = ecovla_pi05::build_policy(&config(), cpu).unwrap();
    let wrong = Tensor::from_f32(vec![1, 10, 32], &[0.0; 320]).unwrap();
    let e = policy.set_initial_noise(&wrong).unwrap_err().to_string();
    assert!(e.contains("[50, 32]") && e.contains("[1, 10, 32]"), "{e}");
    let ints = Tensor::from_i64(vec![50, 32], &[0; 1600]).unwrap();
    let e = policy.set_initial_noise(&ints).unwrap_err().to_string();
    assert!(e.contains("float"), "{e}");
}

/// The fixture with every float tensor of `model.safetensors` rounded to bf16, stored as
/// `bf16` (`as_bf16`) or as the same values in f32; the other files copied.
fn rounded_fixture(dir: &Path, as_bf16: bool) {
    let src = fixtures().join("tiny-pi05");
    std::fs::create_dir_all(dir).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let p = entry.unwrap().path();
        if p.file_name().unwrap() != "model.safetensors" {
            std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
        }
    }
    let ckpt = Checkpoint::open(src.join("model.safetensors")).unwrap();
    let tensors: Vec<(String, Tensor)> = ckpt
        .names()
        .map(|n| {
            let t = ckpt.get(n).unwrap();
            let rounded: Vec<half::bf16> = t
                .to_f32_vec()
                .unwrap()
                .into_iter()
                .map(half::bf16::from_f32)
                .collect();
            let shape = t.shape().to_vec();
            let out = if as_bf16 {
                Tensor::from_bf16(shape, &rounded)
            } else {
                let f: Vec<f32> = rounded.iter().map(|v| v.to_f32()).collect();
                Tensor::from_f32(shape, &f)
            };
            (n.to_string(), out.unwrap())
        })
        .collect();
    ecovla_checkpoint::write_safetensors(
        &dir.join("model.safetensors"),
        &tensors,
        Default::default(),
    )
    .unwrap();
}

/// A bf16 checkpoint is read as bf16 (converted while the kernels pack, f32 accumulation):
/// it gives exactly what the same values stored in f32 give.
#[test]
fn bf16_weights_give_the_same_actions_as_their_f32_values() {
    let tmp = tempfile::tempdir().unwrap();
    let obs = read_observation(&fixtures().join("obs/obs0.json")).unwrap();
    let noise = Checkpoint::open(fixtures().join("obs/noise0.safetensors"))
        .unwrap()
        .get("noise")
        .unwrap()
        .clone();
    let mut actions = Vec::new();
    for as_bf16 in [true, false] {
        let dir = tmp.path().join(if as_bf16 { "bf16" } else { "f32" });
        rounded_fixture(&dir, as_bf16);
        let text = format!(
            "[model]\nadapter = \"pi05\"\npath = \"{}\"\n",
            dir.display()
        );
        let cfg = Config::parse(&text, Path::new("bf16.toml")).unwrap();
        let mut policy = ecovla_pi05::build_policy(&cfg, Device::cpu(Some(2))).unwrap();
        policy.set_initial_noise(&noise).unwrap();
        let out = policy.inspect(&obs).unwrap();
        let a = out
            .iter()
            .find(|(n, _)| n == "actions")
            .unwrap()
            .1
            .to_f32_vec()
            .unwrap();
        actions.push(a);
    }
    assert_eq!(actions[0], actions[1]);
    // …and the rounding itself is visible against the f32 reference (the test can fail).
    let want = Checkpoint::open(fixtures().join("expected/obs0.safetensors")).unwrap();
    let err = max_err(
        &actions[0],
        &want.get("actions").unwrap().to_f32_vec().unwrap(),
    );
    assert!(
        err > 1e-6 && err < 0.1,
        "bf16 rounding moved the actions by {err}"
    );
}
