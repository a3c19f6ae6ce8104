//! The built-in demo model: with no `model.path`, a deterministic random-weight tiny CogACT
//! generated from `model.seed` — the release's structure and tensor names (tiny DINOv2 with
//! registers + SigLIP, the `0/2/4` projector, a causal Llama, the DiT with its `uncondition`),
//! a TrainConfig-style `config.json` with the small-model extension keys, Bridge/Fractal-like
//! dataset statistics and a Llama-style tokenizer without `<PAD>` (as Llama-2's) — loaded
//! through the same checks as a release.
//!
//! The files live in a private temporary directory as long as the model. The checkpoint is
//! written as safetensors under the names the `.pt` reader gives the release
//! (`model.<module>.<key>`), since nothing here writes pickles. Weights use the unit-gain
//! initialization of `ecovla_nn::demo`. The DiT's output layer is `0.3·random + 2·Qᵀ` where
//! `x_embedder` = `Q` has orthonormal columns (`Q⁺ = Qᵀ`): a random ε-predictor would make
//! the ten DDIM steps diverge, this one keeps the samples near the unit range
//! (`docs/architectures.md#reference-fixtures`).

use std::path::Path;

use ecovla_core::config::DemoConfig;
use ecovla_nn::demo::{self, name_seed, vit, Init, TensorSet};
use ecovla_nn::openvla::DatasetStatistics;
use ecovla_nn::sampling::SplitMix64;
use ecovla_nn::LoadError;
use serde_json::json;

use crate::checkpoint::{
    load_tokenizer, CogactCheckpoint, CogactFiles, CONFIG_FILE, STATISTICS_FILE,
};
use crate::config::{CogactConfig, DINO_ID, SIGLIP_ID};
use crate::error::CogactError;

/// The demo's statistics keys: SIMPLER's WidowX (ensemble of 7) and Google robot (of 2).
pub const DEMO_UNNORM_KEY: &str = "bridge_orig";
pub const DEMO_FRACTAL_KEY: &str = "fractal20220817_data";

/// Dimensions of the demo model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DemoDims {
    pub dino: usize,
    pub dino_depth: usize,
    pub dino_heads: usize,
    pub dino_mlp: usize,
    pub siglip: usize,
    pub siglip_depth: usize,
    pub siglip_heads: usize,
    pub siglip_mlp: usize,
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub intermediate: usize,
    pub dit: usize,
    pub dit_depth: usize,
    pub dit_heads: usize,
    pub dit_mlp: usize,
    pub horizon: usize,
    pub action_dim: usize,
}

pub const DEMO_DIMS: DemoDims = DemoDims {
    dino: 40,
    dino_depth: 3,
    dino_heads: 2,
    dino_mlp: 160,
    siglip: 48,
    siglip_depth: 3,
    siglip_heads: 3,
    siglip_mlp: 179,
    hidden: 56,
    layers: 4,
    heads: 4,
    intermediate: 152,
    dit: 32,
    dit_depth: 2,
    dit_heads: 4,
    dit_mlp: 128,
    horizon: 16,
    action_dim: 7,
};

/// The demo dimensions with `[model.demo]` applied: `llm` sizes the Llama (MHA; `head_dim`
/// must be `hidden / heads`), `vision` **both** towers alike, `expert` the DiT (its `layers`,
/// `hidden`, `heads`, `intermediate` = the MLP width).
pub fn dims_from_config(demo: Option<&DemoConfig>) -> Result<DemoDims, CogactError> {
    let mut d = DEMO_DIMS;
    let Some(demo) = demo else { return Ok(d) };
    let bad = |key: &str, detail: &str| -> CogactError {
        LoadError::key("[model.demo]", key, detail).into()
    };
    for (name, t) in [
        ("llm", demo.llm.as_ref()),
        ("vision", demo.vision.as_ref()),
        ("expert", demo.expert.as_ref()),
    ] {
        let Some(t) = t else { continue };
        if t.hidden % t.heads != 0 || t.head_dim() * t.heads != t.hidden {
            return Err(bad(
                &format!("{name}.heads"),
                "heads must divide hidden, head_dim = hidden / heads",
            ));
        }
        if t.kv_heads() != t.heads {
            return Err(bad(
                &format!("{name}.kv_heads"),
                "CogACT's transformers are MHA",
            ));
        }
    }
    if demo.state_dim.is_some() {
        return Err(bad("state_dim", "CogACT reads no robot state"));
    }
    if let Some(a) = demo.action_dim {
        if a < 7 {
            return Err(bad("action_dim", "at least 7 (the gripper is dimension 6)"));
        }
        d.action_dim = a;
    }
    if let Some(c) = demo.chunk {
        d.horizon = c;
    }
    if let Some(t) = &demo.llm {
        (d.hidden, d.layers, d.heads, d.intermediate) =
            (t.hidden, t.layers, t.heads, t.intermediate);
    }
    if let Some(t) = &demo.vision {
        if t.layers < 2 {
            return Err(bad(
                "vision.layers",
                "at least 2 (the readout is block depth − 2)",
            ));
        }
        (d.dino, d.dino_depth, d.dino_heads, d.dino_mlp) =
            (t.hidden, t.layers, t.heads, t.intermediate);
        (d.siglip, d.siglip_depth, d.siglip_heads, d.siglip_mlp) =
            (t.hidden, t.layers, t.heads, t.intermediate);
    }
    if let Some(t) = &demo.expert {
        (d.dit, d.dit_depth, d.dit_heads, d.dit_mlp) =
            (t.hidden, t.layers, t.heads, t.intermediate);
    }
    Ok(d)
}

