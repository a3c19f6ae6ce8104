//! The built-in demo model: with no `model.path`, a deterministic random-weight tiny OFT
//! generated from `model.seed` — the same structure and tensor names as the real
//! checkpoint (tiny DINOv2-with-registers + SigLIP, fused projector, tiny bidirectional
//! Llama, proprio projector, L1 MLPResNet head, a Llama-style tokenizer, LIBERO-like
//! dataset statistics), so a fresh machine runs the whole pipeline without a download.
//!
//! The files are written in the real layout to a private temporary directory that lives as
//! long as the model (the safetensors are memory-mapped from it); the two `.pt` files are
//! written as safetensors with the `module.` prefix already stripped, since nothing here
//! writes pickles. Small towers are described with the `timm_model_args` extension key.
//!
//! Weights use unit-gain initialization (`docs/architectures.md#reference-fixtures`): linear/conv
//! `N(0,1)/√fan_in`, norm weights `1 + 0.1·N`, biases `0.02·N`, LayerScale `U(0.2, 1)`,
//! embedding-like tables `0.02·N` (token embeddings `N(0,1)`, so prompt tokens are not
//! drowned by the RMSNorm of the first layer); every tensor is seeded by
//! `seed ⊕ hash(name)`, so values do not depend on creation order.

use std::collections::HashMap;
use std::path::Path;

use ecovla_nn::openvla::DatasetStatistics;
use ecovla_nn::sampling::SplitMix64;
use ecovla_nn::LoadError;
use serde_json::json;

use crate::checkpoint::{
    load_tokenizer, OftCheckpoint, OftFiles, CONFIG_FILE, PREPROCESSOR_FILE, STATISTICS_FILE,
    TOKENIZER_FILE,
};
use crate::config::OpenVlaConfig;
use crate::error::OftError;

pub const DINO_ID: &str = "vit_large_patch14_reg4_dinov2.lvd142m";
pub const SIGLIP_ID: &str = "vit_so400m_patch14_siglip_224";
pub const DEMO_UNNORM_KEY: &str = "demo_libero_no_noops";

/// Dimensions of the demo model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DemoDims {
    pub dino: usize,
    pub dino_depth: usize,
    pub dino_heads: usize,
    pub siglip: usize,
    pub siglip_depth: usize,
    pub siglip_heads: usize,
    pub dino_mlp: usize,
    pub siglip_mlp: usize,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub intermediate: usize,
    pub head_hidden_blocks: usize,
    pub action_dim: usize,
    pub proprio_dim: usize,
}

pub const DEMO_DIMS: DemoDims = DemoDims {
    dino: 32,
    dino_depth: 3,
    dino_heads: 2,
    siglip: 48,
    siglip_depth: 3,
    siglip_heads: 3,
    dino_mlp: 128,
    siglip_mlp: 179,
    hidden: 64,
    layers: 4,
    heads: 4,
    kv_heads: 4,
    intermediate: 176,
    head_hidden_blocks: 2,
    action_dim: 7,
    proprio_dim: 8,
};

const PATCH: usize = 14;
const GRID_TOKENS: usize = 256;

fn name_seed(seed: u64, name: &str) -> u64 {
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
enum Init {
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
struct TensorSet {
    tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
}

impl TensorSet {
    fn add(&mut self, seed: u64, name: &str, shape: &[usize], init: Init) {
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

    fn linear(&mut self, seed: u64, prefix: &str, out: usize, inp: usize, bias: bool) {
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

    fn layer_norm(&mut self, seed: u64, prefix: &str, dim: usize) {
        self.add(seed, &format!("{prefix}.weight"), &[dim], Init::NormWeight);
        self.add(seed, &format!("{prefix}.bias"), &[dim], Init::Small);
    }

    fn write(&self, path: &Path) -> Result<(), OftError> {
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
            .into()
        })
    }
}

/// One timm ViT's tensors under `prefix` (`vision_backbone.featurizer` …).
#[allow(clippy::too_many_arguments)]
fn vit(
    t: &mut TensorSet,
    seed: u64,
    prefix: &str,
    dim: usize,
    depth: usize,
    mlp: usize,
    dino: bool,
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
                &format!("{p}.ls1.scale_factor"),
                &[dim],
                Init::Uniform(0.2, 1.0),
            );
            t.add(
                seed,
                &format!("{p}.ls2.scale_factor"),
                &[dim],
                Init::Uniform(0.2, 1.0),
            );
        }
    }
    t.layer_norm(seed, &format!("{prefix}.norm"), dim);
}

