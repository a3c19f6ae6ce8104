//! FastV on OpenVLA-OFT: R = 0 is the dense model bit for bit (the action slice is found
//! by position); R = 0.5 with EAP keeps half of each step's 512 patch tokens, never BOS,
//! proprio, prompt or action positions, costs fewer FLOPs, and every step's kept tokens
//! reach the report and the pruning dump.

mod common;

use ecovla_core::report::PassMode;
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};

use common::*;

fn episode() -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(4);
    c.width = 64;
    c.height = 64;
    c.phases.truncate(2);
    c.phases[0].steps = 3;
    c.phases[1].steps = 3;
    SyntheticEpisode::new(c)
}

fn run(extra: &str) -> Vec<ecovla_core::model::StepOutput> {
    let mut p = ecovla_openvla_oft::build_policy(&config(None, extra), cpu()).unwrap();
    let e = episode();
    (0..e.len()).map(|t| p.step(&e.frame(t)).unwrap()).collect()
}

const EAP: &str = "[pruning]\nmethod = \"eap\"\nratio = 0.25\nchannel_multiple = 1\n[pruning.eap]\nsensitivity = 5\nwindow = 32";

#[test]
fn fastv_keeping_every_token_is_the_dense_model_bit_for_bit() {
    let dense = run("[pruning]\nmethod = \"none\"");
    let all = run("[tokens]\nmethod = \"fastv\"\n[tokens.fastv]\nlayer = 1\nratio = 0.0");
    for (d, a) in dense.iter().zip(&all) {
        assert_eq!(d.actions, a.actions);
        let t = a.report.tokens.as_ref().expect("a token report");
        assert_eq!((t.visual, t.kept, t.layer), (512, 512, 1));
        assert_eq!(t.kept_positions, (1..513).collect::<Vec<_>>());
    }
}

#[test]
fn fastv_with_eap_keeps_half_the_patches_per_step_and_costs_fewer_flops() {
    let extra =
        format!("{EAP}\n[tokens]\nmethod = \"fastv\"\n[tokens.fastv]\nlayer = 1\nratio = 0.5");
    let dense = run("[pruning]\nmethod = \"none\"");
    let both = run(&extra);
    let eap = run(EAP);
    for (t, ((b, d), e)) in both.iter().zip(&dense).zip(&eap).enumerate() {
        let k = b.report.tokens.as_ref().expect("every step reduces tokens");
        assert_eq!((k.visual, k.kept), (512, 256), "step {t}");
        assert_eq!(k.kept_per_camera.iter().sum::<usize>(), 256);
        assert!(k.kept_positions.iter().all(|p| (1..513).contains(p)));
        assert!(k.kept_positions.windows(2).all(|w| w[0] < w[1]));
        // Fewer FLOPs than the same channel pass on every token; the same dense reference.
        assert!(b.report.flops < e.report.flops, "step {t}");
        assert_eq!(b.report.flops_detail.dense_total, d.report.flops);
        assert_eq!(
            b.report.mode, e.report.mode,
            "the trigger does not see the tokens"
        );
        assert!(b.actions.actions.iter().all(|v| v.is_finite()));
    }
    assert_ne!(
        both[0].actions, dense[0].actions,
        "dropping half the patches shows"
    );
}

