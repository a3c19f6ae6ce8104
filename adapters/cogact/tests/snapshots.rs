//! insta snapshots: the model summaries, the prompt token ids, the pruning pattern after a
//! fixed synthetic episode and the actions rounded to 1e-4 (portable kernels) — a numeric
//! drift shows up as a diff.

mod common;

use ecovla_core::model::Policy;
use ecovla_episode::{Phase, PhaseKind, SyntheticConfig, SyntheticEpisode};

use common::*;

fn round4(v: &[f32]) -> Vec<f64> {
    v.iter()
        .map(|&x| ((x as f64) * 1e4).round() / 1e4)
        .collect()
}

#[test]
fn fixture_model_summary() {
    let cfg = config(Some(&release()), "", "");
    let p = ecovla_cogact::build_cogact_policy(&cfg, cpu()).unwrap();
    let mut s = p.summary();
    s.description = s
        .description
        .replace(&fixtures().display().to_string(), "<fixtures>");
    insta::assert_yaml_snapshot!(s);
}

#[test]
fn demo_model_summary() {
    let p = ecovla_cogact::build_cogact_policy(&config(None, "", ""), cpu()).unwrap();
    insta::assert_yaml_snapshot!(p.summary());
}

#[test]
fn prompt_token_ids() {
    let cfg = config(Some(&release()), "", "");
    let (mut backbone, _) = ecovla_cogact::load_model(&cfg, &cpu()).unwrap();
    let mut out = Vec::new();
    for obs in observations() {
        let o = read_observation(&obs);
        let ids = backbone.token_ids(&o.prompt).unwrap();
        assert_eq!(ids[0], 1, "BOS from the post-processor");
        assert_eq!(ids[ids.len() - 1], 2, "</s>, the cognition token");
        out.push((o.prompt.clone(), ids));
    }
    insta::assert_yaml_snapshot!(out);
}

fn small_episode() -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(3);
    c.cameras = 1;
    c.width = 96;
    c.height = 96;
    c.phases = vec![
        Phase {
            kind: PhaseKind::Still,
            steps: 5,
        },
        Phase {
            kind: PhaseKind::Cut,
            steps: 4,
        },
        Phase {
            kind: PhaseKind::SlowDrift,
            steps: 5,
        },
    ];
    SyntheticEpisode::new(c)
}

const EAP: &str = "[pruning]\nmethod = \"eap\"\nratio = 0.25\nchannel_multiple = 1\n[pruning.eap]\nsensitivity = 30\nwindow = 4\n[orchestration]\nmode = \"interleaved\"";

#[test]
fn pruning_pattern_and_actions_after_a_synthetic_episode() {
    let cfg = config(None, "", EAP);
    let mut p = ecovla_cogact::build_cogact_policy(&cfg, portable_cpu()).unwrap();
    let e = small_episode();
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
    let a = last.unwrap();
    insta::assert_yaml_snapshot!("pattern_after_episode", (triggers, pattern));
    insta::assert_yaml_snapshot!("last_actions", (round4(&a.actions), round4(&a.normalized)));
}