/// Words the demo tokenizer knows whole.
const DEMO_WORDS: &[&str] = &[
    "In", "What", "action", "should", "the", "robot", "take", "to", "Out", "pick", "up", "black",
    "bowl", "between", "plate", "and", "ramekin", "place", "it", "on", "put", "red", "block", "in",
    "open", "top", "drawer", "of", "cabinet", "near", "sign", "a", "stove", "turn", "push", "both",
    "box", "basket", "alphabet", "soup", "cream", "cheese", "butter",
];

/// A Llama-style `tokenizer.json` (mimicking SentencePiece): `<unk>`, `<s>`, `</s>`,
/// the 256 byte-fallback tokens, `▁`, the printable ASCII characters and whole-word merges
/// for a small instruction vocabulary, `▁`
/// prepended and spaces replaced by `▁`, BOS added by the post-processor. Returns the JSON
/// and the number of base tokens (`<PAD>` comes right after them).
pub fn demo_tokenizer_json() -> (serde_json::Value, usize) {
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
    let tok = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(0, "<unk>"), special(1, "<s>"), special(2, "</s>"),
                         special(base, "<PAD>")],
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

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), OftError> {
    let text = serde_json::to_string_pretty(v).expect("JSON values serialize");
    std::fs::write(path, text).map_err(|e| OftError::io(path, e))
}

/// The `mlp_ratio` for which timm's `int(dim · ratio)` is `mlp`.
fn mlp_ratio(dim: usize, mlp: usize) -> f64 {
    (mlp as f64 + 0.5) / dim as f64
}

fn dino_args(d: &DemoDims) -> serde_json::Value {
    json!({"img_size": 224, "patch_size": PATCH, "embed_dim": d.dino, "depth": d.dino_depth,
           "num_heads": d.dino_heads, "mlp_ratio": mlp_ratio(d.dino, d.dino_mlp), "init_values": 1e-5,
           "reg_tokens": 4, "no_embed_class": true, "class_token": true})
}

fn siglip_args(d: &DemoDims) -> serde_json::Value {
    json!({"img_size": 224, "patch_size": PATCH, "embed_dim": d.siglip,
           "depth": d.siglip_depth, "num_heads": d.siglip_heads,
           "mlp_ratio": mlp_ratio(d.siglip, d.siglip_mlp), "class_token": false, "global_pool": "map"})
}

