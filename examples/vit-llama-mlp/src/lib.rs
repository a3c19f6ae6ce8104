//! An example ecovla adapter, written the way a user would write one in their own crate:
//! a ViT-style patch encoder, a small causal Llama backbone and an MLP action head.
//!
//! ```text
//! cameras ─ box-resize 32×32, [-1, 1] ─ patchify 8×8 (conv) + pos-embed ─ 1 encoder block
//!        ─ projector ─┐
//! state ─ state_proj ─┤ LLM input: [visual tokens; state token; prompt bytes; action query]
//! prompt ─ bytes ─────┘   └─ 2 causal Llama layers (RoPE) ─ final RMSNorm ─ last position
//!                                                                     └─ MLP head ─ actions
//! ```
//!
//! Only the LLM's decoder layers are prunable (attention heads, MLP channels), which is
//! what the engine (EAP / Wanda-sp) sees through [`Backbone::prunable_blocks`].
//!
//! It builds both ways: as an rlib registered statically ([`entry`] in an
//! `AdapterRegistry`) and as a `cdylib` that `ecovla --plugin` loads (the
//! [`ecovla_plugin::export_plugin!`] line at the bottom). Weights come from a checkpoint
//! directory (`model.path`: `config.json` + `model.safetensors`, see [`model`]) or, without
//! `model.path`, from a deterministic random-weight demo written by [`demo`].
//!
//! Fault injection (for the plugin tests, documented so nobody is surprised): a step whose
//! prompt is exactly [`PANIC_PROMPT`] panics inside the adapter. The plugin boundary must
//! turn that into an error; nothing else in the adapter panics on purpose.

pub mod demo;
pub mod model;

use ecovla_core::config::Config;
use ecovla_core::engine::{EcoPolicy, EngineError, EngineSettings};
use ecovla_core::model::{Backbone, Policy};
use ecovla_core::registry::{AdapterDescriptor, AdapterEntry, AdapterInfo, AdapterOrigin};
use ecovla_kernels::Device;

pub use model::{ExampleBackbone, ExampleConfig, MlpHead};

/// The registry name.
pub const ADAPTER_NAME: &str = "vit-llama-mlp";

/// A step with exactly this prompt panics inside the adapter (a test hook, see above).
pub const PANIC_PROMPT: &str = "ecovla-example: panic in this step";

/// The policy type: the engine over this backbone and head.
pub type ExamplePolicy = EcoPolicy<ExampleBackbone, MlpHead>;

/// The registry entry without its info (what [`ecovla_core::registry::AdapterRegistry`]
/// needs to build policies).
pub fn descriptor() -> AdapterDescriptor {
    AdapterDescriptor {
        name: ADAPTER_NAME.into(),
        description: "Example: ViT patch encoder + 2-layer causal Llama + MLP action head \
                      (no model.path: built-in random-weight demo)"
            .into(),
        origin: AdapterOrigin::Static,
        build: Some(build_policy),
    }
}

/// The registry entry with its config defaults and what it can load.
pub fn entry() -> AdapterEntry {
    AdapterEntry {
        descriptor: descriptor(),
        info: AdapterInfo {
            config_defaults: include_str!("../config.toml").to_string(),
            loads: vec![
                "model.path: a directory with config.json (ExampleConfig) and \
                 model.safetensors (HF-style names, f32/bf16/f16)"
                    .into(),
                "no model.path: the built-in random-weight demo, seeded by model.seed".into(),
            ],
        },
    }
}

/// The typed policy of `config`.
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_example_policy(config: &Config, device: Device) -> Result<ExamplePolicy, EngineError> {
    let (backbone, head) = match &config.model.path {
        Some(path) => model::load(path, &device)?,
        None => {
            let dir = demo::write_demo(config.model.seed)?;
            let (mut b, h) = model::load(dir.path(), &device)?;
            b.keep_alive(dir);
            (b, h)
        }
    };
    let settings = EngineSettings::from_config(config, backbone.prunable_blocks())?;
    EcoPolicy::new(backbone, head, device, settings)
}

/// The registry's [`ecovla_core::registry::PolicyFactory`].
#[allow(clippy::result_large_err)] // EngineError is the registry's signature
pub fn build_policy(config: &Config, device: Device) -> Result<Box<dyn Policy>, EngineError> {
    Ok(Box::new(build_example_policy(config, device)?))
}

// The plugin entry point `ecovla_plugin_entry_v1` (used when built as a cdylib).
ecovla_plugin::export_plugin!(entry);
