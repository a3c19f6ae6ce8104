//! Parity against the PyTorch reference (`tools/make_cogact_fixture.py`: timm ViTs through
//! the Prismatic readout, transformers' causal Llama, CogACT's DiT, DDIM sampler, guidance
//! and post-processing as `predict_action` runs them) on a tiny release in the exact layout
//! (one nested `.pt`). Every tensor within 1e-4 (max |Δ|); token ids equal. The reference's
//! own f32 round-off (in `expected/tiny-cogact/meta.json`) is well below that.

mod common;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::model::Policy;
use ecovla_kernels::{Device, Tensor};

use common::*;

const TOL: f32 = 1e-4;
/// Measured: vision 7.5e-2, projector 3.5e-2, Llama's last layer 9.1e-2, the first DiT
/// output 7.5e-2, after ten DDIM steps with guidance 2.2e-1, actions 6.3e-2.
const BF16_COMPUTE_TOL: f32 = 0.5;

fn f32s(t: &Tensor) -> Vec<f32> {
    t.to_f32_vec().unwrap()
}

fn max_err(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
}

fn policy(model_extra: &str) -> Box<dyn Policy> {
    policy_on(model_extra, cpu())
}

fn policy_on(model_extra: &str, device: Device) -> Box<dyn Policy> {
    let cfg = config(Some(&release()), model_extra, "");
    ecovla_cogact::build_policy(&cfg, device).unwrap()
}

/// The reference's initial noise of `expected`.
fn noise(expected: &Checkpoint) -> Tensor {
    expected.get("noise").unwrap().clone()
}

#[test]
fn every_intermediate_matches_the_pytorch_reference() {
    every_intermediate_matches_on(cpu(), TOL);
}

/// The same release and limit on a GPU: the reference, not the CPU port, is the bar.
#[test]
fn every_intermediate_on_wgpu_matches_the_pytorch_reference() {
    let Some(gpu) = ecovla_kernels::wgpu::testing::device_or_skip("the CogACT fixture on wgpu")
    else {
        return;
    };
    every_intermediate_matches_on(gpu, TOL);
}

/// `[model] compute = "bf16"`: X rounded to bf16 at every GEMM (towers, projector, Llama,
/// DiT); attention, norms and activations in f32. BF16_COMPUTE_TOL is about twice the
/// largest difference measured on AVX-512-BF16 (Zen 5), which the ten guided DDIM steps
/// amplify.
#[test]
fn bf16_compute_stays_near_the_pytorch_reference() {
    let what = "the CogACT fixture with bf16 compute";
    let Some(cpu) = ecovla_kernels::cpu::testing::bf16_compute_or_skip(what, 2) else {
        return;
    };
    every_intermediate_matches_on(cpu, BF16_COMPUTE_TOL);
}

fn every_intermediate_matches_on(device: Device, tol: f32) {
    let mut p = policy_on("", device);
    for obs_path in observations() {
        let stem = obs_path.file_stem().unwrap().to_string_lossy().into_owned();
        let want = expected(&stem);
        p.set_initial_noise(&noise(&want)).unwrap();
        let got = p.inspect(&read_observation(&obs_path)).unwrap();
        let get = |name: &str| -> &Tensor {
            &got.iter()
                .find(|(n, _)| n == name)
                .unwrap_or_else(|| panic!("{stem}: no `{name}` in the dump"))
                .1
        };
        let ids = want.get("tokens.ids").unwrap();
        assert_eq!(
            get("tokens.ids").to_i64_vec().unwrap(),
            ids.to_i64_vec().unwrap(),
            "{stem}: tokens.ids"
        );
        let mut checked = 0;
        for name in [
            "pixel_values",
            "vision.features",
            "projector.out",
            "llm.hidden_last",
            "cognition",
            "noise",
            "dit.eps_cond.first",
            "dit.eps_uncond.first",
            "dit.eps.first",
            "ddim.x",
            "actions.raw",
            "actions.normalized",
            "actions",
        ] {
            let w = want.get(name).unwrap_or_else(|e| panic!("{stem}: {e}"));
            let g = get(name);
            let mut wv = f32s(w);
            if name == "llm.hidden_last" {
                // The port computes the last layer at the cognition position only.
                let r = get("llm.hidden_last.rows").to_i64_vec().unwrap();
                let cols = w.shape()[1];
                wv = wv[r[0] as usize * cols..r[1] as usize * cols].to_vec();
            }
            assert_eq!(
                g.numel(),
                wv.len(),
                "{stem}: `{name}` has {:?}, the reference {:?}",
                g.shape(),
                w.shape()
            );
            let err = max_err(&f32s(g), &wv);
            eprintln!("{stem}: {name:<22} max |Δ| {err:.2e}");
            assert!(
                err <= tol,
                "{stem}: `{name}` differs by {err:e} (limit {tol:e})"
            );
            checked += 1;
        }
        assert_eq!(checked, 13);
    }
}

