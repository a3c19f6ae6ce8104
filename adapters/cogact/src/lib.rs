//! CogACT for ecovla (`docs/architectures.md`, CogACT): the Prismatic fused DINOv2 + SigLIP
//! vision backbone and projector, a causal Llama-2 whose last hidden state at the `</s>`
//! position is the cognition feature, and the DiT diffusion action model sampled with DDIM
//! and classifier-free guidance, followed in an episode by the adaptive action ensemble —
//! loaded from the published release (`CogACT/CogACT-{Small,Base,Large}`) or, without
//! `model.path`, the built-in random-weight demo of the same structure.
//!
//! ```no_run
//! use ecovla_core::config::Config;
//! use ecovla_kernels::Device;
//!
//! let config = Config::load("configs/cogact-demo.toml".as_ref())?;
//! let mut policy = ecovla_cogact::build_policy(&config, Device::cpu(None))?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod demo;
pub mod dit;
pub mod ensemble;
pub mod error;
pub mod expert;

use ecovla_core::config::Config;
use ecovla_core::engine::{EcoPolicy, EngineError, EngineSettings};
use ecovla_core::model::{prepare, Backbone, Policy};
use ecovla_core::registry::{AdapterDescriptor, AdapterEntry, AdapterInfo, AdapterOrigin};
use ecovla_kernels::{Device, Packing};
use ecovla_nn::openvla::{Bounds, NormalizationType};

pub use backbone::{build_backbone, CogactBackbone, CogactPrepared};
pub use checkpoint::{CogactCheckpoint, CogactFiles};
pub use dit::{Dit, DitConfig};
pub use ensemble::AdaptiveEnsemble;
pub use error::CogactError;
pub use expert::{CogactExpert, CogactHidden, SamplerSettings};

/// The registry name.
pub const ADAPTER_NAME: &str = "cogact";

/// The `[model]` keys this adapter reads besides the common ones.
pub const MODEL_KEYS: [&str; 5] = [
    "model.tokenizer",
    "model.vision_checkpoint",
    "model.cfg_scale",
    "model.ddim_steps",
    "model.ensemble",
];

/// The policy type: the engine over the CogACT backbone and the diffusion expert.
pub type CogactPolicy = EcoPolicy<CogactBackbone, CogactExpert>;

/// The registry entry.
pub fn descriptor() -> AdapterDescriptor {
    AdapterDescriptor {
        name: ADAPTER_NAME.into(),
        description: "CogACT: DINOv2+SigLIP fused vision, causal Llama-2 cognition feature, DiT \
                      diffusion action model (DDIM-10, classifier-free guidance 1.5), adaptive \
                      action ensemble (no model.path: built-in random-weight demo)"
            .into(),
        origin: AdapterOrigin::Static,
        build: Some(build_policy),
    }
}

/// The registry entry with its config defaults (the demo config) and what it can load.
pub fn entry() -> AdapterEntry {
    AdapterEntry {
        descriptor: descriptor(),
        info: AdapterInfo {
            config_defaults: include_str!("../../../configs/cogact-demo.toml").to_string(),
            loads: vec![
                "model.path: a CogACT release directory (CogACT/CogACT-{Small,Base,Large}) — config.json (TrainConfig), dataset_statistics.json (pick unnorm_key), checkpoints/*.pt: one torch.save({\"model\": {vision_backbone, projector, llm_backbone, action_model}}) read by the restricted reader, memory-mapped — or that .pt itself".into(),
                "model.tokenizer: the Llama-2 tokenizer.json (the release ships none; <PAD> is added as upstream does)".into(),
                "model.vision_checkpoint: the tower weights when the .pt has no vision_backbone (frozen-backbone runs)".into(),
                "model.cfg_scale (1.5), model.ddim_steps (10), [model.ensemble] enabled/horizon/alpha (on; 7 chunks for bridge keys, else 2; α 0.1)".into(),
                "no model.path: the built-in random-weight demo, seeded by model.seed, sized by [model.demo] llm/vision/expert".into(),
            ],
        },
    }
}

/// The adaptive ensemble `[model.ensemble]` asks for: on unless disabled, K = 7 for
/// Bridge/WidowX statistics (SIMPLER's `widowx_bridge`), else 2 (the Google robot and
/// `scripts/deploy.py`), α 0.1.
pub fn ensemble_for(config: &Config, unnorm_key: &str) -> Option<AdaptiveEnsemble> {
    let default_horizon = if unnorm_key.to_lowercase().contains("bridge") {
        7
    } else {
        2
    };
    match &config.model.ensemble {
        None => Some(AdaptiveEnsemble::new(default_horizon, 0.1)),
        Some(e) if !e.enabled => None,
        Some(e) => Some(AdaptiveEnsemble::new(
            e.horizon.unwrap_or(default_horizon),
            e.alpha,
        )),
    }
}

/// Loads the backbone and expert of `config` (`model.path`, or the demo for `model.seed`).
pub fn load_model(
    config: &Config,
    device: &Device,
) -> Result<(CogactBackbone, CogactExpert), CogactError> {
    let m = &config.model;
    m.refuse_unused_keys(ADAPTER_NAME, &MODEL_KEYS)?;
    let key = m.unnorm_key.as_deref();
    let (ckpt, key) = match &m.path {
        Some(path) => (
            CogactCheckpoint::open(path, m.tokenizer.as_deref(), m.vision_checkpoint.as_deref())?,
            key,
        ),
        None => {
            if m.vision_checkpoint.is_some() {
                return Err(CogactError::Setting {
                    key: "model.vision_checkpoint".into(),
                    detail: "the built-in demo has its own vision towers; set model.path too"
                        .into(),
                });
            }
            let dims = demo::dims_from_config(m.demo.as_ref())?;
            let ckpt = demo::demo_checkpoint_with(m.seed, &dims, m.tokenizer.as_deref())?;
            (ckpt, Some(key.unwrap_or(demo::DEMO_UNNORM_KEY)))
        }
    };
    build_model(device, ckpt, config, key)
}

