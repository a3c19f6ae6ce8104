//! Serde types mirroring the files of an OpenVLA-OFT checkpoint directory
//! (`docs/architectures.md`): `config.json` (`OpenVLAConfig`, with the Llama's
//! `text_config` as [`LlamaConfig`]), and the platform constants OFT picks by name. The
//! dataset statistics and their (un)normalization are the OpenVLA family's
//! (`ecovla_nn::openvla`); `preprocessor_config.json` is passed to the Prismatic image
//! transform.
//!
//! Extension (documented in `docs/checkpoints.md`): the real config names its vision
//! towers only by timm id (`timm_model_ids`), which fixes their dimensions. A
//! small-dimension tower is described by the optional key
//! `"timm_model_args": {"<timm id>": {<timm.create_model kwargs>}}`; absent means the real
//! dimensions of the known ids. The kwargs are handed to `VitConfig::from_timm_args`
//! unchanged.

use std::collections::BTreeMap;
use std::path::Path;

use ecovla_nn::files::read_json;
use ecovla_nn::openvla::NormalizationType;
use ecovla_nn::{LlamaConfig, LoadError};
use serde::Deserialize;

/// `config.json` of an OFT checkpoint (`OpenVLAConfig`, `model_type "openvla"`). Keys this
/// adapter does not read (`norm_stats`, `n_action_bins`, `auto_map`, …) are ignored; the
/// `norm_stats` in it are the base model's and never used.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct OpenVlaConfig {
    #[serde(default)]
    pub model_type: Option<String>,
    #[serde(default)]
    pub vision_backbone_id: Option<String>,
    #[serde(default)]
    pub llm_backbone_id: Option<String>,
    pub arch_specifier: String,
    pub use_fused_vision_backbone: bool,
    #[serde(default)]
    pub image_resize_strategy: Option<String>,
    pub image_sizes: Vec<usize>,
    pub timm_model_ids: Vec<String>,
    #[serde(default)]
    pub timm_override_act_layers: Vec<Option<String>>,
    #[serde(default)]
    pub text_config: LlamaConfig,
    #[serde(default)]
    pub pad_token_id: Option<i64>,
    #[serde(default)]
    pub pad_to_multiple_of: Option<usize>,
    /// Extension: timm kwargs per timm id for small towers (see the module docs).
    #[serde(default)]
    pub timm_model_args: Option<BTreeMap<String, serde_json::Value>>,
}

impl OpenVlaConfig {
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let cfg: Self = read_json(path)?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Refuses what this adapter does not implement, naming the key.
    pub fn validate(&self, path: &Path) -> Result<(), LoadError> {
        let key = |key: &str, detail: String| LoadError::key(path, key, detail);
        if let Some(t) = &self.model_type {
            if t != "openvla" {
                return Err(key(
                    "model_type",
                    format!("expected \"openvla\", found {t:?}"),
                ));
            }
        }
        if !self.use_fused_vision_backbone || self.timm_model_ids.len() != 2 {
            return Err(key(
                "use_fused_vision_backbone",
                format!(
                    "only the fused DINOv2 + SigLIP backbone is supported (found use_fused_vision_backbone = {}, {} timm ids)",
                    self.use_fused_vision_backbone,
                    self.timm_model_ids.len()
                ),
            ));
        }
        if !self.arch_specifier.ends_with("fused-gelu-mlp") {
            return Err(key(
                "arch_specifier",
                format!(
                    "only the fused GELU MLP projector is supported, found {:?}",
                    self.arch_specifier
                ),
            ));
        }
        if let Some(act) = self.timm_override_act_layers.iter().flatten().next() {
            return Err(key(
                "timm_override_act_layers",
                format!("{act:?} (only null, timm's exact-erf GELU, is supported)"),
            ));
        }
        if self.image_sizes.iter().any(|&s| s != 224) {
            return Err(key(
                "image_sizes",
                format!(
                    "only 224 px towers are supported, found {:?}",
                    self.image_sizes
                ),
            ));
        }
        if let Some(s) = &self.image_resize_strategy {
            if s != "resize-naive" {
                return Err(key(
                    "image_resize_strategy",
                    format!("only \"resize-naive\" is supported, found {s:?}"),
                ));
            }
        }
        self.text_config.validate(path, "text_config")?;
        Ok(())
    }

