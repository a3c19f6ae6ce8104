//! The built-in demo: builds without files, steps deterministically by seed, and pruning
//! changes its actions measurably (the weights are well-scaled).

mod common;

use ecovla_core::report::PassMode;
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};

use common::*;

fn episode() -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(9);
    c.width = 64;
    c.height = 64;
    c.phases.truncate(2);
    c.phases[0].steps = 4;
    c.phases[1].steps = 4;
    SyntheticEpisode::new(c)
}

const EAP: &str = "[pruning]\nmethod = \"eap\"\nratio = 0.4\nchannel_multiple = 1\n[pruning.eap]\nsensitivity = 5\nwindow = 32";

fn run(cfg: &ecovla_core::config::Config) -> Vec<ecovla_core::model::StepOutput> {
    let mut p = ecovla_openvla_oft::build_policy(cfg, cpu()).unwrap();
    let e = episode();
    (0..e.len()).map(|t| p.step(&e.frame(t)).unwrap()).collect()
}

#[test]
fn demo_steps_deterministically_and_pruning_changes_actions() {
    let a = run(&config(None, EAP));
    let b = run(&config(None, EAP));
    assert_eq!(a.len(), 8);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.actions, y.actions);
        assert_eq!((x.actions.horizon, x.actions.dim), (8, 7));
        assert!(x.actions.actions.iter().all(|v| v.is_finite()));
    }
    let dense = run(&config(None, "[pruning]\nmethod = \"none\""));
    assert_eq!(dense[0].actions, a[0].actions, "step 0 is dense under EAP");
    let sparse: Vec<usize> = (0..a.len())
        .filter(|&t| a[t].report.mode == PassMode::Sparse)
        .collect();
    assert!(!sparse.is_empty(), "the still phase runs sparse");
    let t = sparse[0];
    let diff = a[t]
        .actions
        .normalized
        .iter()
        .zip(&dense[t].actions.normalized)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(
        diff > 1e-3,
        "pruning 40% changes the actions measurably: {diff}"
    );
    assert!(a[t].report.flops < dense[t].report.flops);

    // Another seed is another model.
    let mut other = config(None, EAP);
    other.model.seed = 8;
    assert_ne!(run(&other)[0].actions, a[0].actions);
}

fn shipped(name: &str) -> ecovla_core::config::Config {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name);
    ecovla_core::config::Config::load(&path).unwrap()
}

#[test]
fn the_shipped_demo_config_builds() {
    let cfg = shipped("openvla-oft-demo.toml");
    assert!(cfg.model.path.is_none());
    let p = ecovla_openvla_oft::build_policy(&cfg, cpu()).unwrap();
    assert_eq!(p.summary().adapter, "openvla-oft");
}

/// The bench model's LLM share of the step FLOPs is within ±3 points of the full-size
/// model's at the same sequence layout (8.0 of 8.8 TFLOP, the full-size model's counted below).
#[test]
fn the_bench_mini_model_has_the_full_size_llm_share() {
    use ecovla_core::model::Backbone;
    let cfg = shipped("bench/openvla-oft-mini.toml");
    let (mut backbone, head) = ecovla_openvla_oft::load_model(&cfg, &cpu()).unwrap();
    let mut c = SyntheticConfig::standard(1);
    c.prompt =
        "pick up the black bowl between the plate and the ramekin and place it on the plate".into();
    let obs = SyntheticEpisode::new(c).frame(0);
    let p = backbone.prepare(&obs).unwrap();
    let f = backbone.flops(&p, None);
    let total = f.vision + f.llm + head.prediction_flops();
    let share = f.llm as f64 / total as f64;
    let full_size = 8.0 / (8.0 + 0.81 + 0.0024);
    let seq = p.tokens.ids.len() + p.vision_tokens() + 1;
    eprintln!("S = {seq}, LLM share {share:.4} (full size {full_size:.4})");
    assert!(
        (share - full_size).abs() <= 0.03,
        "share {share} vs {full_size}"
    );
    assert_eq!(p.vision_tokens(), 512);
}