/// `n` orthonormal columns of length `rows` (Gram–Schmidt on seeded normals), row-major
/// `rows × n`.
fn orthonormal_columns(seed: u64, rows: usize, n: usize) -> Vec<f32> {
    let mut rng = SplitMix64(name_seed(seed, "x_embedder.orthonormal"));
    let mut cols: Vec<Vec<f64>> = Vec::with_capacity(n);
    while cols.len() < n {
        let mut v: Vec<f64> = (0..rows).map(|_| rng.standard_normal()).collect();
        for c in &cols {
            let dot: f64 = v.iter().zip(c).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(c).for_each(|(a, b)| *a -= dot * b);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-6 {
            cols.push(v.into_iter().map(|x| x / norm).collect());
        }
    }
    (0..rows)
        .flat_map(|r| cols.iter().map(move |c| c[r] as f32))
        .collect()
}

/// The DiT's tensors under `model.action_model.net`.
fn dit_tensors(t: &mut TensorSet, seed: u64, d: &DemoDims) {
    let p = "model.action_model.net";
    let (h, a) = (d.dit, d.action_dim);
    let q = orthonormal_columns(seed, h, a);
    t.tensors.push((
        format!("{p}.x_embedder.linear.weight"),
        vec![h, a],
        q.clone(),
    ));
    t.add(
        seed,
        &format!("{p}.x_embedder.linear.bias"),
        &[h],
        Init::Small,
    );
    t.linear(seed, &format!("{p}.history_embedder.linear"), h, a, true);
    t.linear(
        seed,
        &format!("{p}.t_embedder.mlp.0"),
        h,
        crate::dit::FREQUENCY_DIM,
        true,
    );
    t.linear(seed, &format!("{p}.t_embedder.mlp.2"), h, h, true);
    t.linear(seed, &format!("{p}.z_embedder.linear"), h, d.hidden, true);
    t.add(
        seed,
        &format!("{p}.z_embedder.uncondition"),
        &[1, d.hidden],
        Init::Unit,
    );
    t.add(
        seed,
        &format!("{p}.positional_embedding"),
        &[d.horizon + 1, h],
        Init::Small,
    );
    for b in 0..d.dit_depth {
        let bp = format!("{p}.blocks.{b}");
        t.linear(seed, &format!("{bp}.attn.qkv"), 3 * h, h, true);
        t.linear(seed, &format!("{bp}.attn.proj"), h, h, true);
        t.linear(seed, &format!("{bp}.mlp.fc1"), d.dit_mlp, h, true);
        t.linear(seed, &format!("{bp}.mlp.fc2"), h, d.dit_mlp, true);
    }
    let name = format!("{p}.final_layer.linear.weight");
    t.linear(seed, &format!("{p}.final_layer.linear"), a, h, true);
    let w = t
        .tensors
        .iter_mut()
        .find(|(n, _, _)| *n == name)
        .expect("just added");
    // 0.3·random + 2·Qᵀ (w is a × h, Qᵀ[i][j] = q[j·a + i]).
    for i in 0..a {
        for j in 0..h {
            let r = &mut w.2[i * h + j];
            *r = 0.3 * *r + 2.0 * q[j * a + i];
        }
    }
}

/// Writes the demo release for `seed` into `dir` and opens it.
pub fn write_demo(
    dir: &Path,
    seed: u64,
    d: &DemoDims,
    tokenizer: Option<&Path>,
) -> Result<CogactCheckpoint, CogactError> {
    let (tok_json, base_vocab) = demo::llama_style_tokenizer_json(false);
    let vocab_rows = (base_vocab + 1).div_ceil(64) * 64;
    let config = json!({
        "vla": {"vla_id": "prism-dinosiglip-224px+oxe+diffusion",
                "base_vlm": "prism-dinosiglip-224px+7b",
                "freeze_vision_backbone": false, "freeze_llm_backbone": false,
                "data_mix": "demo"},
        "action_model_type": "DiT-Demo",
        "future_action_window_size": d.horizon - 1,
        "past_action_window_size": 0,
        "action_dim": d.action_dim,
        "use_ema": false,
        "seed": seed,
        "timm_model_args": {
            DINO_ID: demo::dino_args(d.dino, d.dino_depth, d.dino_heads, d.dino_mlp),
            SIGLIP_ID: demo::siglip_args(d.siglip, d.siglip_depth, d.siglip_heads, d.siglip_mlp)
        },
        "text_config": {
            "model_type": "llama", "hidden_size": d.hidden, "intermediate_size": d.intermediate,
            "num_hidden_layers": d.layers, "num_attention_heads": d.heads,
            "num_key_value_heads": d.heads, "rms_norm_eps": 1e-5, "rope_theta": 10000.0,
            "max_position_embeddings": 2048, "vocab_size": vocab_rows
        },
        "action_model_args": {"depth": d.dit_depth, "hidden_size": d.dit,
                              "num_heads": d.dit_heads, "mlp_ratio": d.dit_mlp as f64 / d.dit as f64}
    });
    let mut arng = SplitMix64(name_seed(seed, "dataset_statistics"));
    let mut action_stats = |n: usize| {
        let lo: Vec<f64> = (0..n).map(|_| -0.05 - 0.1 * arng.uniform()).collect();
        let hi: Vec<f64> = lo.iter().map(|l| -l + 0.1 * arng.uniform()).collect();
        let mut mask = vec![true; n];
        mask[n - 1] = false;
        json!({"q01": lo, "q99": hi, "min": lo, "max": hi, "mask": mask,
               "mean": vec![0.0; n], "std": vec![1.0; n]})
    };
    let stats = json!({
        DEMO_UNNORM_KEY: {"action": action_stats(d.action_dim),
                          "num_transitions": 1000, "num_trajectories": 10},
        DEMO_FRACTAL_KEY: {"action": action_stats(d.action_dim),
                           "num_transitions": 1000, "num_trajectories": 10}
    });

    let mut model = TensorSet::default();
    vit(
        &mut model,
        seed,
        "model.vision_backbone.dino_featurizer",
        d.dino,
        d.dino_depth,
        d.dino_mlp,
        true,
        "gamma",
    );
    vit(
        &mut model,
        seed,
        "model.vision_backbone.siglip_featurizer",
        d.siglip,
        d.siglip_depth,
        d.siglip_mlp,
        false,
        "gamma",
    );
    let fused = d.dino + d.siglip;
    let pp = "model.projector.projector";
    model.linear(seed, &format!("{pp}.0"), 4 * fused, fused, true);
    model.linear(seed, &format!("{pp}.2"), d.hidden, 4 * fused, true);
    model.linear(seed, &format!("{pp}.4"), d.hidden, d.hidden, true);
    demo::llama(
        &mut model,
        seed,
        "model.llm_backbone.llm.model",
        vocab_rows,
        d.hidden,
        d.layers,
        d.intermediate,
    );
    model.linear(
        seed,
        "model.llm_backbone.llm.lm_head",
        vocab_rows,
        d.hidden,
        false,
    );
    dit_tensors(&mut model, seed, d);

    let ckpt_dir = dir.join(crate::checkpoint::CHECKPOINTS_DIR);
    std::fs::create_dir_all(&ckpt_dir).map_err(|e| CogactError::io(&ckpt_dir, e))?;
    let files = CogactFiles {
        dir: dir.to_path_buf(),
        config: dir.join(CONFIG_FILE),
        statistics: dir.join(STATISTICS_FILE),
        checkpoint: ckpt_dir.join("CogACT-Demo.safetensors"),
    };
    demo::write_json(&files.config, &config)?;
    demo::write_json(&files.statistics, &stats)?;
    let tok_file = dir.join("tokenizer.json");
    demo::write_json(&tok_file, &tok_json)?;
    model.write(&files.checkpoint)?;

    let (tokenizer, tokenizer_file) = load_tokenizer(Some(tokenizer.unwrap_or(&tok_file)))?;
    let opts = ecovla_checkpoint::LoadOptions::default()
        .remap(ecovla_checkpoint::NameRemap::new().strip_prefix("model."));
    CogactCheckpoint::assemble(
        files.clone(),
        CogactConfig::load(&files.config)?,
        DatasetStatistics::load(&files.statistics)?,
        tokenizer,
        tokenizer_file,
        ecovla_checkpoint::Checkpoint::open_with(&files.checkpoint, &opts)?,
        None,
        None,
    )
}

/// The demo release for `seed` with dimensions `dims`, in a fresh private temporary
/// directory (kept alive by the returned checkpoint).
pub fn demo_checkpoint_with(
    seed: u64,
    dims: &DemoDims,
    tokenizer: Option<&Path>,
) -> Result<CogactCheckpoint, CogactError> {
    let dir = tempfile::Builder::new()
        .prefix("ecovla-cogact-demo-")
        .tempdir()
        .map_err(|e| CogactError::io(std::env::temp_dir(), e))?;
    let mut ckpt = write_demo(dir.path(), seed, dims, tokenizer)?;
    ckpt._keep = Some(dir);
    Ok(ckpt)
}