#[test]
fn the_pruning_dump_holds_every_steps_kept_tokens() {
    let extra = format!("{EAP}\n[tokens]\nmethod = \"fastv\"");
    let mut p = ecovla_openvla_oft::build_policy(&config(None, &extra), cpu()).unwrap();
    p.set_recording(true);
    let e = episode();
    let kept: Vec<Vec<usize>> = (0..e.len())
        .map(|t| {
            let out = p.step(&e.frame(t)).unwrap();
            out.report.tokens.unwrap().kept_positions
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dump.safetensors");
    p.write_pruning_dump(&path).unwrap();
    let ckpt = ecovla_checkpoint::Checkpoint::open(&path).unwrap();
    for (t, want) in kept.iter().enumerate() {
        let got = ckpt.get(&format!("step{t}.tokens.kept")).unwrap();
        let got: Vec<usize> = got
            .to_i64_vec()
            .unwrap()
            .iter()
            .map(|&p| p as usize)
            .collect();
        assert_eq!(&got, want, "step {t}");
    }
}

#[test]
fn a_fastv_layer_beyond_the_llm_is_an_error_naming_the_key() {
    let cfg = config(
        None,
        "[tokens]\nmethod = \"fastv\"\n[tokens.fastv]\nlayer = 40",
    );
    let e = ecovla_openvla_oft::build_policy(&cfg, cpu()).err().unwrap();
    assert!(format!("{e:#}").contains("tokens.fastv.layer"), "{e:#}");
}

#[test]
fn calibration_sums_over_the_tokens_each_layer_runs_on() {
    let calibrate = |extra: &str| {
        let mut p = ecovla_openvla_oft::build_policy(&config(None, extra), cpu()).unwrap();
        let e = episode();
        let (energies, n) = p.calibrate(&mut (0..2).map(|t| e.frame(t))).unwrap();
        assert_eq!(n, 2);
        (energies, p.blocks().to_vec())
    };
    let (all, blocks) = calibrate(EAP);
    let (reduced, _) = calibrate(&format!(
        "{EAP}\n[tokens]\nmethod = \"fastv\"\n[tokens.fastv]\nlayer = 1"
    ));
    for (b, block) in blocks.iter().enumerate() {
        let (x, y): (f32, f32) = (all.block(b).iter().sum(), reduced.block(b).iter().sum());
        if block.layer < 1 {
            assert_eq!(
                all.block(b),
                reduced.block(b),
                "layer 0 runs on every token"
            );
        } else {
            assert!(y < x, "block {b}: {y} over the kept tokens, {x} over all");
        }
    }
}

const VLA_CACHE: &str = "[tokens]\nmethod = \"vla-cache\"\n[tokens.vla-cache]\nlocations = [1, 2]\nattention_layer = 3\nsimilarity = 0.99\nrelevant_top_k = 20";

#[test]
fn vla_cache_reuses_static_patches_after_the_first_step_and_costs_fewer_flops() {
    let dense = run("[pruning]\nmethod = \"none\"");
    let cached = run(VLA_CACHE);
    for (t, (c, d)) in cached.iter().zip(&dense).enumerate() {
        let k = c
            .report
            .tokens
            .as_ref()
            .expect("every step reports its tokens");
        assert_eq!((k.visual, k.layer), (512, 2), "step {t}");
        assert!(k.kept_positions.iter().all(|p| (1..513).contains(p)));
        assert!(c.actions.actions.iter().all(|v| v.is_finite()));
        if t == 0 {
            // Nothing to compare with: every token is computed, as in the dense model.
            assert_eq!(k.kept, 512);
            assert_eq!(c.actions, d.actions);
            // The text rows' attention maps are the only extra work.
            assert!(c.report.flops > d.report.flops, "step {t}");
        } else {
            // The still phase: each camera keeps its relevant patches at least.
            assert!(k.kept < 512 && k.kept >= 2 * 20, "step {t}: {}", k.kept);
            assert!(c.report.flops < d.report.flops, "step {t}");
        }
    }
}

#[test]
fn vla_cache_with_eap_reuses_only_a_cache_that_holds_the_steps_heads() {
    let both = run(&format!("{EAP}\n{VLA_CACHE}"));
    let (mut from_dense, mut lacking) = (0, 0);
    for (t, w) in both.windows(2).enumerate() {
        let (before, after) = (&w[0].report, &w[1].report);
        let kept = after.tokens.as_ref().unwrap().kept;
        let same =
            before.mode == after.mode && before.pattern_generation == after.pattern_generation;
        if before.mode == PassMode::Dense && after.mode == PassMode::Sparse {
            // The dense pass's keys hold every head: the sparse step takes its heads'.
            assert!(
                kept < 512,
                "step {}: a dense cache serves a sparse step",
                t + 1
            );
            from_dense += 1;
        } else if !same {
            assert_eq!(kept, 512, "step {}: the cache lacks pruned heads", t + 1);
            lacking += 1;
        }
    }
    // The first step is dense (the trigger fires), the next sparse; a later trigger's dense
    // step follows sparse ones.
    assert!(
        from_dense >= 1 && lacking >= 1,
        "{from_dense} and {lacking}"
    );
}

#[test]
fn vla_cache_locations_beyond_the_llm_are_an_error_naming_the_key() {
    let cfg = config(None, "[tokens]\nmethod = \"vla-cache\"");
    let e = ecovla_openvla_oft::build_policy(&cfg, cpu()).err().unwrap();
    assert!(
        format!("{e:#}").contains("tokens.vla-cache.locations"),
        "{e:#}"
    );
}