/// The backbone and expert of an opened release, prepared for `device`, un-normalizing
/// with the statistics of `unnorm_key` (without one: the only key there is).
pub fn build_model(
    device: &Device,
    ckpt: CogactCheckpoint,
    config: &Config,
    unnorm_key: Option<&str>,
) -> Result<(CogactBackbone, CogactExpert), CogactError> {
    let (key, stats) = ckpt.statistics.select(unnorm_key)?;
    let bounds = Bounds::from_stats(
        &stats.action,
        NormalizationType::BoundsQ99,
        &ckpt.statistics.file,
        &format!("{key}.action"),
    )?;
    // The DiT first: its shapes are checked before the (large) VLM is prepared.
    let file = ckpt.files.checkpoint.clone();
    let dit_cfg =
        DitConfig::from_checkpoint(&ckpt.model, checkpoint::DIT_PREFIX, |depth, hidden| {
            ckpt.config
                .dit_heads(&ckpt.files.config, depth, hidden)
                .map_err(|e| ecovla_core::ModelError::Unsupported {
                    what: "DiT size".into(),
                    detail: e.to_string(),
                })
        })?;
    let llm_hidden = ckpt.config.llama(&ckpt.files.config)?.hidden_size;
    let mismatch = |entry: &str, detail: String| CogactError::entry(&file, entry, detail);
    if dit_cfg.cond_dim != llm_hidden {
        return Err(mismatch(
            "model.action_model.net.z_embedder.linear.weight",
            format!(
                "conditions of width {}, but the LLM's hidden size is {llm_hidden}",
                dit_cfg.cond_dim
            ),
        ));
    }
    if dit_cfg.horizon != ckpt.config.horizon() || dit_cfg.action_dim != ckpt.config.action_dim {
        return Err(mismatch(
            "model.action_model.net.positional_embedding",
            format!(
                "a DiT for {} actions × {}, but config.json says future_action_window_size {} \
                 (→ {}) and action_dim {}",
                dit_cfg.horizon,
                dit_cfg.action_dim,
                ckpt.config.future_action_window_size,
                ckpt.config.horizon(),
                ckpt.config.action_dim
            ),
        ));
    }
    let dit = Dit::load(&ckpt.model, checkpoint::DIT_PREFIX, dit_cfg)?;
    let mut backbone = build_backbone(device, &ckpt)?;
    let settings = SamplerSettings {
        ddim_steps: config.model.ddim_steps.unwrap_or(10),
        cfg_scale: config.model.cfg_scale.unwrap_or(1.5) as f32,
    };
    let ensemble = ensemble_for(config, &key);
    let mut expert = CogactExpert::new(device, dit, settings, bounds, ensemble, config.model.seed)?;
    // The DiT is never pruned and runs ddim_steps × its blocks per chunk on 2 × 17 rows:
    // its weights are packed once here instead of on every call.
    prepare(&mut expert, device, Packing::Pack)?;
    backbone.set_expert_dims(vec![
        ("dit_hidden".into(), dit_cfg.hidden),
        ("dit_depth".into(), dit_cfg.depth),
        ("dit_heads".into(), dit_cfg.heads),
        ("dit_mlp".into(), dit_cfg.mlp_hidden),
        ("chunk".into(), dit_cfg.horizon),
        ("action_dim".into(), dit_cfg.action_dim),
        ("ddim_steps".into(), settings.ddim_steps),
        (
            "ensemble_horizon".into(),
            expert.ensemble().map_or(0, |e| e.horizon()),
        ),
    ]);
    let s = backbone.llm().shape();
    let origin = match &config.model.path {
        Some(p) => p.display().to_string(),
        None => format!(
            "built-in demo, random weights, seed {}, {} dimensions",
            config.model.seed,
            if config.model.demo.is_some() {
                "[model.demo]"
            } else {
                "tiny"
            }
        ),
    };
    let ensemble_text = expert.ensemble().map_or("off".to_string(), |e| {
        format!("{} chunks, α {}", e.horizon(), e.alpha())
    });
    backbone.set_description(format!(
        "CogACT ({origin}): DINOv2 {} + SigLIP {} fused vision, Llama-2 {}×{} causal, DiT {}×{} \
         ({} heads), DDIM-{} CFG {}, chunk {}×{}, ensemble {ensemble_text}, unnorm_key {key}{}",
        backbone.vision_widths().0,
        backbone.vision_widths().1,
        s.layers,
        s.hidden,
        dit_cfg.depth,
        dit_cfg.hidden,
        dit_cfg.heads,
        settings.ddim_steps,
        settings.cfg_scale,
        dit_cfg.horizon,
        dit_cfg.action_dim,
        if ckpt.has_ema {
            " (ema_diffusion present, not used: predict_action samples with action_model)"
        } else {
            ""
        }
    ));
    Ok((backbone, expert))
}

/// The typed policy.
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_cogact_policy(config: &Config, device: Device) -> Result<CogactPolicy, EngineError> {
    let (backbone, expert) = load_model(config, &device)?;
    let settings = EngineSettings::from_config(config, backbone.prunable_blocks())?;
    EcoPolicy::new(backbone, expert, device, settings)
}

/// The registry's [`ecovla_core::registry::PolicyFactory`].
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_policy(config: &Config, device: Device) -> Result<Box<dyn Policy>, EngineError> {
    Ok(Box::new(build_cogact_policy(config, device)?))
}
