//! insta snapshots on the LeRobot-layout fixture: the pruning pattern after a fixed synthetic
//! episode under EAP (which steps triggered, which heads and channels each prefix block
//! keeps) and the last action chunk rounded to 1e-4. Run on the portable kernels so the
//! rounding does not depend on the machine's SIMD path.

use std::path::Path;

use ecovla_core::config::Config;
use ecovla_episode::{Phase, PhaseKind, SyntheticConfig, SyntheticEpisode};
use ecovla_kernels::Device;
use ecovla_kernels::Isa;

fn round4(v: &[f32]) -> Vec<f64> {
    v.iter()
        .map(|&x| ((x as f64) * 1e4).round() / 1e4)
        .collect()
}

#[test]
fn pruning_pattern_and_actions_after_a_synthetic_episode() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-pi05");
    let text = format!(
        "[model]\nadapter = \"pi05\"\npath = \"{}\"\nseed = 7\n[pruning]\nmethod = \"eap\"\n\
         ratio = 0.25\nchannel_multiple = 1\n[pruning.eap]\nsensitivity = 30\nwindow = 4\n\
         [orchestration]\nmode = \"interleaved\"\n",
        fixture.display()
    );
    let cfg = Config::parse(&text, Path::new("snapshot.toml")).unwrap();
    let cpu = Device::cpu_with_isa(Isa::Portable, Some(2)).unwrap();
    let mut p = ecovla_pi05::build_policy(&cfg, cpu).unwrap();

    let mut c = SyntheticConfig::standard(3);
    (c.width, c.height) = (80, 64);
    c.phases = [
        (PhaseKind::Still, 5),
        (PhaseKind::Cut, 4),
        (PhaseKind::SlowDrift, 5),
    ]
    .map(|(kind, steps)| Phase { kind, steps })
    .to_vec();
    let e = SyntheticEpisode::new(c);
    let mut triggers = Vec::new();
    let mut last = None;
    for t in 0..e.len() {
        let out = p.step(&e.frame(t)).unwrap();
        if out.report.triggered {
            triggers.push(t);
        }
        last = Some(out.actions);
    }
    let pattern: Vec<(String, Option<Vec<u32>>)> = p
        .blocks()
        .iter()
        .enumerate()
        .map(|(b, d)| (d.key(), p.pattern().kept(b).map(<[u32]>::to_vec)))
        .collect();
    // A pruned attention block keeps 6 of the 8 query heads (ratio 0.25).
    assert!(pattern
        .iter()
        .filter(|(k, _)| k.ends_with("attn"))
        .all(|(_, kept)| kept.as_ref().is_none_or(|h| h.len() == 6)));
    let a = last.unwrap();
    insta::assert_yaml_snapshot!("pattern_after_episode", (triggers, pattern));
    insta::assert_yaml_snapshot!("last_actions", (round4(&a.actions), round4(&a.normalized)));
}