/// Writes the demo checkpoint for `seed` into `dir` and opens it.
pub fn write_demo(dir: &Path, seed: u64, d: &DemoDims) -> Result<OftCheckpoint, OftError> {
    let (tok, base_vocab) = demo_tokenizer_json();
    let vocab_rows = (base_vocab + 1).div_ceil(64) * 64;
    let config = json!({
        "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "use_fused_vision_backbone": true,
        "image_resize_strategy": "resize-naive",
        "image_sizes": [224, 224],
        "timm_model_ids": [DINO_ID, SIGLIP_ID],
        "timm_override_act_layers": [null, null],
        "pad_to_multiple_of": 64,
        "pad_token_id": base_vocab,
        "text_config": {
            "model_type": "llama", "hidden_size": d.hidden, "intermediate_size": d.intermediate,
            "num_hidden_layers": d.layers, "num_attention_heads": d.heads,
            "num_key_value_heads": d.kv_heads, "rms_norm_eps": 1e-6, "rope_theta": 10000.0,
            "max_position_embeddings": 2048, "vocab_size": vocab_rows,
            "pad_token_id": base_vocab, "torch_dtype": "bfloat16"
        },
        "timm_model_args": {DINO_ID: dino_args(d), SIGLIP_ID: siglip_args(d)}
    });
    let preprocessor = json!({
        "image_processor_type": "PrismaticImageProcessor",
        "processor_class": "PrismaticProcessor",
        "image_resize_strategy": "resize-naive",
        "use_fused_vision_backbone": true,
        "input_sizes": [[3, 224, 224], [3, 224, 224]],
        "interpolations": ["bicubic", "bicubic"],
        "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
        "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
        "tvf_crop_params": [{"output_size": [224, 224]}, {"output_size": [224, 224]}],
        "tvf_do_letterbox": false,
        "tvf_letterbox_fill": null,
        "tvf_normalize_params": [
            {"inplace": false, "mean": [0.484375, 0.455078125, 0.40625],
             "std": [0.228515625, 0.2236328125, 0.224609375]},
            {"inplace": false, "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]}
        ],
        "tvf_resize_params": [
            {"antialias": true, "interpolation": 3, "max_size": null, "size": [224, 224]},
            {"antialias": true, "interpolation": 3, "max_size": null, "size": [224, 224]}
        ]
    });
    let chunk = crate::config::LIBERO.num_actions_chunk;
    let _ = chunk;
    let mut arng = SplitMix64(name_seed(seed, "dataset_statistics"));
    let mut bounds = |n: usize| -> (Vec<f64>, Vec<f64>) {
        let lo: Vec<f64> = (0..n).map(|_| -0.5 - arng.uniform()).collect();
        let hi: Vec<f64> = lo.iter().map(|l| l + 1.0 + arng.uniform()).collect();
        (lo, hi)
    };
    let (alo, ahi) = bounds(d.action_dim);
    let (plo, phi) = bounds(d.proprio_dim);
    let mut amask = vec![true; d.action_dim];
    *amask.last_mut().expect("action_dim ≥ 1") = false;
    let stats = json!({
        DEMO_UNNORM_KEY: {
            "action": {"q01": alo, "q99": ahi, "min": alo, "max": ahi, "mask": amask,
                        "mean": vec![0.0; d.action_dim], "std": vec![1.0; d.action_dim]},
            "proprio": {"q01": plo, "q99": phi, "min": plo, "max": phi,
                         "mean": vec![0.0; d.proprio_dim], "std": vec![1.0; d.proprio_dim]},
            "num_transitions": 1000, "num_trajectories": 10
        }
    });

    let mut model = TensorSet::default();
    let (dino_mlp, siglip_mlp) = (d.dino_mlp, d.siglip_mlp);
    vit(
        &mut model,
        seed,
        "vision_backbone.featurizer",
        d.dino,
        d.dino_depth,
        dino_mlp,
        true,
    );
    vit(
        &mut model,
        seed,
        "vision_backbone.fused_featurizer",
        d.siglip,
        d.siglip_depth,
        siglip_mlp,
        false,
    );
    let fused = d.dino + d.siglip;
    model.linear(seed, "projector.fc1", 4 * fused, fused, true);
    model.linear(seed, "projector.fc2", d.hidden, 4 * fused, true);
    model.linear(seed, "projector.fc3", d.hidden, d.hidden, true);
    let lm = crate::llm::LLM_PREFIX;
    model.add(
        seed,
        &format!("{lm}.embed_tokens.weight"),
        &[vocab_rows, d.hidden],
        Init::Unit,
    );
    for l in 0..d.layers {
        let p = format!("{lm}.layers.{l}");
        model.add(
            seed,
            &format!("{p}.input_layernorm.weight"),
            &[d.hidden],
            Init::NormWeight,
        );
        for n in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            model.linear(
                seed,
                &format!("{p}.self_attn.{n}"),
                d.hidden,
                d.hidden,
                false,
            );
        }
        model.add(
            seed,
            &format!("{p}.post_attention_layernorm.weight"),
            &[d.hidden],
            Init::NormWeight,
        );
        model.linear(
            seed,
            &format!("{p}.mlp.gate_proj"),
            d.intermediate,
            d.hidden,
            false,
        );
        model.linear(
            seed,
            &format!("{p}.mlp.up_proj"),
            d.intermediate,
            d.hidden,
            false,
        );
        model.linear(
            seed,
            &format!("{p}.mlp.down_proj"),
            d.hidden,
            d.intermediate,
            false,
        );
    }
    model.add(
        seed,
        &format!("{lm}.norm.weight"),
        &[d.hidden],
        Init::NormWeight,
    );
    model.linear(seed, "language_model.lm_head", vocab_rows, d.hidden, false);

    let mut head = TensorSet::default();
    let head_in = d.action_dim * d.hidden;
    head.layer_norm(seed, "model.layer_norm1", head_in);
    head.linear(seed, "model.fc1", d.hidden, head_in, true);
    for b in 0..d.head_hidden_blocks {
        head.layer_norm(
            seed,
            &format!("model.mlp_resnet_blocks.{b}.ffn.0"),
            d.hidden,
        );
        head.linear(
            seed,
            &format!("model.mlp_resnet_blocks.{b}.ffn.1"),
            d.hidden,
            d.hidden,
            true,
        );
    }
    head.layer_norm(seed, "model.layer_norm2", d.hidden);
    head.linear(seed, "model.fc2", d.action_dim, d.hidden, true);

    let mut proprio = TensorSet::default();
    proprio.linear(seed, "fc1", d.hidden, d.proprio_dim, true);
    proprio.linear(seed, "fc2", d.hidden, d.hidden, true);

    let files = OftFiles {
        dir: dir.to_path_buf(),
        config: dir.join(CONFIG_FILE),
        preprocessor: dir.join(PREPROCESSOR_FILE),
        tokenizer: dir.join(TOKENIZER_FILE),
        statistics: dir.join(STATISTICS_FILE),
        action_head: dir.join("action_head--0_checkpoint.safetensors"),
        proprio_projector: Some(dir.join("proprio_projector--0_checkpoint.safetensors")),
    };
    write_json(&files.config, &config)?;
    write_json(&files.preprocessor, &preprocessor)?;
    write_json(&files.tokenizer, &tok)?;
    write_json(&files.statistics, &stats)?;
    model.write(&dir.join("model.safetensors"))?;
    head.write(&files.action_head)?;
    let proprio_path = files.proprio_projector.clone().expect("set above");
    proprio.write(&proprio_path)?;

    Ok(OftCheckpoint {
        config: OpenVlaConfig::load(&files.config)?,
        statistics: DatasetStatistics::load(&files.statistics)?,
        preprocessor: ecovla_nn::files::read_json(&files.preprocessor)?,
        tokenizer: load_tokenizer(&files.tokenizer)?,
        model: ecovla_checkpoint::Checkpoint::open(dir.join("model.safetensors"))?,
        action_head: ecovla_checkpoint::Checkpoint::open(&files.action_head)?,
        proprio_projector: Some(ecovla_checkpoint::Checkpoint::open(&proprio_path)?),
        files,
        _keep: None,
    })
}

