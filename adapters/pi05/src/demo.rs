//! The built-in demo: with no `model.path`, a deterministic random-weight tiny π0.5
//! generated from `model.seed` in the real layout — `model.safetensors` with the
//! openpi / LeRobot tensor names (only the tied `lm_head`, as `lerobot/pi05_base`; the unused
//! expert `lm_head` included), a LeRobot-style `config.json` with the `ecovla_sizes`
//! extension, a PaliGemma-shaped `tokenizer.json` and an openpi `norm_stats.json`.
//!
//! `[model.demo]` sizes: `vision` the SigLIP tower (`head_dim` ignored), `llm` the Gemma prefix,
//! `expert` the Gemma expert (one K/V head each; the two Gemma towers must share layers,
//! heads and head_dim, as the real model's joint attention requires).
//!
//! Initialization (`docs/architectures.md#reference-fixtures`): linear weights `N(0,1)/√fan_in` with std 0.25
//! for `time_mlp_in/out` and every adaRMS `dense`; Gemma norm weights 1.0 (gain 2);
//! LayerNorm weights `1 + 0.1·N`, biases `0.02·N`; position embeddings `0.02·N`; token
//! embeddings `N(0,1)/√width` (unit scale after the √width factor). Each tensor is seeded by
//! `seed ⊕ FNV(name)` and rounded to bf16.

use std::collections::HashMap;
use std::path::Path;

use ecovla_checkpoint::write_safetensors;
use ecovla_core::config::DemoConfig;
use ecovla_kernels::tensor::Tensor;
use ecovla_nn::sampling::SplitMix64;
use serde_json::json;

use crate::checkpoint::{
    Pi05Checkpoint, CONFIG_FILE, EXPERT, MODEL_FILE, NORM_STATS_FILE, PALIGEMMA, TOKENIZER_FILE,
};
use crate::config::{GemmaSize, VisionSize};
use crate::error::Pi05Error;

/// Sizes of the demo model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DemoDims {
    pub vision: VisionSize,
    pub prefix: GemmaSize,
    pub expert: GemmaSize,
    pub vocab: usize,
    pub chunk: usize,
    pub model_action_dim: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub cameras: usize,
}

/// A small LeRobot-compatible size (SigLIP 32×2, prefix 64×2, expert 32×2, 8/1 heads of 16).
pub const DEMO_DIMS: DemoDims = DemoDims {
    vision: VisionSize {
        hidden: 32,
        layers: 2,
        heads: 4,
        intermediate: 64,
    },
    prefix: GemmaSize {
        width: 64,
        depth: 2,
        mlp: 128,
        heads: 8,
        head_dim: 16,
    },
    expert: GemmaSize {
        width: 32,
        depth: 2,
        mlp: 64,
        heads: 8,
        head_dim: 16,
    },
    vocab: 1024,
    chunk: 50,
    model_action_dim: 32,
    action_dim: 7,
    state_dim: 8,
    cameras: 2,
};

const PATCH: usize = 14;
const IMAGE: usize = 224;

fn fnv(seed: u64, name: &str) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    seed ^ h
}

struct Set {
    seed: u64,
    t: Vec<(String, Tensor)>,
}

impl Set {
    /// `offset + std·N(0,1)`, bf16-rounded.
    fn add(&mut self, name: &str, shape: &[usize], std: f64, offset: f64) {
        let mut r = SplitMix64(fnv(self.seed, name));
        let v: Vec<f32> = (0..shape.iter().product::<usize>())
            .map(|_| half::bf16::from_f64(offset + std * r.standard_normal()).to_f32())
            .collect();
        self.t.push((
            name.to_string(),
            Tensor::from_f32(shape.to_vec(), &v).expect("shape matches"),
        ));
    }
    fn linear(&mut self, p: &str, out: usize, inp: usize, bias: bool, std: Option<f64>) {
        let s = std.unwrap_or(1.0 / (inp as f64).sqrt());
        self.add(&format!("{p}.weight"), &[out, inp], s, 0.0);
        if bias {
            self.add(&format!("{p}.bias"), &[out], 0.02, 0.0);
        }
    }
    fn layer_norm(&mut self, p: &str, d: usize) {
        self.add(&format!("{p}.weight"), &[d], 0.1, 1.0);
        self.add(&format!("{p}.bias"), &[d], 0.02, 0.0);
    }
    fn gemma_attn_mlp(&mut self, p: &str, g: &GemmaSize) {
        let (w, q) = (g.width, g.heads * g.head_dim);
        self.linear(&format!("{p}.self_attn.q_proj"), q, w, false, None);
        self.linear(&format!("{p}.self_attn.k_proj"), g.head_dim, w, false, None);
        self.linear(&format!("{p}.self_attn.v_proj"), g.head_dim, w, false, None);
        self.linear(&format!("{p}.self_attn.o_proj"), w, q, false, None);
        self.linear(&format!("{p}.mlp.gate_proj"), g.mlp, w, false, None);
        self.linear(&format!("{p}.mlp.up_proj"), g.mlp, w, false, None);
        self.linear(&format!("{p}.mlp.down_proj"), w, g.mlp, false, None);
    }
}

