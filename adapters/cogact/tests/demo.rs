//! The built-in demo (no `model.path`): loads through the release checks, runs an EAP
//! episode, and answers configuration mistakes by name.

mod common;

use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_kernels::Tensor;

use common::*;

const EAP: &str = "[pruning]\nmethod = \"eap\"\nratio = 0.25\n[pruning.eap]\nsensitivity = 30\nwindow = 4\n[orchestration]\nmode = \"interleaved\"";

fn one_camera_episode(seed: u64) -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(seed);
    c.cameras = 1;
    c.width = 128;
    c.height = 96;
    SyntheticEpisode::new(c)
}

#[test]
fn demo_runs_an_eap_episode_with_the_ensemble() {
    let cfg = config(None, "", EAP);
    let mut p = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
    let s = p.summary();
    assert_eq!(s.adapter, "cogact");
    assert!(
        s.description.contains("ensemble 7 chunks"),
        "{}",
        s.description
    );
    let e = one_camera_episode(1);
    let (mut triggers, mut sparse) = (0, 0);
    for t in 0..12 {
        let out = p.step(&e.frame(t)).unwrap();
        assert_eq!((out.actions.horizon, out.actions.dim), (1, 7));
        assert!(out.actions.actions.iter().all(|v| v.is_finite()));
        let g = out.actions.normalized[6];
        assert!((0.0..=1.0).contains(&g));
        triggers += usize::from(out.report.triggered);
        sparse += usize::from(!out.report.triggered);
    }
    assert!(
        triggers >= 1 && sparse >= 1,
        "{triggers} triggers, {sparse} sparse steps"
    );
    assert!(p.pattern().is_sparse(), "a pattern was computed");
}

#[test]
fn the_demo_samples_inside_the_unit_range_and_guidance_matters() {
    let e = one_camera_episode(2);
    let obs = e.frame(0);
    let run = |extra: &str| {
        let cfg = config(None, extra, "[model.ensemble]\nenabled = false\n");
        let mut p = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
        p.inspect(&obs).unwrap()
    };
    let get = |d: &[(String, Tensor)], n: &str| {
        d.iter()
            .find(|(k, _)| k == n)
            .unwrap()
            .1
            .to_f32_vec()
            .unwrap()
    };
    let guided = run("");
    let raw = get(&guided, "actions.raw");
    assert_eq!(raw.len(), 16 * 7);
    let inside = raw.iter().filter(|v| v.abs() < 1.0).count();
    assert!(
        inside * 4 > raw.len(),
        "only {inside} of {} values inside (−1, 1)",
        raw.len()
    );
    assert_eq!(get(&guided, "ddim.x").len(), 11 * 16 * 7);
    let unguided = run("cfg_scale = 1.0");
    assert!(unguided.iter().all(|(n, _)| n != "dit.eps_uncond.first"));
    let diff = raw
        .iter()
        .zip(get(&unguided, "actions.raw"))
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(diff > 1e-3, "guidance changed the sample by only {diff}");
}

#[test]
fn same_seed_same_episode_and_reset_reproduces_it() {
    let cfg = config(None, "", "");
    let e = one_camera_episode(3);
    let mut a = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
    let first: Vec<_> = (0..3)
        .map(|t| a.step(&e.frame(t)).unwrap().actions)
        .collect();
    a.reset();
    let again: Vec<_> = (0..3)
        .map(|t| a.step(&e.frame(t)).unwrap().actions)
        .collect();
    assert_eq!(first, again);
}

