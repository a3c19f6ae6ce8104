//! `config.json` of a CogACT release: the training run's `TrainConfig` dumped by draccus
//! (`microsoft/CogACT: scripts/train.py`). Upstream's loader reads only `vla.base_vlm` from
//! it (`vla/load.py`); the action-model keys (`action_model_type`,
//! `future_action_window_size`, `action_dim`, …) are the run's and are checked against the
//! tensor shapes here. Keys this adapter does not read are ignored.
//!
//! Extension for small models (`docs/checkpoints.md`, the convention OpenVLA-OFT's loader
//! uses): `timm_model_args` (`{"<timm id>": {timm.create_model kwargs}}`) for small vision
//! towers, `text_config` (Llama keys, every size stated) for a small LLM, and
//! `action_model_args` (the `DiT` constructor's `depth`, `hidden_size`, `num_heads`,
//! `mlp_ratio`) for a DiT whose size is not one of DiT-S/B/L. Absent, the real sizes apply:
//! the two timm ids of `prism-dinosiglip-224px`, `meta-llama/Llama-2-7b-hf` (ε 1e-5, 32064
//! embedding rows after CogACT's `<PAD>` and the pad to a multiple of 64), and the DiT of
//! `action_model_type`.

use std::collections::BTreeMap;
use std::path::Path;

use ecovla_nn::files::read_json;
use ecovla_nn::{LlamaConfig, LoadError};
use serde::Deserialize;
use serde_json::Value;

/// The timm ids of the `dinosiglip-vit-so-224px` backbone, DINOv2 first.
pub const DINO_ID: &str = "vit_large_patch14_reg4_dinov2.lvd142m";
pub const SIGLIP_ID: &str = "vit_so400m_patch14_siglip_224";
/// The base VLMs whose vision stack this adapter implements.
pub const BASE_VLM_PREFIX: &str = "prism-dinosiglip-224px";

/// `config.json["vla"]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct VlaSection {
    pub base_vlm: String,
    #[serde(default)]
    pub vla_id: Option<String>,
}

/// `action_model_args`: the `DiT(...)` keyword arguments of a small action model.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DitArgs {
    #[serde(default)]
    pub depth: Option<usize>,
    #[serde(default)]
    pub hidden_size: Option<usize>,
    #[serde(default)]
    pub num_heads: Option<usize>,
    #[serde(default)]
    pub mlp_ratio: Option<f64>,
}

/// The DiT sizes of `action_model/models.py` (`DiT_S`, `DiT_B`, `DiT_L`): name, depth,
/// hidden, heads.
pub const DIT_SIZES: [(&str, usize, usize, usize); 3] = [
    ("DiT-S", 6, 384, 4),
    ("DiT-B", 12, 768, 12),
    ("DiT-L", 24, 1024, 16),
];

fn default_window() -> usize {
    15
}

fn default_action_dim() -> usize {
    7
}

/// `config.json` of a CogACT run directory.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct CogactConfig {
    pub vla: VlaSection,
    /// `DiT-S` / `DiT-B` / `DiT-L` (upstream's default `DiT-B`).
    #[serde(default)]
    pub action_model_type: Option<String>,
    /// T − 1: the chunk has `future_action_window_size + 1` actions.
    #[serde(default = "default_window")]
    pub future_action_window_size: usize,
    #[serde(default)]
    pub past_action_window_size: usize,
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    #[serde(default)]
    pub use_ema: bool,
    /// Extension: timm kwargs per timm id for small towers.
    #[serde(default)]
    pub timm_model_args: Option<BTreeMap<String, Value>>,
    /// Extension: the Llama sizes of a small LLM.
    #[serde(default)]
    pub text_config: Option<Value>,
    /// Extension: the DiT sizes of a small action model.
    #[serde(default)]
    pub action_model_args: Option<DitArgs>,
}

impl CogactConfig {
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let cfg: Self = read_json(path)?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Refuses what this adapter does not implement, naming the key.
    pub fn validate(&self, path: &Path) -> Result<(), LoadError> {
        let key = |key: &str, detail: String| LoadError::key(path, key, detail);
        if !self.vla.base_vlm.starts_with(BASE_VLM_PREFIX) {
            return Err(key(
                "vla.base_vlm",
                format!(
                    "{:?}: only the {BASE_VLM_PREFIX}+7b base (DINOv2 + SigLIP, Llama-2) is implemented",
                    self.vla.base_vlm
                ),
            ));
        }
        if self.past_action_window_size != 0 {
            return Err(key(
                "past_action_window_size",
                format!(
                    "{} (upstream's DiT asserts 0: the action history is not used)",
                    self.past_action_window_size
                ),
            ));
        }
        if self.action_dim < 7 {
            return Err(key(
                "action_dim",
                format!(
                    "{} (predict_action binarizes the gripper at index 6: at least 7)",
                    self.action_dim
                ),
            ));
        }
        self.llama(path)?;
        Ok(())
    }

    /// The chunk length `T = future_action_window_size + 1`.
    pub fn horizon(&self) -> usize {
        self.future_action_window_size + 1
    }