/// Whole words of the demo vocabulary (with a leading `▁`, except `Task`, which starts the
/// prompt).
const WORDS: &[&str] = &[
    "State", "Action", "pick", "up", "the", "black", "bowl", "and", "place", "it", "on", "plate",
    "put", "in", "basket", "open", "top", "drawer", "of", "cabinet", "turn", "stove", "push", "a",
    "red", "block",
];

/// A PaliGemma-shaped `tokenizer.json`: `<pad>`=0, `<eos>`=1, `<bos>`=2, `<unk>`=3,
/// `<mask>`=4, the 256 byte tokens, `▁`, printable ASCII (digits never merged), whole-word
/// merges with `▁` as a word prefix, filler up to `vocab`; normalizer `" "→"▁"`, BPE with
/// byte fallback, `<bos> $A`.
pub fn demo_tokenizer_json(vocab_rows: usize) -> serde_json::Value {
    let mut vocab = serde_json::Map::new();
    let push = |t: String, v: &mut serde_json::Map<String, serde_json::Value>| {
        let id = v.len();
        v.entry(t).or_insert(json!(id));
    };
    for s in ["<pad>", "<eos>", "<bos>", "<unk>", "<mask>"] {
        push(s.into(), &mut vocab);
    }
    for b in 0..=255u8 {
        push(format!("<0x{b:02X}>"), &mut vocab);
    }
    push("\u{2581}".into(), &mut vocab);
    for c in 33u8..=126 {
        push((c as char).to_string(), &mut vocab);
    }
    let mut merges = Vec::new();
    let words = std::iter::once(("Task".to_string(), false))
        .chain(WORDS.iter().map(|w| (w.to_string(), true)));
    for (w, prefix) in words {
        let mut parts: Vec<String> = w.chars().map(String::from).collect();
        if prefix {
            parts.insert(0, "\u{2581}".into());
        }
        let mut acc = parts[0].clone();
        for p in &parts[1..] {
            let next = format!("{acc}{p}");
            if !vocab.contains_key(&next) {
                merges.push(json!([acc, p]));
                push(next.clone(), &mut vocab);
            }
            acc = next;
        }
    }
    let mut i = 0;
    while vocab.len() < vocab_rows {
        push(format!("<unused{i}>"), &mut vocab);
        i += 1;
    }
    let special = |id: usize, c: &str| {
        json!({"id": id, "content": c, "single_word": false, "lstrip": false, "rstrip": false,
               "normalized": false, "special": true})
    };
    json!({
        "version": "1.0", "truncation": null, "padding": null,
        "added_tokens": [special(0, "<pad>"), special(1, "<eos>"), special(2, "<bos>"),
                         special(3, "<unk>"), special(4, "<mask>")],
        "normalizer": {"type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"},
        "pre_tokenizer": null,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<bos>": {"id": "<bos>", "ids": [2], "tokens": ["<bos>"]}}
        },
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "\u{2581}"}, "content": " "},
            {"type": "ByteFallback"}, {"type": "Fuse"}]},
        "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
                  "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": true,
                  "ignore_merges": false, "vocab": vocab, "merges": merges}
    })
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), Pi05Error> {
    std::fs::write(
        path,
        serde_json::to_string_pretty(v).expect("JSON serializes"),
    )
    .map_err(|e| Pi05Error::io(path, e))
}

