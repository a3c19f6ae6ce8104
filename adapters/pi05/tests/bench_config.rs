//! `configs/bench/pi05-mini.toml` is π0.5-shaped where the benchmark needs it: the prefix
//! LLM's share of a dense step's FLOPs is the full-size model's within ±3 points, on the
//! same sequence (2 cameras at 224 px, the same prompt tokens, 50 actions, 10 steps).

use std::path::Path;

use ecovla_core::config::Config;
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_kernels::Device;
use ecovla_pi05::config::{GemmaSize, Pi05Config};
use ecovla_pi05::model::{expert_flops, prefix_flops, vision_flops};

#[test]
fn the_mini_bench_model_has_the_full_size_prefix_share() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/bench/pi05-mini.toml");
    let mut config = Config::load(&path).unwrap();
    config.pruning.method = ecovla_core::config::PruningMethod::None;
    let mut policy = ecovla_pi05::build_policy(&config, Device::cpu(Some(2))).unwrap();
    let frame = SyntheticEpisode::new(SyntheticConfig::standard(0)).frame(0);
    let f = policy.step(&frame).unwrap().report.flops_detail;
    let mini = f.llm as f64 / (f.vision + f.llm + f.expert) as f64;

    // The full-size model (gemma_2b prefix, gemma_300m expert, So400m) on the same sequence.
    let full = Pi05Config::from_value(
        Path::new("full-size"),
        &serde_json::json!({"type": "pi05", "paligemma_variant": "gemma_2b",
                            "action_expert_variant": "gemma_300m"}),
    )
    .unwrap();
    let summary = policy.summary();
    let dim = |k: &str| summary.dims.iter().find(|(n, _)| n == k).unwrap().1;
    let image_tokens = 2 * dim("patches_per_image");
    // The prompt's token count, recovered exactly from the step's prefix FLOPs with the
    // mini model's own sizes.
    let llm = config.model.demo.as_ref().unwrap().llm.unwrap();
    let mini_prefix = GemmaSize {
        width: llm.hidden,
        depth: llm.layers,
        mlp: llm.intermediate,
        heads: llm.heads,
        head_dim: llm.head_dim(),
    };
    let text = (1..=200)
        .find(|&t| {
            prefix_flops(&mini_prefix, image_tokens, t, None, false, |_| (None, None)) == f.llm
        })
        .expect("the prompt length is recoverable from the step's FLOPs");
    let (v, l, e) = (
        vision_flops(&full, 2),
        prefix_flops(&full.prefix, image_tokens, text, None, false, |_| {
            (None, None)
        }),
        expert_flops(&full.expert, 50, |_| image_tokens + text, 32, 10),
    );
    let full_share = l as f64 / (v + l + e) as f64;
    println!(
        "prefix share: mini {:.1}% vs full {:.1}% ({text} text tokens; full step {:.2} TFLOP)",
        100.0 * mini,
        100.0 * full_share,
        (v + l + e) as f64 / 1e12
    );
    assert!(
        (mini - full_share).abs() <= 0.03,
        "mini {mini:.3} vs full {full_share:.3}"
    );
}