    /// The LLM's configuration: `text_config` with Llama-2-7B's ε (1e-5) and CogACT's 32064
    /// rows where it does not say otherwise.
    pub fn llama(&self, path: &Path) -> Result<LlamaConfig, LoadError> {
        let mut v = self
            .text_config
            .clone()
            .unwrap_or(Value::Object(Default::default()));
        let obj = v.as_object_mut().ok_or_else(|| {
            LoadError::key(path, "text_config", "expected a JSON object of Llama keys")
        })?;
        obj.entry("rms_norm_eps").or_insert(1e-5.into());
        obj.entry("vocab_size").or_insert(32064.into());
        let cfg: LlamaConfig = serde_json::from_value(v)
            .map_err(|e| LoadError::key(path, "text_config", e.to_string()))?;
        cfg.validate(path, "text_config")?;
        Ok(cfg)
    }

    /// The timm kwargs the extension gives for `id`, if any.
    pub fn timm_args(&self, id: &str) -> Option<&Value> {
        self.timm_model_args.as_ref().and_then(|m| m.get(id))
    }

    /// The DiT's head count for a DiT of `depth` blocks and width `hidden` (read from the
    /// shapes, which cannot tell it): `action_model_args.num_heads`, else the named size of
    /// `action_model_type`, else the known size with this width. The named size must match
    /// the shapes.
    pub fn dit_heads(&self, path: &Path, depth: usize, hidden: usize) -> Result<usize, LoadError> {
        if let Some(args) = &self.action_model_args {
            for (name, stated, found) in [
                ("depth", args.depth, depth),
                ("hidden_size", args.hidden_size, hidden),
            ] {
                if let Some(s) = stated.filter(|&s| s != found) {
                    return Err(LoadError::key(
                        path,
                        format!("action_model_args.{name}"),
                        format!("{s}, but the checkpoint's DiT has {found}"),
                    ));
                }
            }
            if let Some(h) = args.num_heads {
                if h == 0 || !hidden.is_multiple_of(h) {
                    return Err(LoadError::key(
                        path,
                        "action_model_args.num_heads",
                        format!("{h} does not divide the DiT width {hidden}"),
                    ));
                }
                return Ok(h);
            }
        }
        let by_type = self
            .action_model_type
            .as_deref()
            .and_then(|t| DIT_SIZES.iter().find(|s| s.0 == t));
        match (by_type, &self.action_model_type) {
            (Some(&(name, d, h, heads)), _) => {
                if (d, h) != (depth, hidden) {
                    return Err(LoadError::key(
                        path,
                        "action_model_type",
                        format!(
                            "{name} has depth {d} and width {h}, but the checkpoint's DiT has \
                             depth {depth} and width {hidden}"
                        ),
                    ));
                }
                Ok(heads)
            }
            (None, named) => DIT_SIZES
                .iter()
                .find(|s| s.2 == hidden)
                .map(|s| s.3)
                .ok_or_else(|| {
                    LoadError::key(
                        path,
                        "action_model_type",
                        format!(
                            "{}: a DiT of width {hidden} and depth {depth} is not DiT-S/B/L \
                             (widths 384/768/1024); state its head count in \
                             `action_model_args.num_heads`",
                            named.as_deref().unwrap_or("absent")
                        ),
                    )
                }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(extra: &str) -> CogactConfig {
        serde_json::from_str(&format!(
            r#"{{"vla": {{"base_vlm": "prism-dinosiglip-224px+7b"}}{extra}}}"#
        ))
        .unwrap()
    }

    #[test]
    fn absent_text_config_is_llama_2_7b_as_cogact_loads_it() {
        let cfg = parse("");
        let t = cfg.llama(Path::new("config.json")).unwrap();
        assert_eq!((t.hidden_size, t.num_hidden_layers), (4096, 32));
        assert_eq!((t.rms_norm_eps, t.vocab_size), (1e-5, 32064));
        assert_eq!(cfg.horizon(), 16);
    }

    #[test]
    fn dit_heads_come_from_args_type_or_width() {
        let p = Path::new("config.json");
        let b = parse(r#", "action_model_type": "DiT-B""#);
        assert_eq!(b.dit_heads(p, 12, 768).unwrap(), 12);
        let err = b.dit_heads(p, 6, 384).unwrap_err().to_string();
        assert!(
            err.contains("action_model_type") && err.contains("DiT-B"),
            "{err}"
        );
        assert_eq!(parse("").dit_heads(p, 24, 1024).unwrap(), 16);
        let tiny = parse(r#", "action_model_args": {"num_heads": 4, "depth": 2}"#);
        assert_eq!(tiny.dit_heads(p, 2, 32).unwrap(), 4);
        assert!(tiny.dit_heads(p, 3, 32).is_err());
        let err = parse("").dit_heads(p, 2, 32).unwrap_err().to_string();
        assert!(err.contains("action_model_args.num_heads"), "{err}");
    }

    #[test]
    fn other_base_vlms_and_action_histories_are_refused() {
        let p = Path::new("config.json");
        let cfg: CogactConfig =
            serde_json::from_str(r#"{"vla": {"base_vlm": "siglip-224px+7b"}}"#).unwrap();
        assert!(cfg
            .validate(p)
            .unwrap_err()
            .to_string()
            .contains("vla.base_vlm"));
        let cfg = parse(r#", "past_action_window_size": 2"#);
        assert!(cfg
            .validate(p)
            .unwrap_err()
            .to_string()
            .contains("past_action_window_size"));
    }
}
