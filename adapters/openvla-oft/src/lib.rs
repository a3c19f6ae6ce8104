//! OpenVLA-OFT for ecovla (`docs/architectures.md`): the Prismatic fused
//! DINOv2 + SigLIP vision backbone and projector, a bidirectional Llama-2, the proprio
//! token and the L1 regression MLPResNet head, loaded from the published checkpoint layout
//! (or, without `model.path`, the built-in random-weight demo of the same structure).
//!
//! ```no_run
//! use ecovla_core::config::Config;
//! use ecovla_kernels::Device;
//!
//! let config = Config::load("configs/openvla-oft-demo.toml".as_ref())?;
//! let mut policy = ecovla_openvla_oft::build_policy(&config, Device::cpu(None))?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod demo;
pub mod error;
pub mod head;
pub mod llm;
pub mod prompt;
pub mod proprio;

use ecovla_core::config::Config;
use ecovla_core::engine::{EcoPolicy, EngineError, EngineSettings};
use ecovla_core::model::{Backbone, Policy};
use ecovla_core::registry::{AdapterDescriptor, AdapterEntry, AdapterInfo, AdapterOrigin};
use ecovla_kernels::Device;

pub use backbone::{build_model, OftBackbone, OftPrepared};
pub use checkpoint::{OftCheckpoint, OftFiles};
pub use error::OftError;
pub use head::L1Head;
pub use llm::OftHidden;

/// The registry name.
pub const ADAPTER_NAME: &str = "openvla-oft";

/// The policy type: the engine over the OFT backbone and the L1 head.
pub type OftPolicy = EcoPolicy<OftBackbone, L1Head>;

/// The registry entry.
pub fn descriptor() -> AdapterDescriptor {
    AdapterDescriptor {
        name: ADAPTER_NAME.into(),
        description: "OpenVLA-OFT: DINOv2+SigLIP fused vision, bidirectional Llama-2, L1 \
                      MLPResNet action head (no model.path: built-in random-weight demo)"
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
            config_defaults: include_str!("../../../configs/openvla-oft-demo.toml").to_string(),
            loads: vec![
                "model.path: an OpenVLA-OFT checkpoint directory — config.json (OpenVLAConfig), model-0000k-of-0000N.safetensors + model.safetensors.index.json (bf16 kept bf16), preprocessor_config.json, tokenizer.json, dataset_statistics.json (pick unnorm_key), action_head--*.pt and proprio_projector--*.pt (torch.save, read by the restricted reader)".into(),
                "refused with an error naming the file: the FiLM vision backbone (vision_backbone--*.pt) and the diffusion head (noisy_action_projector--*.pt)".into(),
                "no model.path: the built-in random-weight demo, seeded by model.seed, sized by [model.demo] llm/vision".into(),
            ],
        },
    }
}

/// Loads the backbone and head of `config` (`model.path`, or the demo for `model.seed`).
pub fn load_model(config: &Config, device: &Device) -> Result<(OftBackbone, L1Head), OftError> {
    match &config.model.path {
        Some(path) => {
            let ckpt = OftCheckpoint::open(path)?;
            build_model(device, ckpt, config.model.unnorm_key.as_deref())
        }
        None => {
            let dims = demo::dims_from_config(config.model.demo.as_ref())?;
            let ckpt = demo::demo_checkpoint_with(config.model.seed, &dims)?;
            let (mut backbone, head) =
                build_model(device, ckpt, config.model.unnorm_key.as_deref())?;
            backbone.set_description(format!(
                "OpenVLA-OFT built-in demo (random weights, seed {}): same structure, {} dimensions",
                config.model.seed,
                if config.model.demo.is_some() { "[model.demo]" } else { "tiny" }
            ));
            Ok((backbone, head))
        }
    }
}

/// The typed policy.
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_oft_policy(config: &Config, device: Device) -> Result<OftPolicy, EngineError> {
    config.model.refuse_unused_keys(ADAPTER_NAME, &[])?;
    let (backbone, head) = load_model(config, &device)?;
    let settings = EngineSettings::from_config(config, backbone.prunable_blocks())?;
    EcoPolicy::new(backbone, head, device, settings)
}

/// The registry's [`ecovla_core::registry::PolicyFactory`].
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_policy(config: &Config, device: Device) -> Result<Box<dyn Policy>, EngineError> {
    Ok(Box::new(build_oft_policy(config, device)?))
}
