//! The built-in demo checkpoint: deterministic random weights from `model.seed`, written in
//! the real layout (`config.json` + `model.safetensors`) to a temporary directory and then
//! loaded through the same [`crate::model::load`] as a user's checkpoint — so the demo
//! exercises the real loading path.
//!
//! Every tensor is seeded by `seed ⊕ hash(name)`, so values do not depend on the order in
//! which tensors are created. Linear weights are `U(-1, 1)·√(3 / fan_in)` (unit gain), norm
//! weights `1 + 0.1·U(-1, 1)`, biases and embeddings small.

use std::collections::HashMap;
use std::path::Path;

use ecovla_core::model::ModelError;
use ecovla_nn::sampling::SplitMix64;

use crate::model::ExampleConfig;

/// The demo's dimensions.
pub const DEMO_CONFIG: ExampleConfig = ExampleConfig {
    cameras: 2,
    image_size: 32,
    patch_size: 8,
    vision_hidden: 32,
    vision_heads: 2,
    vision_intermediate: 64,
    hidden: 32,
    heads: 4,
    intermediate: 64,
    layers: 2,
    state_dim: 8,
    head_hidden: 64,
    horizon: 4,
    action_dim: 7,
    max_prompt_bytes: 48,
    rms_eps: 1e-5,
    rope_theta: 10000.0,
};

/// splitmix64 over `seed ⊕ fnv1a(name)`, mapped to `U(-1, 1)`.
fn uniform(seed: u64, name: &str, n: usize) -> Vec<f32> {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in name.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    let mut rng = SplitMix64(seed ^ h);
    (0..n)
        .map(|_| ((rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0)
        .collect()
}

/// The demo's tensors: name, shape, values.
pub fn demo_tensors(cfg: &ExampleConfig, seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let mut out = Vec::new();
    let mut push = |name: String, shape: Vec<usize>, kind: Init| {
        let n = shape.iter().product();
        let u = uniform(seed, &name, n);
        let v = match kind {
            Init::Linear(fan_in) => {
                let a = (3.0 / fan_in as f32).sqrt();
                u.iter().map(|x| x * a).collect()
            }
            Init::Norm => u.iter().map(|x| 1.0 + 0.1 * x).collect(),
            Init::Small(a) => u.iter().map(|x| x * a).collect(),
            Init::Positive => u.iter().map(|x| 1.0 + 0.5 * x).collect(),
        };
        out.push((name, shape, v));
    };
    let (v, d, p) = (cfg.vision_hidden, cfg.hidden, cfg.patch_size);
    let t = (cfg.image_size / p).pow(2);
    push(
        "vision.patch_embed.weight".into(),
        vec![v, 3, p, p],
        Init::Linear(3 * p * p),
    );
    push("vision.patch_embed.bias".into(), vec![v], Init::Small(0.02));
    push("vision.pos_embed".into(), vec![1, t, v], Init::Small(0.5));
    let mut layer = |prefix: &str, w: usize, inter: usize| {
        push(
            format!("{prefix}.input_layernorm.weight"),
            vec![w],
            Init::Norm,
        );
        push(
            format!("{prefix}.post_attention_layernorm.weight"),
            vec![w],
            Init::Norm,
        );
        for q in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            push(
                format!("{prefix}.self_attn.{q}.weight"),
                vec![w, w],
                Init::Linear(w),
            );
        }
        push(
            format!("{prefix}.mlp.gate_proj.weight"),
            vec![inter, w],
            Init::Linear(w),
        );
        push(
            format!("{prefix}.mlp.up_proj.weight"),
            vec![inter, w],
            Init::Linear(w),
        );
        push(
            format!("{prefix}.mlp.down_proj.weight"),
            vec![w, inter],
            Init::Linear(inter),
        );
    };
    layer("vision.encoder.layers.0", v, cfg.vision_intermediate);
    for l in 0..cfg.layers {
        layer(&format!("llm.layers.{l}"), d, cfg.intermediate);
    }
    push("projector.weight".into(), vec![d, v], Init::Linear(v));
    push("projector.bias".into(), vec![d], Init::Small(0.02));
    push(
        "state_proj.weight".into(),
        vec![d, cfg.state_dim],
        Init::Linear(cfg.state_dim),
    );
    push("state_proj.bias".into(), vec![d], Init::Small(0.02));
    push(
        "llm.embed_tokens.weight".into(),
        vec![256, d],
        Init::Small(1.0),
    );
    push("llm.action_query".into(), vec![d], Init::Small(1.0));
    push("llm.norm.weight".into(), vec![d], Init::Norm);
    push(
        "action_head.fc1.weight".into(),
        vec![cfg.head_hidden, d],
        Init::Linear(d),
    );
    push(
        "action_head.fc1.bias".into(),
        vec![cfg.head_hidden],
        Init::Small(0.02),
    );
    let out_n = cfg.horizon * cfg.action_dim;
    push(
        "action_head.fc2.weight".into(),
        vec![out_n, cfg.head_hidden],
        Init::Linear(cfg.head_hidden),
    );
    push(
        "action_head.fc2.bias".into(),
        vec![out_n],
        Init::Small(0.02),
    );
    push(
        "action_stats.scale".into(),
        vec![cfg.action_dim],
        Init::Positive,
    );
    push(
        "action_stats.offset".into(),
        vec![cfg.action_dim],
        Init::Small(0.1),
    );
    out
}

enum Init {
    Linear(usize),
    Norm,
    Small(f32),
    Positive,
}

/// Writes `config.json` and `model.safetensors` of `cfg` with weights from `seed` to `dir`.
pub fn write_checkpoint(dir: &Path, cfg: &ExampleConfig, seed: u64) -> Result<(), ModelError> {
    let io = |path: &Path, e: &dyn std::fmt::Display| ModelError::Input {
        what: "demo checkpoint".into(),
        expected: format!("{} written", path.display()),
        found: e.to_string(),
    };
    let cfg_path = dir.join("config.json");
    let json = serde_json::to_string_pretty(cfg).map_err(|e| io(&cfg_path, &e))?;
    std::fs::write(&cfg_path, json + "\n").map_err(|e| io(&cfg_path, &e))?;
    let tensors = demo_tensors(cfg, seed);
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(n, s, v)| (n, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let path = dir.join("model.safetensors");
    let views = bytes
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| io(&path, &e))?;
    safetensors::tensor::serialize_to_file(views, None::<HashMap<String, String>>, &path)
        .map_err(|e| io(&path, &e))?;
    Ok(())
}

/// The demo checkpoint of `seed` in a fresh temporary directory.
pub fn write_demo(seed: u64) -> Result<tempfile::TempDir, ModelError> {
    let dir = tempfile::Builder::new()
        .prefix("ecovla-example-demo-")
        .tempdir()
        .map_err(|e| ModelError::Input {
            what: "demo checkpoint".into(),
            expected: "a temporary directory".into(),
            found: e.to_string(),
        })?;
    write_checkpoint(dir.path(), &DEMO_CONFIG, seed)?;
    Ok(dir)
}