#[test]
fn the_ensemble_over_three_steps_matches_the_reference() {
    let obs: Vec<_> = observations().iter().map(|p| read_observation(p)).collect();
    let noises: Vec<Tensor> = (0..obs.len())
        .map(|i| noise(&expected(&format!("obs{i}"))))
        .collect();
    let want =
        Checkpoint::open(fixtures().join("expected/tiny-cogact/ensemble.safetensors")).unwrap();
    // fractal20220817_data (the Google robot): upstream's default of 2 chunks; and 7.
    for (k, extra) in [(2, ""), (7, "[model.ensemble]\nhorizon = 7\n")] {
        let cfg = config(Some(&release()), "", extra);
        let mut p = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
        for (i, (o, n)) in obs.iter().zip(&noises).enumerate() {
            p.set_initial_noise(n).unwrap();
            let a = p.step(o).unwrap().actions;
            assert_eq!(
                (a.horizon, a.dim),
                (1, 7),
                "one action is executed per step"
            );
            let w = f32s(want.get(&format!("ensemble.k{k}.step{i}")).unwrap());
            let err = max_err(&a.actions, &w);
            assert!(err <= TOL, "K = {k}, step {i}: {err:e}");
        }
        // A reset forgets the chunks: the first step is the chunk's first action again.
        p.reset();
        p.set_initial_noise(&noises[1]).unwrap();
        let a = p.step(&obs[1]).unwrap().actions;
        let chunk = f32s(expected("obs1").get("actions").unwrap());
        assert!(max_err(&a.actions, &chunk[..7]) <= TOL);
    }
}

#[test]
fn inspect_does_not_touch_the_episode_ensemble() {
    let obs: Vec<_> = observations().iter().map(|p| read_observation(p)).collect();
    let n0 = noise(&expected("obs0"));
    let n1 = noise(&expected("obs1"));
    let mut p = policy("");
    p.set_initial_noise(&n0).unwrap();
    p.step(&obs[0]).unwrap();
    // A dump in between: the full 16-action chunk, and the episode goes on unchanged.
    p.set_initial_noise(&n1).unwrap();
    let dump = p.inspect(&obs[1]).unwrap();
    let chunk = &dump.iter().find(|(n, _)| n == "actions").unwrap().1;
    assert_eq!(chunk.shape(), [16, 7]);
    p.set_initial_noise(&n1).unwrap();
    let a = p.step(&obs[1]).unwrap().actions;
    let want =
        Checkpoint::open(fixtures().join("expected/tiny-cogact/ensemble.safetensors")).unwrap();
    assert!(max_err(&a.actions, &f32s(want.get("ensemble.k2.step1").unwrap())) <= TOL);
}

#[test]
fn the_pt_file_itself_is_a_model_path_and_its_tensors_are_memory_mapped() {
    let pt = release().join("checkpoints/CogACT-Tiny.pt");
    // The restricted reader maps every stored tensor of the zip: no copy in RAM.
    let ckpt = Checkpoint::open(&pt).unwrap();
    assert!(ckpt.len() > 100);
    for (name, t) in ckpt.iter() {
        assert!(t.is_mapped(), "`{name}` was copied instead of mapped");
    }
    let cfg = config(Some(&pt), "", "");
    let mut p = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
    let want = expected("obs0");
    p.set_initial_noise(&noise(&want)).unwrap();
    let got = p.inspect(&read_observation(&observations()[0])).unwrap();
    let a = &got.iter().find(|(n, _)| n == "actions").unwrap().1;
    assert!(max_err(&f32s(a), &f32s(want.get("actions").unwrap())) <= TOL);
}