/// The model tensors of `d` (real names, no `model.` prefix).
fn tensors(seed: u64, d: &DemoDims) -> Vec<(String, Tensor)> {
    let mut s = Set {
        seed,
        t: Vec::new(),
    };
    let v = d.vision;
    let vt = format!("{PALIGEMMA}.model.vision_tower.vision_model");
    s.add(
        &format!("{vt}.embeddings.patch_embedding.weight"),
        &[v.hidden, 3, PATCH, PATCH],
        1.0 / ((3 * PATCH * PATCH) as f64).sqrt(),
        0.0,
    );
    s.add(
        &format!("{vt}.embeddings.patch_embedding.bias"),
        &[v.hidden],
        0.02,
        0.0,
    );
    s.add(
        &format!("{vt}.embeddings.position_embedding.weight"),
        &[(IMAGE / PATCH).pow(2), v.hidden],
        0.02,
        0.0,
    );
    for l in 0..v.layers {
        let p = format!("{vt}.encoder.layers.{l}");
        s.layer_norm(&format!("{p}.layer_norm1"), v.hidden);
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            s.linear(
                &format!("{p}.self_attn.{n}"),
                v.hidden,
                v.hidden,
                true,
                None,
            );
        }
        s.layer_norm(&format!("{p}.layer_norm2"), v.hidden);
        s.linear(
            &format!("{p}.mlp.fc1"),
            v.intermediate,
            v.hidden,
            true,
            None,
        );
        s.linear(
            &format!("{p}.mlp.fc2"),
            v.hidden,
            v.intermediate,
            true,
            None,
        );
    }
    s.layer_norm(&format!("{vt}.post_layernorm"), v.hidden);
    let g = d.prefix;
    s.linear(
        &format!("{PALIGEMMA}.model.multi_modal_projector.linear"),
        g.width,
        v.hidden,
        true,
        None,
    );
    for l in 0..g.depth {
        let p = format!("{PALIGEMMA}.model.language_model.layers.{l}");
        s.gemma_attn_mlp(&p, &g);
        s.add(&format!("{p}.input_layernorm.weight"), &[g.width], 0.0, 1.0);
        s.add(
            &format!("{p}.post_attention_layernorm.weight"),
            &[g.width],
            0.0,
            1.0,
        );
    }
    s.add(
        &format!("{PALIGEMMA}.model.language_model.norm.weight"),
        &[g.width],
        0.0,
        1.0,
    );
    s.add(
        &format!("{PALIGEMMA}.lm_head.weight"),
        &[d.vocab, g.width],
        1.0 / (g.width as f64).sqrt(),
        0.0,
    );
    let e = d.expert;
    for l in 0..e.depth {
        let p = format!("{EXPERT}.layers.{l}");
        s.gemma_attn_mlp(&p, &e);
        for n in ["input_layernorm", "post_attention_layernorm"] {
            s.linear(
                &format!("{p}.{n}.dense"),
                3 * e.width,
                e.width,
                true,
                Some(0.25),
            );
        }
    }
    s.linear(
        &format!("{EXPERT}.norm.dense"),
        3 * e.width,
        e.width,
        true,
        Some(0.25),
    );
    s.add(
        "paligemma_with_expert.gemma_expert.lm_head.weight",
        &[d.vocab, e.width],
        0.02,
        0.0,
    );
    s.linear("action_in_proj", e.width, d.model_action_dim, true, None);
    s.linear("action_out_proj", d.model_action_dim, e.width, true, None);
    s.linear("time_mlp_in", e.width, e.width, true, Some(0.25));
    s.linear("time_mlp_out", e.width, e.width, true, Some(0.25));
    s.t
}