    /// The timm kwargs the extension key gives for `id`, if any.
    pub fn timm_args(&self, id: &str) -> Option<&serde_json::Value> {
        self.timm_model_args.as_ref().and_then(|m| m.get(id))
    }
}

/// The platform constants OFT picks by matching "libero"/"aloha"/"bridge"
/// (`moojink/openvla-oft: prismatic/vla/constants.py`). Upstream matches the command line; we match the
/// `unnorm_key`, then the checkpoint path, with the same order and the same default
/// (LIBERO). Only the chunk length and the normalization type are taken from here: the
/// action and proprio dimensions are read from the head and projector shapes and checked
/// against the statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct PlatformConstants {
    pub name: &'static str,
    pub num_actions_chunk: usize,
    pub action_dim: usize,
    pub proprio_dim: usize,
    pub normalization: NormalizationType,
}

pub const LIBERO: PlatformConstants = PlatformConstants {
    name: "LIBERO",
    num_actions_chunk: 8,
    action_dim: 7,
    proprio_dim: 8,
    normalization: NormalizationType::BoundsQ99,
};
pub const ALOHA: PlatformConstants = PlatformConstants {
    name: "ALOHA",
    num_actions_chunk: 25,
    action_dim: 14,
    proprio_dim: 14,
    normalization: NormalizationType::Bounds,
};
pub const BRIDGE: PlatformConstants = PlatformConstants {
    name: "BRIDGE",
    num_actions_chunk: 5,
    action_dim: 7,
    proprio_dim: 7,
    normalization: NormalizationType::BoundsQ99,
};

/// `detect_robot_platform` over the given strings (first match in libero, aloha, bridge
/// order over their concatenation; default LIBERO).
pub fn detect_platform<'a>(hints: impl IntoIterator<Item = &'a str>) -> PlatformConstants {
    let text = hints
        .into_iter()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase();
    if text.contains("libero") {
        LIBERO
    } else if text.contains("aloha") {
        ALOHA
    } else if text.contains("bridge") {
        BRIDGE
    } else {
        LIBERO
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_config_defaults_are_transformers_4_40_1() {
        let cfg: OpenVlaConfig = serde_json::from_str(
            r#"{"arch_specifier":"no-align+fused-gelu-mlp","use_fused_vision_backbone":true,
                "image_sizes":[224,224],"timm_model_ids":["a","b"],
                "text_config":{"model_type":"llama","pad_token_id":32000,"vocab_size":32064}}"#,
        )
        .unwrap();
        let t = &cfg.text_config;
        assert_eq!(
            (
                t.hidden_size,
                t.num_hidden_layers,
                t.num_attention_heads,
                t.kv_heads()
            ),
            (4096, 32, 32, 32)
        );
        assert_eq!((t.intermediate_size, t.vocab_size), (11008, 32064));
        assert_eq!((t.rms_norm_eps, t.rope_theta), (1e-6, 10000.0));
        cfg.validate(Path::new("config.json")).unwrap();
    }

    #[test]
    fn platform_detection_matches_constants_py() {
        assert_eq!(
            detect_platform(["libero_spatial_no_noops"]).num_actions_chunk,
            8
        );
        assert_eq!(
            detect_platform(["aloha_put_x_into_pot"]).num_actions_chunk,
            25
        );
        assert_eq!(detect_platform(["bridge_orig"]).num_actions_chunk, 5);
        assert_eq!(detect_platform(["something"]).name, "LIBERO");
    }
}
