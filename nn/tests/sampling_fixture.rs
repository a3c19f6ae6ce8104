//! The DDIM sampler and classifier-free guidance of `ecovla_nn::sampling` against CogACT's
//! own diffusion code: `nn/tests/fixtures/sampling/ddim_cogact.safetensors`, written by
//! `tools/make_ddim_fixture.py` from `microsoft/CogACT: action_model/` (ddim10 over the
//! 100-step `squaredcos_cap_v2` schedule, η = 0, float32, with a deterministic fake
//! ε-network that this test computes the same way).
//!
//! Two references (the script's docstring says why): `ieee`, upstream with a correctly
//! rounded f32 `th.sqrt`, which the sampler itself must match; and `torch_cpu`, upstream
//! unchanged on PyTorch's CPU, whose f32 `sqrt` is one ulp off at 2 of the 10 steps — it is
//! replayed through the same op ([`ops::ddim_step`]) with the roots that PyTorch computed, so
//! every other op is checked against unmodified upstream.
//!
//! Checked: the respaced schedule (timestep map exactly; the f64 tables to 1e-15 relative,
//! the f32 coefficients derived from them exactly); the model timesteps of each call
//! exactly; the sample after every step and the final sample within 1e-6 absolute.
//! Measured max abs error: 0 for all four runs (plain and guided, `ieee` and `torch_cpu`):
//! the port is bit-exact. The samples reach |x| ≈ 18, where one f32 ulp is 1.9e-6, so the
//! tolerance admits no rounding difference there.

use std::collections::HashMap;
use std::path::Path;

use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, DdimCoefficients};
use ecovla_kernels::{Device, Tensor, View, ViewMut};
use ecovla_nn::sampling::ddim::{alphas_cumprod, squaredcos_cap_v2_betas};
use ecovla_nn::sampling::{ClassifierFreeGuidance, DdimSampler, DdimSchedule};
use safetensors::{Dtype, SafeTensors};

const TOL: f64 = 1e-6;
const HORIZON: usize = 16;
const DIMS: usize = 7;
const SEQUENCE: usize = HORIZON * DIMS;
const STEPS: usize = 10;
/// The fake network's conditions and the guidance scale (the script's constants, also
/// checked against the fixture's metadata).
const Z_COND: f64 = 0.25;
const Z_UNCOND: f64 = -0.5;
const CFG_SCALE: f32 = 1.5;

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn load() -> Self {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/sampling/ddim_cogact.safetensors");
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        Fixture { bytes }
    }

    fn metadata(&self) -> HashMap<String, String> {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).unwrap();
        meta.metadata().clone().unwrap_or_default()
    }

    fn raw(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Vec<u8> {
        let tensors = SafeTensors::deserialize(&self.bytes).unwrap();
        let view = tensors
            .tensor(name)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(view.dtype(), dtype, "{name}");
        assert_eq!(view.shape(), shape, "{name}");
        view.data().to_vec()
    }

    fn f32s(&self, name: &str, shape: &[usize]) -> Vec<f32> {
        let raw = self.raw(name, Dtype::F32, shape);
        raw.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    fn f64s(&self, name: &str, shape: &[usize]) -> Vec<f64> {
        let raw = self.raw(name, Dtype::F64, shape);
        raw.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    fn timesteps(&self, name: &str) -> Vec<usize> {
        let raw = self.raw(name, Dtype::I64, &[STEPS]);
        raw.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as usize)
            .collect()
    }

    fn noise(&self, sampling: &str) -> Vec<f32> {
        self.f32s(&format!("{sampling}.noise"), &[2, HORIZON, DIMS])
    }
}

/// The fake ε-network of `tools/make_ddim_fixture.py` over `sequences` (each `16 × 7`,
/// row-major) with one condition per sequence:
/// `ε[b, j] = f32(tanh(0.3·x[b, j] + 0.001·t·K[j] + z[b]))` in f64, `K[j] = (j % 13)/4 − 1.5`.
fn fake_network(x: &[f32], t: usize, z: &[f64]) -> Vec<f32> {
    assert_eq!(x.len(), z.len() * SEQUENCE);
    x.chunks_exact(SEQUENCE)
        .zip(z)
        .flat_map(|(seq, &zb)| {
            seq.iter().enumerate().map(move |(j, &v)| {
                let k = (j % 13) as f64 / 4.0 - 1.5;
                (0.3 * v as f64 + 0.001 * t as f64 * k + zb).tanh() as f32
            })
        })
        .collect()
}

/// The conditioned network on both sequences of the plain sampling.
fn plain_eps(_: &Device, t: usize, x: &[f32]) -> Vec<f32> {
    fake_network(x, t, &[Z_COND, Z_COND])
}

/// Guided ε of one trajectory: the network runs the sample twice as one batch,
/// `[cond; uncond]`, and guidance combines the pair.
fn guided_eps(device: &Device, t: usize, x: &[f32]) -> Vec<f32> {
    let batch: Vec<f32> = x.iter().chain(x).copied().collect();
    let pair = fake_network(&batch, t, &[Z_COND, Z_UNCOND]);
    let mut eps = vec![0.0; x.len()];
    ClassifierFreeGuidance::new(CFG_SCALE)
        .combine_pair(
            device,
            View::host(&pair, DIMS).unwrap(),
            ViewMut::host(&mut eps, DIMS).unwrap(),
        )
        .unwrap();
    eps
}

/// The elements of a view (read through an op, as models read them).
fn read(device: &Device, v: View<'_>) -> Vec<f32> {
    let mut out = vec![0.0; v.len()];
    ops::copy(device, v, ViewMut::host(&mut out, v.cols()).unwrap()).unwrap();
    out
}

fn max_abs_err(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((*g as f64 - *w as f64).abs()))
}

