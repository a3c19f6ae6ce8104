//! Deterministic random-weight checkpoints for the built-in demo models: tensors seeded by
//! `seed ⊕ hash(name)` (values do not depend on creation order), unit-gain initialization
//! (`docs/architectures.md#reference-fixtures`), bf16-representable f32 values written as
//! safetensors, the timm ViT towers of the Prismatic family, and a small Llama-style
//! tokenizer.

use std::collections::HashMap;
use std::path::Path;

use serde_json::json;

use crate::files::LoadError;
use crate::sampling::SplitMix64;

/// Grid of the 224 px, patch-14 towers.
pub const PATCH: usize = 14;
pub const GRID_TOKENS: usize = 256;

pub fn name_seed(seed: u64, name: &str) -> u64 {
    // FNV-1a.
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    seed ^ h
}

/// How a tensor is initialized.
#[derive(Clone, Copy)]
pub enum Init {
    /// `N(0,1)/√fan_in`.
    Linear(usize),
    /// `1 + 0.1·N`.
    NormWeight,
    /// `0.02·N`.
    Small,
    /// `N(0,1)`.
    Unit,
    /// `U(lo, hi)`.
    Uniform(f64, f64),
}

#[derive(Default)]
pub struct TensorSet {
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
}

impl TensorSet {
    pub fn add(&mut self, seed: u64, name: &str, shape: &[usize], init: Init) {
        let n: usize = shape.iter().product();
        let mut rng = SplitMix64(name_seed(seed, name));
        let v = (0..n)
            .map(|_| {
                let x = match init {
                    Init::Linear(fan_in) => rng.standard_normal() / (fan_in as f64).sqrt(),
                    Init::NormWeight => 1.0 + 0.1 * rng.standard_normal(),
                    Init::Small => 0.02 * rng.standard_normal(),
                    Init::Unit => rng.standard_normal(),
                    Init::Uniform(lo, hi) => lo + (hi - lo) * rng.uniform(),
                };
                // bf16-representable, as the real checkpoint is.
                half::bf16::from_f64(x).to_f32()
            })
            .collect();
        self.tensors.push((name.to_string(), shape.to_vec(), v));
    }

    pub fn linear(&mut self, seed: u64, prefix: &str, out: usize, inp: usize, bias: bool) {
        self.add(
            seed,
            &format!("{prefix}.weight"),
            &[out, inp],
            Init::Linear(inp),
        );
        if bias {
            self.add(seed, &format!("{prefix}.bias"), &[out], Init::Small);
        }
    }

    pub fn layer_norm(&mut self, seed: u64, prefix: &str, dim: usize) {
        self.add(seed, &format!("{prefix}.weight"), &[dim], Init::NormWeight);
        self.add(seed, &format!("{prefix}.bias"), &[dim], Init::Small);
    }

    /// Writes every tensor as f32 safetensors (metadata only `{"format": "pt"}`).
    pub fn write(&self, path: &Path) -> Result<(), LoadError> {
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(n, s, v)| {
                (
                    n.clone(),
                    s.clone(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                )
            })
            .collect();
        let views = bytes
            .iter()
            .map(|(n, s, b)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| LoadError::Json {
                file: path.to_path_buf(),
                detail: format!("building the demo tensors: {e}"),
            })?;
        let meta: HashMap<String, String> = [("format".to_string(), "pt".to_string())].into();
        safetensors::tensor::serialize_to_file(views, Some(meta), path).map_err(|e| {
            LoadError::Json {
                file: path.to_path_buf(),
                detail: format!("writing the demo checkpoint: {e}"),
            }
        })
    }
}

