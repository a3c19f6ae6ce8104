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

use std::path::Path;

use ecovla_nn::demo::{self, name_seed, vit, TensorSet};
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

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), OftError> {
    Ok(demo::write_json(path, v)?)
}

fn dino_args(d: &DemoDims) -> serde_json::Value {
    demo::dino_args(d.dino, d.dino_depth, d.dino_heads, d.dino_mlp)
}

fn siglip_args(d: &DemoDims) -> serde_json::Value {
    demo::siglip_args(d.siglip, d.siglip_depth, d.siglip_heads, d.siglip_mlp)
}

/// The demo's Llama-style `tokenizer.json` (with `<PAD>`, as OFT ships it) and its base
/// vocabulary size.
pub fn demo_tokenizer_json() -> (serde_json::Value, usize) {
    demo::llama_style_tokenizer_json(true)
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
        "scale_factor",
    );
    vit(
        &mut model,
        seed,
        "vision_backbone.fused_featurizer",
        d.siglip,
        d.siglip_depth,
        siglip_mlp,
        false,
        "scale_factor",
    );
    let fused = d.dino + d.siglip;
    model.linear(seed, "projector.fc1", 4 * fused, fused, true);
    model.linear(seed, "projector.fc2", d.hidden, 4 * fused, true);
    model.linear(seed, "projector.fc3", d.hidden, d.hidden, true);
    demo::llama(
        &mut model,
        seed,
        crate::llm::LLM_PREFIX,
        vocab_rows,
        d.hidden,
        d.layers,
        d.intermediate,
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
    if demo.chunk.is_some() {
        return Err(bad(
            "chunk",
            "OpenVLA-OFT's chunk comes from its platform constants (LIBERO 8, ALOHA 25, BRIDGE 5), chosen by unnorm_key"
                .into(),
        ));
    }
    if let Some(s) = demo.state_dim {
        d.proprio_dim = s;
    }
    if let Some(a) = demo.action_dim {
        d.action_dim = a;
    }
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