/// Writes the demo checkpoint directory.
pub fn write_demo(dir: &Path, seed: u64, d: &DemoDims) -> Result<(), Pi05Error> {
    let cams = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];
    let mut inputs = serde_json::Map::new();
    for c in cams.iter().take(d.cameras) {
        inputs.insert(
            format!("observation.images.{c}"),
            json!({"type": "VISUAL", "shape": [3, IMAGE, IMAGE]}),
        );
    }
    inputs.insert(
        "observation.state".into(),
        json!({"type": "STATE", "shape": [d.state_dim]}),
    );
    let tower = |g: &GemmaSize| {
        json!({"hidden": g.width, "layers": g.depth, "heads": g.heads,
                                       "intermediate": g.mlp, "head_dim": g.head_dim})
    };
    let config = json!({
        "type": "pi05", "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m",
        "chunk_size": d.chunk, "n_action_steps": d.chunk, "max_state_dim": 32, "max_action_dim": d.model_action_dim,
        "num_inference_steps": 10, "min_period": 4e-3, "max_period": 4.0, "tokenizer_max_length": 200,
        "image_resolution": [IMAGE, IMAGE], "input_features": inputs,
        "output_features": {"action": {"type": "ACTION", "shape": [d.action_dim]}},
        "ecovla_sizes": {"vision": {"hidden": d.vision.hidden, "layers": d.vision.layers,
                                    "heads": d.vision.heads, "intermediate": d.vision.intermediate},
                         "prefix": tower(&d.prefix), "expert": tower(&d.expert), "vocab": d.vocab}
    });
    let mut r = SplitMix64(fnv(seed, "norm_stats"));
    let mut q = |n: usize| {
        let lo: Vec<f64> = (0..n).map(|_| -0.5 - r.uniform()).collect();
        let hi: Vec<f64> = lo.iter().map(|l| l + 1.0 + r.uniform()).collect();
        (lo, hi)
    };
    let (alo, ahi) = q(d.action_dim);
    let (slo, shi) = q(d.state_dim);
    let stats = json!({"norm_stats": {
        "state": {"q01": slo, "q99": shi, "mean": vec![0.0; d.state_dim], "std": vec![1.0; d.state_dim]},
        "actions": {"q01": alo, "q99": ahi, "mean": vec![0.0; d.action_dim], "std": vec![1.0; d.action_dim]}}});
    write_json(&dir.join(CONFIG_FILE), &config)?;
    write_json(&dir.join(TOKENIZER_FILE), &demo_tokenizer_json(d.vocab))?;
    write_json(&dir.join(NORM_STATS_FILE), &stats)?;
    let meta: HashMap<String, String> = [("format".to_string(), "pt".to_string())].into();
    write_safetensors(&dir.join(MODEL_FILE), &tensors(seed, d), meta)?;
    Ok(())
}

/// The demo dims with `[model.demo]` applied.
pub fn dims_from_config(demo: Option<&DemoConfig>) -> Result<DemoDims, Pi05Error> {
    let mut d = DEMO_DIMS;
    let Some(demo) = demo else { return Ok(d) };
    let bad = |key: &str, detail: &str| Pi05Error::key("[model.demo]", key, detail);
    if let Some(v) = &demo.vision {
        if v.hidden % v.heads.max(1) != 0 {
            return Err(bad("vision.heads", "must divide hidden"));
        }
        d.vision = VisionSize {
            hidden: v.hidden,
            layers: v.layers,
            heads: v.heads,
            intermediate: v.intermediate,
        };
    }
    for (key, t, g) in [
        ("llm", &demo.llm, &mut d.prefix),
        ("expert", &demo.expert, &mut d.expert),
    ] {
        if let Some(t) = t {
            if t.kv_heads() != 1 {
                return Err(bad(
                    &format!("{key}.kv_heads"),
                    "π0.5's Gemma towers have one K/V head",
                ));
            }
            *g = GemmaSize {
                width: t.hidden,
                depth: t.layers,
                mlp: t.intermediate,
                heads: t.heads,
                head_dim: t.head_dim(),
            };
        }
    }
    // The robot interface: π0.5 pads state and actions to its 32 model dimensions.
    for (key, v, slot) in [
        ("state_dim", demo.state_dim, &mut d.state_dim),
        ("action_dim", demo.action_dim, &mut d.action_dim),
    ] {
        if let Some(v) = v {
            if v > d.model_action_dim {
                return Err(bad(
                    key,
                    "at most 32 (π0.5's max_state_dim / max_action_dim)",
                ));
            }
            *slot = v;
        }
    }
    if let Some(c) = demo.chunk {
        d.chunk = c;
    }
    if (d.prefix.depth, d.prefix.heads, d.prefix.head_dim)
        != (d.expert.depth, d.expert.heads, d.expert.head_dim)
    {
        return Err(bad(
            "expert",
            "layers, heads and head_dim must equal the llm's",
        ));
    }
    Ok(d)
}

/// The demo checkpoint for `seed` with `dims`, in a private temporary directory.
pub fn demo_checkpoint_with(seed: u64, dims: &DemoDims) -> Result<Pi05Checkpoint, Pi05Error> {
    let dir = tempfile::Builder::new()
        .prefix("ecovla-pi05-demo-")
        .tempdir()
        .map_err(|e| Pi05Error::io(std::env::temp_dir(), e))?;
    write_demo(dir.path(), seed, dims)?;
    let mut ckpt = Pi05Checkpoint::open(dir.path(), None)?;
    ckpt._keep = Some(dir);
    Ok(ckpt)
}