/// One timm ViT's tensors under `prefix` (`vision_backbone.featurizer` …): a DINOv2
/// (`dino`: cls + 4 registers, LayerScale stored as `ls{1,2}.{layer_scale}`, HF's
/// `scale_factor` or timm's `gamma`) or a SigLIP tower, `depth` blocks, 224 px, patch 14.
#[allow(clippy::too_many_arguments)]
pub fn vit(
    t: &mut TensorSet,
    seed: u64,
    prefix: &str,
    dim: usize,
    depth: usize,
    mlp: usize,
    dino: bool,
    layer_scale: &str,
) {
    if dino {
        t.add(
            seed,
            &format!("{prefix}.cls_token"),
            &[1, 1, dim],
            Init::Small,
        );
        t.add(
            seed,
            &format!("{prefix}.reg_token"),
            &[1, 4, dim],
            Init::Small,
        );
    }
    t.add(
        seed,
        &format!("{prefix}.pos_embed"),
        &[1, GRID_TOKENS, dim],
        Init::Small,
    );
    t.add(
        seed,
        &format!("{prefix}.patch_embed.proj.weight"),
        &[dim, 3, PATCH, PATCH],
        Init::Linear(3 * PATCH * PATCH),
    );
    t.add(
        seed,
        &format!("{prefix}.patch_embed.proj.bias"),
        &[dim],
        Init::Small,
    );
    for b in 0..depth {
        let p = format!("{prefix}.blocks.{b}");
        t.layer_norm(seed, &format!("{p}.norm1"), dim);
        t.linear(seed, &format!("{p}.attn.qkv"), 3 * dim, dim, true);
        t.linear(seed, &format!("{p}.attn.proj"), dim, dim, true);
        t.layer_norm(seed, &format!("{p}.norm2"), dim);
        t.linear(seed, &format!("{p}.mlp.fc1"), mlp, dim, true);
        t.linear(seed, &format!("{p}.mlp.fc2"), dim, mlp, true);
        if dino {
            t.add(
                seed,
                &format!("{p}.ls1.{layer_scale}"),
                &[dim],
                Init::Uniform(0.2, 1.0),
            );
            t.add(
                seed,
                &format!("{p}.ls2.{layer_scale}"),
                &[dim],
                Init::Uniform(0.2, 1.0),
            );
        }
    }
    t.layer_norm(seed, &format!("{prefix}.norm"), dim);
}

/// Words the demo tokenizer knows whole.
pub const DEMO_WORDS: &[&str] = &[
    "In", "What", "action", "should", "the", "robot", "take", "to", "Out", "pick", "up", "black",
    "bowl", "between", "plate", "and", "ramekin", "place", "it", "on", "put", "red", "block", "in",
    "open", "top", "drawer", "of", "cabinet", "near", "sign", "a", "stove", "turn", "push", "both",
    "box", "basket", "alphabet", "soup", "cream", "cheese", "butter",
];

/// A Llama-style `tokenizer.json` (mimicking SentencePiece): `<unk>`, `<s>`, `</s>`,
/// the 256 byte-fallback tokens, `▁`, the printable ASCII characters and whole-word merges
/// for a small instruction vocabulary, `▁`
/// prepended and spaces replaced by `▁`, BOS added by the post-processor. Returns the JSON
/// and the number of base tokens (`<PAD>`, an added special token when `with_pad` — as
/// OpenVLA ships it; CogACT's loader adds it itself — comes right after them).
pub fn llama_style_tokenizer_json(with_pad: bool) -> (serde_json::Value, usize) {
    let mut vocab = serde_json::Map::new();
    let mut id = 0usize;
    let mut push = |tok: String, vocab: &mut serde_json::Map<String, serde_json::Value>| {
        vocab.insert(tok, json!(id));
        id += 1;
    };
    for s in ["<unk>", "<s>", "</s>"] {
        push(s.to_string(), &mut vocab);
    }
    for b in 0..=255u8 {
        push(format!("<0x{b:02X}>"), &mut vocab);
    }
    push("\u{2581}".to_string(), &mut vocab);
    for c in 33u8..=126 {
        push((c as char).to_string(), &mut vocab);
    }
    // Whole-word merges for the instruction vocabulary of the demo and LIBERO prompts, so
    // the prompt has about as many tokens as with the real tokenizer (S ≈ 605 with two
    // images): each word is built left to right, `▁` first.
    let mut merges: Vec<serde_json::Value> = Vec::new();
    for word in DEMO_WORDS {
        let chars: Vec<String> = if *word == "Out" {
            word.chars().map(String::from).collect()
        } else {
            std::iter::once("\u{2581}".to_string())
                .chain(word.chars().map(String::from))
                .collect()
        };
        let mut acc = chars[0].clone();
        for c in &chars[1..] {
            let next = format!("{acc}{c}");
            if !vocab.contains_key(&next) {
                merges.push(json!([acc, c]));
                push(next.clone(), &mut vocab);
            }
            acc = next;
        }
    }
    let base = vocab.len();
    let special = |id: usize, content: &str| {
        json!({"id": id, "content": content, "single_word": false, "lstrip": false,
               "rstrip": false, "normalized": false, "special": true})
    };
    let mut added = vec![special(0, "<unk>"), special(1, "<s>"), special(2, "</s>")];
    if with_pad {
        added.push(special(base, "<PAD>"));
    }
    let tok = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "Prepend", "prepend": "\u{2581}"},
            {"type": "Replace", "pattern": {"String": " "}, "content": "\u{2581}"}
        ]},
        "pre_tokenizer": null,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<s>", "type_id": 0}},
                       {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<s>", "type_id": 0}},
                     {"Sequence": {"id": "A", "type_id": 0}},
                     {"SpecialToken": {"id": "<s>", "type_id": 1}},
                     {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<s>": {"id": "<s>", "ids": [1], "tokens": ["<s>"]}}
        },
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "\u{2581}"}, "content": " "},
            {"type": "ByteFallback"},
            {"type": "Fuse"},
            {"type": "Strip", "content": " ", "start": 1, "stop": 0}
        ]},
        "model": {
            "type": "BPE", "dropout": null, "unk_token": "<unk>",
            "continuing_subword_prefix": null, "end_of_word_suffix": null,
            "fuse_unk": true, "byte_fallback": true, "ignore_merges": false,
            "vocab": vocab, "merges": merges
        }
    });
    (tok, base)
}