#[test]
fn configuration_mistakes_are_named() {
    let err = |model: &str, tables: &str| {
        let cfg = config(None, model, tables);
        ecovla_cogact::build_policy(&cfg, cpu())
            .err()
            .unwrap()
            .to_string()
    };
    let e = err("vision_checkpoint = \"/nowhere.pt\"", "");
    assert!(e.contains("model.vision_checkpoint"), "{e}");
    let e = err("", "[model.ensemble]\nhorizon = 17\n");
    assert!(
        e.contains("model.ensemble.horizon") && e.contains("16"),
        "{e}"
    );
    let e = err(
        "",
        "[model.demo]\nexpert = { hidden = 30, layers = 2, heads = 4, intermediate = 64 }\n",
    );
    assert!(e.contains("expert.heads"), "{e}");
    // A release without `[model] tokenizer`.
    let text = format!(
        "[model]\nadapter = \"cogact\"\npath = {:?}\n",
        release().display().to_string()
    );
    let cfg = ecovla_core::config::Config::parse(&text, std::path::Path::new("/t.toml")).unwrap();
    let e = ecovla_cogact::build_policy(&cfg, cpu())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("model.tokenizer") && e.contains("ships no tokenizer"),
        "{e}"
    );
    // CogACT-only keys are refused by the other adapters instead of being ignored.
    let text = "[model]\nadapter = \"openvla-oft\"\ncfg_scale = 2.0\n";
    let cfg = ecovla_core::config::Config::parse(text, std::path::Path::new("/t.toml")).unwrap();
    let e = ecovla_openvla_oft_free_check(&cfg);
    assert!(
        e.contains("model.cfg_scale") && e.contains("openvla-oft"),
        "{e}"
    );
}

/// The unused-key rule as the other adapters apply it (without building them here).
fn ecovla_openvla_oft_free_check(cfg: &ecovla_core::config::Config) -> String {
    cfg.model
        .refuse_unused_keys("openvla-oft", &[])
        .unwrap_err()
        .to_string()
}

#[test]
fn more_than_one_camera_is_refused() {
    let cfg = config(None, "", "");
    let mut p = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
    let e = SyntheticEpisode::new(SyntheticConfig::standard(0));
    let err = p.step(&e.frame(0)).unwrap_err().to_string();
    assert!(err.contains("exactly 1 image"), "{err}");
}

fn shipped(name: &str) -> ecovla_core::config::Config {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name);
    ecovla_core::config::Config::load(&path).unwrap()
}

#[test]
fn the_shipped_demo_config_builds() {
    let cfg = shipped("cogact-demo.toml");
    assert!(cfg.model.path.is_none());
    let p = ecovla_cogact::build_policy(&cfg, cpu()).unwrap();
    assert_eq!(p.summary().adapter, "cogact");
}

/// FLOPs of the full-size CogACT-Base step at sequence length `seq`, with the formulas the
/// bench counts with (`ecovla_core::flops`, as `Llama::flops`, `VitEncoder::flops`, the
/// projector and `Dit::flops` apply them): (vision, LLM, DiT over the 10 DDIM steps).
fn cogact_base_flops(seq: usize) -> (u64, u64, u64) {
    use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
    let shape = |hidden, heads, intermediate, mlp, rope| LayerShape {
        hidden,
        heads,
        kv_heads: heads,
        head_dim: hidden / heads,
        intermediate,
        mlp,
        rope,
    };
    let llama = shape(4096, 32, 11008, MlpKind::Gated, true);
    let llm = 32 * layer_flops(&llama, seq, seq, 32, 11008) + 4 * (seq * 4096) as u64;
    let vit = |d: usize, heads, mlp, tokens: usize, blocks: u64, ls: bool| {
        let block = layer_flops(
            &shape(d, heads, mlp, MlpKind::Plain, false),
            tokens,
            tokens,
            heads,
            mlp,
        ) + ((if ls { 2 } else { 0 } + 2) * tokens * d) as u64;
        linear_flops(256, 3 * 14 * 14, d) + blocks * block
    };
    let projector = linear_flops(256, 2176, 8704)
        + linear_flops(256, 8704, 4096)
        + linear_flops(256, 4096, 4096)
        + 8 * 256 * (8704 + 4096);
    let vision =
        vit(1024, 16, 4096, 261, 23, true) + vit(1152, 16, 4304, 256, 26, false) + projector;
    let dit = shape(768, 12, 3072, MlpKind::Plain, false);
    // Per DDIM step (the timestep embeddings are computed once per schedule, the
    // conditions once per sample).
    let per_call = linear_flops(16, 7, 768)
        + 2 * 768
        + 12 * (2 * layer_flops(&dit, 17, 17, 12, 3072) + 2 * 34 * 768)
        + linear_flops(34, 768, 7);
    (
        vision,
        llm,
        linear_flops(2, 4096, 768) + 10 * (per_call + 9 * 16 * 7),
    )
}