fn assert_close_f64(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-15 * w.abs(),
            "{what}[{i}]: {g:e} vs upstream {w:e}"
        );
    }
}

/// What one sampling run saw: the model timestep of each call and the state after each
/// step.
struct Run {
    timesteps: Vec<usize>,
    states: Vec<Vec<f32>>,
}

type EpsModel = fn(&Device, usize, &[f32]) -> Vec<f32>;

/// The sampler itself (its own coefficients) from `noise`.
fn sample(device: &Device, noise: &[f32], eps_model: EpsModel) -> Run {
    let mut sampler = DdimSampler::new(DdimSchedule::cogact(STEPS).unwrap());
    let mut x = Tensor::from_f32(vec![noise.len() / DIMS, DIMS], noise).unwrap();
    let mut timesteps = Vec::new();
    let mut states = Vec::new();
    sampler
        .sample(device, &mut x, |s, t, xv, eps| {
            assert_eq!(s, timesteps.len());
            let xs = read(device, xv);
            // A call sees the previous step's result.
            if s > 0 {
                states.push(xs.clone());
            }
            timesteps.push(t);
            let e = eps_model(device, t, &xs);
            ops::copy(device, View::host(&e, DIMS)?, eps).map_err(ModelError::kernel("test"))
        })
        .unwrap();
    states.push(x.to_f32_vec().unwrap());
    Run { timesteps, states }
}

/// The same steps through [`ops::ddim_step`], with `coefficients(k)` at respaced index `k`.
fn replay(
    device: &Device,
    noise: &[f32],
    eps_model: EpsModel,
    coefficients: impl Fn(usize) -> DdimCoefficients,
) -> Run {
    let schedule = DdimSchedule::cogact(STEPS).unwrap();
    let mut x = noise.to_vec();
    let mut run = Run {
        timesteps: Vec::new(),
        states: Vec::new(),
    };
    for (k, t) in schedule.sampling_order() {
        run.timesteps.push(t);
        let eps = eps_model(device, t, &x);
        let (eps, xv) = (View::host(&eps, DIMS), ViewMut::host(&mut x, DIMS));
        ops::ddim_step(device, coefficients(k), eps.unwrap(), xv.unwrap()).unwrap();
        run.states.push(x.clone());
    }
    run
}