/// A Llama's tensors under `prefix` (the `LlamaModel`, e.g. `language_model.model`):
/// `embed_tokens` (`N(0, 1)`, so prompt tokens are not drowned by the first RMSNorm), every
/// layer's norms and (MHA) projections, and the final `norm`.
pub fn llama(
    t: &mut TensorSet,
    seed: u64,
    prefix: &str,
    vocab_rows: usize,
    hidden: usize,
    layers: usize,
    intermediate: usize,
) {
    t.add(
        seed,
        &format!("{prefix}.embed_tokens.weight"),
        &[vocab_rows, hidden],
        Init::Unit,
    );
    for l in 0..layers {
        let p = format!("{prefix}.layers.{l}");
        t.add(
            seed,
            &format!("{p}.input_layernorm.weight"),
            &[hidden],
            Init::NormWeight,
        );
        for n in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            t.linear(seed, &format!("{p}.self_attn.{n}"), hidden, hidden, false);
        }
        t.add(
            seed,
            &format!("{p}.post_attention_layernorm.weight"),
            &[hidden],
            Init::NormWeight,
        );
        t.linear(
            seed,
            &format!("{p}.mlp.gate_proj"),
            intermediate,
            hidden,
            false,
        );
        t.linear(
            seed,
            &format!("{p}.mlp.up_proj"),
            intermediate,
            hidden,
            false,
        );
        t.linear(
            seed,
            &format!("{p}.mlp.down_proj"),
            hidden,
            intermediate,
            false,
        );
    }
    t.add(
        seed,
        &format!("{prefix}.norm.weight"),
        &[hidden],
        Init::NormWeight,
    );
}

/// Writes `v` as pretty JSON.
pub fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), LoadError> {
    let text = serde_json::to_string_pretty(v).expect("JSON values serialize");
    std::fs::write(path, text).map_err(|e| LoadError::io(path, e))
}

/// The `mlp_ratio` for which timm's `int(dim · ratio)` is `mlp`.
pub fn mlp_ratio(dim: usize, mlp: usize) -> f64 {
    (mlp as f64 + 0.5) / dim as f64
}

/// `timm.create_model` kwargs of a small DINOv2-with-registers tower.
pub fn dino_args(dim: usize, depth: usize, heads: usize, mlp: usize) -> serde_json::Value {
    json!({"img_size": 224, "patch_size": PATCH, "embed_dim": dim, "depth": depth,
           "num_heads": heads, "mlp_ratio": mlp_ratio(dim, mlp), "init_values": 1e-5,
           "reg_tokens": 4, "no_embed_class": true, "class_token": true})
}

/// `timm.create_model` kwargs of a small SigLIP tower.
pub fn siglip_args(dim: usize, depth: usize, heads: usize, mlp: usize) -> serde_json::Value {
    json!({"img_size": 224, "patch_size": PATCH, "embed_dim": dim,
           "depth": depth, "num_heads": heads,
           "mlp_ratio": mlp_ratio(dim, mlp), "class_token": false, "global_pool": "map"})
}
