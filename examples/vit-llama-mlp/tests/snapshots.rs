//! Snapshot tests of the example adapter (insta, YAML): the model summary, the prunable
//! blocks, and a short EAP run — reports without wall times and actions rounded to 1e-4 —
//! so a numeric drift shows up as a reviewed diff. `INSTA_UPDATE=always cargo test -p
//! ecovla-example-vit-llama-mlp` rewrites them; with `CI=true` insta never writes.

use std::path::Path;

use ecovla_core::config::Config;
use ecovla_core::model::Policy;
use ecovla_core::registry::AdapterRegistry;
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_example_vit_llama_mlp as example;
use ecovla_kernels::Device;

fn config(method: &str) -> Config {
    let text = format!(
        "[model]\nadapter = \"vit-llama-mlp\"\nseed = 0\n[pruning]\nmethod = \"{method}\"\n\
         [pruning.eap]\nsensitivity = 20\nwindow = 8\n[orchestration]\nmode = \"sync\"\n"
    );
    Config::parse(&text, Path::new("snapshot.toml")).unwrap()
}

/// Builds through the registry, as the `ecovla` binary does for a static adapter — on the
/// portable kernels, so the rounded actions do not depend on the machine's SIMD path (AVX2 and
/// AVX-512 sum in different orders).
fn policy(cfg: &Config) -> Box<dyn Policy> {
    let mut registry = AdapterRegistry::new();
    registry.register(example::entry()).unwrap();
    let build = registry.get(&cfg.model.adapter).unwrap().build.unwrap();
    build(
        cfg,
        Device::cpu_with_isa(ecovla_kernels::Isa::Portable, Some(2)).unwrap(),
    )
    .unwrap()
}

fn round(v: &[f32]) -> Vec<f64> {
    v.iter().map(|x| (*x as f64 * 1e4).round() / 1e4).collect()
}

#[test]
fn summary_and_blocks() {
    let p = policy(&config("none"));
    insta::assert_yaml_snapshot!("summary", p.summary());
    let blocks: Vec<String> = p
        .blocks()
        .iter()
        .map(|b| format!("{} {:?}", b.key(), b.structure))
        .collect();
    insta::assert_yaml_snapshot!("blocks", blocks);
}

#[test]
fn eap_run_reports_and_rounded_actions() {
    let mut c = SyntheticConfig::standard(1);
    c.width = 64;
    c.height = 64;
    c.phases.truncate(4);
    for p in &mut c.phases {
        p.steps = 4;
    }
    let e = SyntheticEpisode::new(c);
    let mut p = policy(&config("eap"));
    let steps: Vec<_> = (0..e.len())
        .map(|t| {
            let out = p.step(&e.frame(t)).unwrap();
            serde_json::json!({
                "report": out.report,
                "actions": round(&out.actions.actions),
            })
        })
        .collect();
    insta::assert_yaml_snapshot!("eap_run", steps, {
        "[].report.latency_ms" => "[wall time]",
        "[].report.similarity" => insta::rounded_redaction(4),
        "[].report.threshold" => insta::rounded_redaction(4),
        "[].report.kept_fraction" => insta::rounded_redaction(4),
    });
}

#[test]
fn the_shipped_config_shows_the_defaults() {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("config.toml");
    let cfg = Config::load(&shipped).unwrap();
    let minimal = Config::parse(
        "[model]\nadapter = \"vit-llama-mlp\"\n",
        Path::new("m.toml"),
    )
    .unwrap();
    assert_eq!(cfg, minimal);
    assert_eq!(
        example::entry().info.config_defaults,
        std::fs::read_to_string(shipped).unwrap()
    );
}

#[test]
fn a_missing_checkpoint_names_the_path() {
    let mut cfg = config("none");
    cfg.model.path = Some("/no/such/example-checkpoint".into());
    let err = example::build_policy(&cfg, Device::cpu(Some(1)))
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("/no/such/example-checkpoint"), "{err}");
}
