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