/// Checks `run` against the reference `name` (`ieee.plain`, …); `halves`: the run is one
/// trajectory standing for both sequences of the reference. Prints the max abs error.
fn check(fx: &Fixture, name: &str, run: &Run, halves: bool) {
    assert_eq!(run.timesteps, fx.timesteps(&format!("{name}.timesteps")));
    assert_eq!(run.timesteps, [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
    let want = fx.f32s(&format!("{name}.x"), &[STEPS, 2, HORIZON, DIMS]);
    let sample = fx.f32s(&format!("{name}.sample"), &[2, HORIZON, DIMS]);
    assert_eq!(
        sample,
        want[(STEPS - 1) * 2 * SEQUENCE..],
        "{name}: the last step"
    );
    let per_run = if halves { SEQUENCE } else { 2 * SEQUENCE };
    let mut worst = 0.0f64;
    for (s, (got, want)) in run
        .states
        .iter()
        .zip(want.chunks_exact(2 * SEQUENCE))
        .enumerate()
    {
        for half in want.chunks_exact(per_run) {
            let err = max_abs_err(got, half);
            assert!(err <= TOL, "{name} step {s}: max abs error {err:e}");
            worst = worst.max(err);
        }
    }
    println!("{name}: max abs error {worst:e} over the steps and the sample");
}

#[test]
fn fixture_constants_are_the_tests() {
    let meta = Fixture::load().metadata();
    let get = |k: &str| meta.get(k).map(String::as_str);
    assert_eq!(get("timestep_respacing"), Some("ddim10"));
    assert_eq!(get("noise_schedule"), Some("squaredcos_cap_v2"));
    assert_eq!(get("diffusion_steps"), Some("100"));
    assert_eq!(get("eta"), Some("0.0"));
    assert_eq!(get("cfg_scale"), Some("1.5"));
    assert_eq!(get("z_cond"), Some("0.25"));
    assert_eq!(get("z_uncond"), Some("-0.5"));
}

#[test]
fn schedule_matches_upstream() {
    let fx = Fixture::load();
    let base = alphas_cumprod(&squaredcos_cap_v2_betas(100));
    assert_close_f64(
        "base.alphas_cumprod",
        &base,
        &fx.f64s("base.alphas_cumprod", &[100]),
    );

    let schedule = DdimSchedule::cogact(STEPS).unwrap();
    assert_eq!(
        schedule.timestep_map(),
        fx.timesteps("schedule.timestep_map")
    );
    let table = |name: &str| fx.f64s(&format!("schedule.{name}"), &[STEPS]);
    assert_close_f64("betas", schedule.betas(), &table("betas"));
    assert_close_f64(
        "alphas_cumprod",
        schedule.alphas_cumprod(),
        &table("alphas_cumprod"),
    );
    let prev: Vec<f64> = (0..STEPS)
        .map(|k| schedule.alphas_cumprod_prev(k))
        .collect();
    assert_close_f64("alphas_cumprod_prev", &prev, &table("alphas_cumprod_prev"));

    // The f32 coefficients as upstream's ddim_sample forms them from its tables:
    // `_extract_into_tensor(...).float()`, then a correctly rounded f32 root of ᾱ_prev.
    let (recip, recipm1) = (
        table("sqrt_recip_alphas_cumprod"),
        table("sqrt_recipm1_alphas_cumprod"),
    );
    for k in 0..STEPS {
        let c = schedule.coefficients(k);
        let p = prev[k] as f32;
        assert_eq!(c.sqrt_recip_alpha_bar, recip[k] as f32, "step {k}");
        assert_eq!(c.sqrt_recipm1_alpha_bar, recipm1[k] as f32, "step {k}");
        assert_eq!(c.sqrt_alpha_bar_prev, p.sqrt(), "step {k}");
        assert_eq!(
            c.sqrt_one_minus_alpha_bar_prev,
            (1.0 - p).sqrt(),
            "step {k}"
        );
    }
}

#[test]
fn ddim_matches_upstream_sampling() {
    let fx = Fixture::load();
    let dev = Device::cpu(Some(1));
    let noise = fx.noise("plain");
    // Two sequences from different noise: the plain fixture is not one trajectory.
    assert_ne!(noise[..SEQUENCE], noise[SEQUENCE..]);
    let run = sample(&dev, &noise, plain_eps);
    check(&fx, "ieee.plain", &run, false);
}

#[test]
fn guided_ddim_matches_upstream_sampling() {
    let fx = Fixture::load();
    let dev = Device::cpu(Some(1));
    let noise = fx.noise("cfg");
    assert_eq!(
        noise[..SEQUENCE],
        noise[SEQUENCE..],
        "one noise, duplicated"
    );
    let run = sample(&dev, &noise[..SEQUENCE], guided_eps);
    check(&fx, "ieee.cfg", &run, true);

    // Guidance moved the sample: the conditional network alone lands elsewhere.
    let unguided = sample(&dev, &noise[..SEQUENCE], |_, t, x| {
        fake_network(x, t, &[Z_COND])
    });
    let moved = max_abs_err(unguided.states.last().unwrap(), run.states.last().unwrap());
    assert!(
        moved > 1e-2,
        "guidance changed the sample by only {moved:e}"
    );
}

#[test]
fn ddim_step_replays_unmodified_upstream_on_pytorch_cpu() {
    let fx = Fixture::load();
    let dev = Device::cpu(Some(1));
    let schedule = DdimSchedule::cogact(STEPS).unwrap();
    let p = fx.f32s("torch_cpu.sqrt_alphas_cumprod_prev", &[STEPS]);
    let q = fx.f32s("torch_cpu.sqrt_one_minus_alphas_cumprod_prev", &[STEPS]);
    // PyTorch's CPU roots differ from the correctly rounded ones at some step, so this
    // reference really differs from `ieee` and needs its own roots.
    let rounded_apart = (0..STEPS).filter(|&k| {
        let c = schedule.coefficients(k);
        (c.sqrt_alpha_bar_prev, c.sqrt_one_minus_alpha_bar_prev) != (p[k], q[k])
    });
    assert_eq!(rounded_apart.count(), 2);
    let with_torch_roots = |k: usize| DdimCoefficients {
        sqrt_alpha_bar_prev: p[k],
        sqrt_one_minus_alpha_bar_prev: q[k],
        ..schedule.coefficients(k)
    };

    let noise = fx.noise("plain");
    let run = replay(&dev, &noise, plain_eps, with_torch_roots);
    check(&fx, "torch_cpu.plain", &run, false);
    let noise = fx.noise("cfg");
    let run = replay(&dev, &noise[..SEQUENCE], guided_eps, with_torch_roots);
    check(&fx, "torch_cpu.cfg", &run, true);

    // And the two references are apart (by the ulps of those roots, carried on).
    let ieee = fx.f32s("ieee.plain.sample", &[2, HORIZON, DIMS]);
    let cpu = fx.f32s("torch_cpu.plain.sample", &[2, HORIZON, DIMS]);
    assert_ne!(ieee, cpu);
}