/// The demo dimensions with `[model.demo]` applied: `llm` sizes the Llama (hidden, layers,
/// heads, kv_heads, intermediate; `head_dim` must be `hidden / heads`, as Llama-2 has no
/// separate head_dim), `vision` sizes **both** towers alike (DINOv2 keeps its class token,
/// 4 registers and LayerScale; SigLIP has no class token). The head and proprio projector
/// follow the LLM width.
pub fn dims_from_config(
    demo: Option<&ecovla_core::config::DemoConfig>,
) -> Result<DemoDims, OftError> {
    let mut d = DEMO_DIMS;
    let Some(demo) = demo else { return Ok(d) };
    let bad = |key: &str, detail: String| {
        LoadError::Key {
            file: "[model.demo]".into(),
            key: key.into(),
            detail,
        }
        .into()
    };
    if demo.expert.is_some() {
        return Err(bad(
            "expert",
            "OpenVLA-OFT has no iterative expert transformer (the L1 head follows the LLM width)"
                .into(),
        ));
    }
    for (name, t) in [("llm", demo.llm.as_ref()), ("vision", demo.vision.as_ref())] {
        if let Some(t) = t {
            if t.head_dim() * t.heads != t.hidden {
                return Err(bad(
                    &format!("{name}.head_dim"),
                    format!("must be hidden / heads = {}", t.hidden / t.heads.max(1)),
                ));
            }
            if t.hidden % t.heads != 0 || t.heads % t.kv_heads() != 0 {
                return Err(bad(
                    &format!("{name}.heads"),
                    "heads must divide hidden and kv_heads must divide heads".into(),
                ));
            }
        }
    }
    if let Some(t) = &demo.llm {
        d.hidden = t.hidden;
        d.layers = t.layers;
        d.heads = t.heads;
        d.kv_heads = t.kv_heads();
        d.intermediate = t.intermediate;
    }
    if let Some(t) = &demo.vision {
        if t.kv_heads() != t.heads {
            return Err(bad("vision.kv_heads", "the ViTs are MHA".into()));
        }
        if t.layers < 2 {
            return Err(bad(
                "vision.layers",
                "at least 2 (the readout is block depth − 2)".into(),
            ));
        }
        (d.dino, d.dino_depth, d.dino_heads, d.dino_mlp) =
            (t.hidden, t.layers, t.heads, t.intermediate);
        (d.siglip, d.siglip_depth, d.siglip_heads, d.siglip_mlp) =
            (t.hidden, t.layers, t.heads, t.intermediate);
    }
    Ok(d)
}

/// The demo checkpoint for `seed` in a fresh private temporary directory.
pub fn demo_checkpoint(seed: u64) -> Result<OftCheckpoint, OftError> {
    demo_checkpoint_with(seed, &DEMO_DIMS)
}

/// The demo checkpoint for `seed` with dimensions `dims`.
pub fn demo_checkpoint_with(seed: u64, dims: &DemoDims) -> Result<OftCheckpoint, OftError> {
    let dir = tempfile::Builder::new()
        .prefix("ecovla-oft-demo-")
        .tempdir()
        .map_err(|e| OftError::io(std::env::temp_dir(), e))?;
    let mut ckpt = write_demo(dir.path(), seed, dims)?;
    ckpt._keep = Some(dir);
    Ok(ckpt)
}
