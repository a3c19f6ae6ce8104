//! FastV on π0.5: the prefix drops image tokens after layer K − 1 and the expert reads the
//! shortened K/V caches from layer K on. R = 0 is the dense model bit for bit, in both
//! prefix layouts; R = 0.5 keeps half the image tokens, costs fewer FLOPs in the prefix and
//! in the expert (which attends fewer keys), and its caches hold the kept tokens only.

use std::path::Path;

use ecovla_core::config::Config;
use ecovla_core::model::{Backbone, LlmPass};
use ecovla_core::observation::RgbImage;
use ecovla_core::tokens::{FastV, TokenMethod, TokenReduction};
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_kernels::Device;
use ecovla_pi05::model::PrefixLayout;

fn config(extra: &str) -> Config {
    let text = format!("[model]\nadapter = \"pi05\"\nseed = 5\n{extra}\n");
    Config::parse(&text, Path::new("fastv.toml")).unwrap()
}

fn episode() -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(6);
    c.width = 96;
    c.height = 80;
    SyntheticEpisode::new(c)
}

fn run(extra: &str) -> Vec<ecovla_core::model::StepOutput> {
    let mut p = ecovla_pi05::build_policy(&config(extra), Device::cpu(Some(2))).unwrap();
    let e = episode();
    (0..3).map(|t| p.step(&e.frame(t)).unwrap()).collect()
}

const FASTV: &str = "[tokens]\nmethod = \"fastv\"\n[tokens.fastv]\nlayer = 1";

#[test]
fn fastv_keeping_every_token_is_the_dense_model_bit_for_bit() {
    let dense = run("");
    let all = run(&format!("{FASTV}\nratio = 0.0"));
    for (d, a) in dense.iter().zip(&all) {
        assert_eq!(d.actions, a.actions);
        let t = a.report.tokens.as_ref().unwrap();
        assert_eq!(t.kept, t.visual);
    }
}

#[test]
fn fastv_shortens_the_prefix_and_the_caches_the_expert_reads() {
    let dense = run("");
    let half = run(&format!("{FASTV}\nratio = 0.5"));
    for (d, h) in dense.iter().zip(&half) {
        let t = h.report.tokens.as_ref().unwrap();
        assert_eq!(t.kept, t.visual - t.visual / 2);
        let (fd, fh) = (&d.report.flops_detail, &h.report.flops_detail);
        assert!(fh.llm < fd.llm && fh.expert < fd.expert, "{fh:?} vs {fd:?}");
        assert_eq!(fh.dense_total, d.report.flops);
        assert!(h.actions.actions.iter().all(|v| v.is_finite()));
    }
    assert_ne!(half[0].actions, dense[0].actions);
}

/// In both layouts R = 0 gives the dense caches, and R = 0.5 shortens the caches from
/// layer K on; the Padded layout ranks by the last *valid* position (not text padding) and
/// carries the kept tokens' validity to the expert.
#[test]
fn the_padded_layout_ranks_by_the_last_valid_position() {
    let cfg = config("");
    let device = Device::cpu(Some(2));
    let (mut backbone, _) = ecovla_pi05::load_model(&cfg, &device).unwrap();
    let obs = episode().frame(0);
    for layout in [PrefixLayout::Compact, PrefixLayout::Padded] {
        backbone.layout = layout;
        let p = backbone.prepare(&obs).unwrap();
        let visual = backbone.visual_tokens(&p).unwrap();
        let seq = p.projected.view().row_count()
            + match layout {
                PrefixLayout::Compact => p.tokens.n_valid(),
                PrefixLayout::Padded => p.tokens.ids.len(),
            };
        let query = visual.query(seq);
        match layout {
            PrefixLayout::Compact => assert_eq!(query, seq - 1),
            PrefixLayout::Padded => {
                assert!(query < seq - 1, "the text is padded");
                assert!(p.tokens.valid[query - p.projected.view().row_count()]);
            }
        }
        let fastv = |ratio| TokenMethod::FastV(FastV { layer: 1, ratio });
        let mut all = TokenReduction::new(fastv(0.0), visual.clone());
        let full = backbone
            .forward_tokens(&p, LlmPass::Dense, &mut all)
            .unwrap();
        let dense = backbone.forward(&p, LlmPass::Dense).unwrap();
        for ((a, b), l) in full.layers.iter().zip(&dense.layers).zip(0..) {
            assert_eq!(
                a.0.to_f32_vec().unwrap(),
                b.0.to_f32_vec().unwrap(),
                "{layout:?} k{l}"
            );
        }
        let mut half = TokenReduction::new(fastv(0.5), visual);
        let cache = backbone
            .forward_tokens(&p, LlmPass::Dense, &mut half)
            .unwrap();
        let k = half.kept().unwrap();
        assert_eq!(cache.tokens_at(0), seq);
        assert_eq!(cache.tokens_at(1), k.positions.len());
        match layout {
            PrefixLayout::Compact => assert!(cache.key_valid_at(1).is_none()),
            PrefixLayout::Padded => {
                assert_eq!(cache.key_valid_at(1).unwrap().len(), k.positions.len())
            }
        }
    }
}

