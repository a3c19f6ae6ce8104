//! π0.5 for ecovla (`docs/architectures.md`, π0.5): SigLIP + `multi_modal_projector`, the Gemma
//! prefix whose per-layer K/V cache is the backbone's output, and the flow-matching Gemma
//! expert with adaRMSNorm (10 Euler steps), loaded from the openpi-PyTorch / LeRobot
//! `model.safetensors` layout — or, without `model.path`, the built-in random-weight demo.
//!
//! ```no_run
//! use ecovla_core::config::Config;
//! use ecovla_kernels::Device;
//!
//! let config = Config::load("configs/pi05-demo.toml".as_ref())?;
//! let mut policy = ecovla_pi05::build_policy(&config, Device::cpu(None))?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod checkpoint;
pub mod config;
pub mod demo;
pub mod error;
pub mod model;
pub mod norm;
pub mod prompt;

use ecovla_core::config::Config;
use ecovla_core::engine::{EcoPolicy, EngineError, EngineSettings};
use ecovla_core::model::{Backbone, Policy};
use ecovla_core::registry::{AdapterDescriptor, AdapterEntry, AdapterInfo, AdapterOrigin};
use ecovla_kernels::Device;

pub use checkpoint::Pi05Checkpoint;
pub use error::Pi05Error;
pub use model::{build_model, Pi05Backbone, Pi05Expert, Pi05Prepared, PrefixCache, PrefixLayout};

/// The registry name.
pub const ADAPTER_NAME: &str = "pi05";

/// The policy type.
pub type Pi05Policy = EcoPolicy<Pi05Backbone, Pi05Expert>;

/// The registry entry.
pub fn descriptor() -> AdapterDescriptor {
    AdapterDescriptor {
        name: ADAPTER_NAME.into(),
        description: "π0.5: SigLIP + Gemma prefix (K/V cache), flow-matching Gemma expert with \
                      adaRMSNorm, 10 Euler steps (no model.path: built-in random-weight demo)"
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
            config_defaults: include_str!("../../../configs/pi05-demo.toml").to_string(),
            loads: vec![
                "model.path: an openpi-PyTorch / LeRobot pi0.5 directory — model.safetensors (optional model. prefix, tied embedding via lm_head), config.json, tokenizer.json, openpi norm_stats.json or LeRobot normalizer safetensors".into(),
                "no model.path: the built-in random-weight demo, seeded by model.seed".into(),
            ],
        },
    }
}

/// Loads the backbone and expert of `config` (`model.path`, or the demo for `model.seed`).
pub fn load_model(
    config: &Config,
    device: &Device,
) -> Result<(Pi05Backbone, Pi05Expert), Pi05Error> {
    let key = config.model.unnorm_key.as_deref();
    match &config.model.path {
        Some(path) => build_model(device, Pi05Checkpoint::open(path, key)?),
        None => {
            let dims = demo::dims_from_config(config.model.demo.as_ref())?;
            let ckpt = demo::demo_checkpoint_with(config.model.seed, &dims)?;
            let (mut backbone, expert) = build_model(device, ckpt)?;
            backbone.set_description(format!(
                "π0.5 built-in demo (random weights, seed {}): same structure, {} dimensions",
                config.model.seed,
                if config.model.demo.is_some() {
                    "[model.demo]"
                } else {
                    "tiny"
                }
            ));
            Ok((backbone, expert))
        }
    }
}

/// The typed policy.
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_pi05_policy(config: &Config, device: Device) -> Result<Pi05Policy, EngineError> {
    config.model.refuse_unused_keys(ADAPTER_NAME, &[])?;
    let (backbone, expert) = load_model(config, &device)?;
    let settings = EngineSettings::from_config(config, backbone.prunable_blocks())?;
    EcoPolicy::new(backbone, expert, device, settings)
}

/// The registry's [`ecovla_core::registry::PolicyFactory`].
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_policy(config: &Config, device: Device) -> Result<Box<dyn Policy>, EngineError> {
    Ok(Box::new(build_pi05_policy(config, device)?))
}