/// The bench model's LLM share of the step FLOPs is within ±3 points of the full-size
/// model's at the same sequence layout.
#[test]
fn the_bench_mini_model_has_the_full_size_llm_share() {
    use ecovla_core::model::{ActionExpert, Backbone, LlmPass};
    let cfg = shipped("bench/cogact-mini.toml");
    let (mut backbone, expert) = ecovla_cogact::load_model(&cfg, &cpu()).unwrap();
    let mut c = SyntheticConfig::standard(1);
    c.cameras = 1;
    let obs = SyntheticEpisode::new(c).frame(0);
    let p = backbone.prepare(&obs).unwrap();
    let f = backbone.flops(&p, None);
    let hidden = backbone.forward(&p, LlmPass::Dense).unwrap();
    let dit = expert.flops(&hidden);
    let seq = p.seq_len();
    let share = f.llm as f64 / (f.vision + f.llm + dit) as f64;
    let (fv, fl, fd) = cogact_base_flops(seq);
    let full = fl as f64 / (fv + fl + fd) as f64;
    eprintln!(
        "S = {seq}; mini: vision {:.3} + LLM {:.3} + DiT {:.3} GFLOP, LLM share {share:.4}; \
         CogACT-Base: vision {:.3} + LLM {:.3} + DiT {:.4} TFLOP, LLM share {full:.4}",
        f.vision as f64 / 1e9,
        f.llm as f64 / 1e9,
        dit as f64 / 1e9,
        fv as f64 / 1e12,
        fl as f64 / 1e12,
        fd as f64 / 1e12
    );
    assert!((share - full).abs() <= 0.03, "share {share} vs {full}");
    assert!(
        (270..=310).contains(&seq),
        "S = {seq} (the real layout: ≈ 280–300)"
    );
    assert_eq!(p.features.view().row_count(), 256);
}

/// FastV on CogACT: R = 0 is the dense model bit for bit; R = 0.5 keeps half the patches
/// and the cognition position (the last), with fewer FLOPs.
#[test]
fn fastv_reduces_the_patch_tokens_and_keeps_the_cognition_position() {
    let fastv = |ratio: f64| {
        format!(
            "[model.ensemble]\nenabled = false\n[tokens]\nmethod = \"fastv\"\n[tokens.fastv]\nlayer = 1\nratio = {ratio}"
        )
    };
    let run = |tables: &str| {
        let mut p = ecovla_cogact::build_policy(&config(None, "", tables), cpu()).unwrap();
        let e = one_camera_episode(2);
        (0..3)
            .map(|t| p.step(&e.frame(t)).unwrap())
            .collect::<Vec<_>>()
    };
    let dense = run("[model.ensemble]\nenabled = false");
    let all = run(&fastv(0.0));
    let half = run(&fastv(0.5));
    for ((d, a), h) in dense.iter().zip(&all).zip(&half) {
        assert_eq!(d.actions, a.actions);
        let (ka, kh) = (
            a.report.tokens.as_ref().unwrap(),
            h.report.tokens.as_ref().unwrap(),
        );
        assert_eq!(ka.kept, ka.visual);
        assert_eq!(kh.kept, kh.visual - kh.visual / 2);
        assert!(h.report.flops < d.report.flops);
        assert!(h.actions.actions.iter().all(|v| v.is_finite()));
    }
}