/// With a masked camera, the Padded layout declares only the present cameras' tokens, so
/// both layouts rank the same tokens and keep as many of each camera's, and their caches
/// hold the same number of valid keys from layer K on.
#[test]
fn both_layouts_keep_the_same_tokens_of_the_present_cameras() {
    let cfg = config("");
    let device = Device::cpu(Some(2));
    let (mut backbone, _) = ecovla_pi05::load_model(&cfg, &device).unwrap();
    let mut obs = episode().frame(0);
    obs.images[1] = RgbImage {
        width: 0,
        height: 0,
        data: vec![],
    };
    let mut kept = Vec::new();
    for layout in [PrefixLayout::Compact, PrefixLayout::Padded] {
        backbone.layout = layout;
        let p = backbone.prepare(&obs).unwrap();
        let visual = backbone.visual_tokens(&p).unwrap();
        assert_eq!(visual.count(), 256, "{layout:?}: one present camera");
        let method = TokenMethod::FastV(FastV {
            layer: 1,
            ratio: 0.5,
        });
        let mut tokens = TokenReduction::new(method, visual);
        let cache = backbone
            .forward_tokens(&p, LlmPass::Dense, &mut tokens)
            .unwrap();
        let k = tokens.kept().unwrap().clone();
        let valid_keys = cache
            .key_valid_at(1)
            .map_or(cache.tokens_at(1), |kv| kv.iter().filter(|v| **v).count());
        // The kept patches, relative to their camera's first position.
        let start = k.cameras[0].start;
        let rel: Vec<usize> = k.visual.iter().map(|p| p - start).collect();
        kept.push((k.kept_per_camera(), valid_keys, rel));
    }
    assert_eq!(kept[0], kept[1]);
}

const VLA_CACHE: &str = "[tokens]\nmethod = \"vla-cache\"\n[tokens.vla-cache]\nlocations = [1]\nattention_layer = 1\nsimilarity = 0.99\nrelevant_top_k = 20";

/// The demo's towers at four layers rather than two: the dense prefix computes only the keys
/// and values of its last layer, while VLA-Cache also computes its text rows' attention
/// there, so the reuse pays for its maps only with layers to spare after its cut (as in the
/// real 18-layer prefix).
const FOUR_LAYERS: &str = "[model.demo.llm]\nhidden = 64\nlayers = 4\nheads = 8\nkv_heads = 1\nhead_dim = 16\nintermediate = 128\n[model.demo.expert]\nhidden = 32\nlayers = 4\nheads = 8\nkv_heads = 1\nhead_dim = 16\nintermediate = 64";

#[test]
fn vla_cache_reuses_static_image_tokens_and_the_expert_reads_the_whole_prefix() {
    let dense = run(FOUR_LAYERS);
    let cached = run(&format!("{FOUR_LAYERS}\n{VLA_CACHE}"));
    for (t, (c, d)) in cached.iter().zip(&dense).enumerate() {
        let k = c
            .report
            .tokens
            .as_ref()
            .expect("every step reports its tokens");
        assert_eq!(k.layer, 1);
        if t == 0 {
            // No frame before: every token is computed, the dense model's actions.
            assert_eq!(k.kept, k.visual);
            assert_eq!(c.actions, d.actions);
        } else {
            assert!(
                k.kept < k.visual && k.kept >= 20,
                "step {t}: {} of {}",
                k.kept,
                k.visual
            );
            assert!(
                c.report.flops_detail.llm < d.report.flops_detail.llm,
                "step {t}: {} vs {}",
                c.report.flops_detail.llm,
                d.report.flops_detail.llm
            );
            // The expert attends the whole prefix: its FLOPs are the dense model's.
            assert_eq!(c.report.flops_detail.expert, d.report.flops_detail.expert);
        }
        assert!(c.actions.actions.iter().all(|v| v.is_finite()));
    }
}
