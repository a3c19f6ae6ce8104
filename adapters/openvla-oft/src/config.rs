//! Serde types mirroring the files of an OpenVLA-OFT checkpoint directory
//! (`vla-architectures.md` §1.1): `config.json` (`OpenVLAConfig`), `dataset_statistics.json`
//! and `preprocessor_config.json` (passed through to the Prismatic image transform).
//!
//! `text_config` holds only the keys that differ from `LlamaConfig()` defaults (§7.1), so
//! every absent key takes the **transformers 4.40.1** default: hidden 4096, 32 layers, 32
//! heads, `num_key_value_heads = num_attention_heads`, intermediate 11008,
//! `rms_norm_eps` 1e-6, `rope_theta` 10000.
//!
//! Extension (documented, DESIGN §8): the real config names its vision towers only by timm
//! id (`timm_model_ids`), which fixes their dimensions. A small-dimension tower is described
//! by the optional key `"timm_model_args": {"<timm id>": {<timm.create_model kwargs>}}`;
//! absent means the real dimensions of the known ids. The kwargs are handed to
//! `VitConfig::from_timm_args` unchanged.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Deserialize;

use crate::error::OftError;

/// Reads and parses a JSON file; errors name the file (and serde's key/line).
pub(crate) fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, OftError> {
    let text = std::fs::read_to_string(path).map_err(|e| OftError::io(path, e))?;
    parse_json(&text, path)
}

pub(crate) fn parse_json<T: DeserializeOwned>(text: &str, path: &Path) -> Result<T, OftError> {
    serde_json::from_str(text).map_err(|e| OftError::Json {
        file: path.to_path_buf(),
        detail: e.to_string(),
    })
}

/// `config.json` of an OFT checkpoint (`OpenVLAConfig`, `model_type "openvla"`). Keys this
/// adapter does not read (`norm_stats`, `n_action_bins`, `auto_map`, …) are ignored; the
/// `norm_stats` in it are the base model's and never used (§7.6).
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
    pub text_config: TextConfig,
    #[serde(default)]
    pub pad_token_id: Option<i64>,
    #[serde(default)]
    pub pad_to_multiple_of: Option<usize>,
    /// Extension: timm kwargs per timm id for small towers (see the module docs).
    #[serde(default)]
    pub timm_model_args: Option<BTreeMap<String, serde_json::Value>>,
}

/// `text_config` with the transformers 4.40.1 `LlamaConfig` defaults for absent keys.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TextConfig {
    #[serde(default = "text_defaults::model_type")]
    pub model_type: String,
    #[serde(default = "text_defaults::hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "text_defaults::intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "text_defaults::num_hidden_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "text_defaults::num_attention_heads")]
    pub num_attention_heads: usize,
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default = "text_defaults::rms_norm_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "text_defaults::rope_theta")]
    pub rope_theta: f64,
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    #[serde(default = "text_defaults::hidden_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default = "text_defaults::max_position_embeddings")]
    pub max_position_embeddings: usize,
    #[serde(default = "text_defaults::vocab_size")]
    pub vocab_size: usize,
    #[serde(default)]
    pub pad_token_id: Option<i64>,
}

impl Default for TextConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("every key has a default")
    }
}

mod text_defaults {
    pub fn model_type() -> String {
        "llama".into()
    }
    pub fn hidden_size() -> usize {
        4096
    }
    pub fn intermediate_size() -> usize {
        11008
    }
    pub fn num_hidden_layers() -> usize {
        32
    }
    pub fn num_attention_heads() -> usize {
        32
    }
    pub fn rms_norm_eps() -> f64 {
        1e-6
    }
    pub fn rope_theta() -> f64 {
        10000.0
    }
    pub fn hidden_act() -> String {
        "silu".into()
    }
    pub fn max_position_embeddings() -> usize {
        2048
    }
    pub fn vocab_size() -> usize {
        32000
    }
}

impl TextConfig {
    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

impl OpenVlaConfig {
    pub fn load(path: &Path) -> Result<Self, OftError> {
        let cfg: Self = read_json(path)?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Refuses what this adapter does not implement, naming the key.
    pub fn validate(&self, path: &Path) -> Result<(), OftError> {
        let key = |key: &str, detail: String| OftError::Key {
            file: path.to_path_buf(),
            key: key.to_string(),
            detail,
        };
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
        let t = &self.text_config;
        let tkey = |k: &str, d: String| key(&format!("text_config.{k}"), d);
        if t.model_type != "llama" {
            return Err(tkey(
                "model_type",
                format!("expected \"llama\", found {:?}", t.model_type),
            ));
        }
        if t.hidden_act != "silu" {
            return Err(tkey(
                "hidden_act",
                format!("expected \"silu\", found {:?}", t.hidden_act),
            ));
        }
        if t.attention_bias {
            return Err(tkey(
                "attention_bias",
                "Llama-2 has no attention biases".into(),
            ));
        }
        if t.rope_scaling.as_ref().is_some_and(|v| !v.is_null()) {
            return Err(tkey("rope_scaling", "RoPE scaling is not supported".into()));
        }
        if t.num_attention_heads == 0 || t.hidden_size % t.num_attention_heads != 0 {
            return Err(tkey(
                "num_attention_heads",
                format!(
                    "{} heads do not divide hidden_size {}",
                    t.num_attention_heads, t.hidden_size
                ),
            ));
        }
        if t.kv_heads() == 0 || t.num_attention_heads % t.kv_heads() != 0 {
            return Err(tkey(
                "num_key_value_heads",
                format!(
                    "{} kv heads do not divide {} heads",
                    t.kv_heads(),
                    t.num_attention_heads
                ),
            ));
        }
        if t.head_dim() % 2 != 0 {
            return Err(tkey("hidden_size", "RoPE needs an even head_dim".into()));
        }
        Ok(())
    }

    /// The timm kwargs the extension key gives for `id`, if any.
    pub fn timm_args(&self, id: &str) -> Option<&serde_json::Value> {
        self.timm_model_args.as_ref().and_then(|m| m.get(id))
    }
}

/// Statistics of one quantity (`action` or `proprio`) of one dataset.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct QuantityStats {
    #[serde(default)]
    pub mean: Option<Vec<f64>>,
    #[serde(default)]
    pub std: Option<Vec<f64>>,
    #[serde(default)]
    pub max: Option<Vec<f64>>,
    #[serde(default)]
    pub min: Option<Vec<f64>>,
    #[serde(default)]
    pub q01: Option<Vec<f64>>,
    #[serde(default)]
    pub q99: Option<Vec<f64>>,
    /// Which dimensions are normalized (default all).
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// The statistics of one `unnorm_key`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct DatasetStats {
    pub action: QuantityStats,
    #[serde(default)]
    pub proprio: Option<QuantityStats>,
    #[serde(default)]
    pub num_transitions: Option<u64>,
    #[serde(default)]
    pub num_trajectories: Option<u64>,
}

/// `dataset_statistics.json`: `{unnorm_key: DatasetStats}`.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStatistics {
    pub file: PathBuf,
    pub keys: BTreeMap<String, DatasetStats>,
}

impl DatasetStatistics {
    pub fn load(path: &Path) -> Result<Self, OftError> {
        let text = std::fs::read_to_string(path).map_err(|e| OftError::io(path, e))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, OftError> {
        Ok(Self {
            file: path.to_path_buf(),
            keys: parse_json(text, path)?,
        })
    }

    /// The statistics for `unnorm_key`; without one, the only key there is.
    pub fn select(&self, unnorm_key: Option<&str>) -> Result<(String, &DatasetStats), OftError> {
        let available = || self.keys.keys().cloned().collect::<Vec<_>>();
        match unnorm_key {
            Some(k) => self
                .keys
                .get_key_value(k)
                .map(|(k, v)| (k.clone(), v))
                .ok_or_else(|| OftError::UnnormKey {
                    file: self.file.clone(),
                    detail: format!("unnorm_key `{k}` is not in the dataset statistics"),
                    available: available(),
                }),
            None if self.keys.len() == 1 => {
                let (k, v) = self.keys.iter().next().expect("one key");
                Ok((k.clone(), v))
            }
            None => Err(OftError::UnnormKey {
                file: self.file.clone(),
                detail: format!(
                    "[model] unnorm_key is not set and the statistics hold {} keys; pick one",
                    self.keys.len()
                ),
                available: available(),
            }),
        }
    }
}

/// `ACTION_PROPRIO_NORMALIZATION_TYPE` (`prismatic/vla/constants.py`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum NormalizationType {
    /// `[min, max] → [−1, 1]` (ALOHA).
    Bounds,
    /// `[q01, q99] → [−1, 1]` (LIBERO, BRIDGE).
    BoundsQ99,
}

/// The platform constants OFT picks by matching "libero"/"aloha"/"bridge"
/// (`prismatic/vla/constants.py`, §1.2). Upstream matches the command line; we match the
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

/// Normalization bounds of one quantity: `(low, high, mask)` per dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    pub mask: Vec<bool>,
}

impl Bounds {
    /// The bounds of `q` (`what` = `action` or `proprio`, for errors) for `norm`.
    pub fn from_stats(
        q: &QuantityStats,
        norm: NormalizationType,
        file: &Path,
        key: &str,
    ) -> Result<Self, OftError> {
        let (lo_name, hi_name, lo, hi) = match norm {
            NormalizationType::BoundsQ99 => ("q01", "q99", &q.q01, &q.q99),
            NormalizationType::Bounds => ("min", "max", &q.min, &q.max),
        };
        let missing = |n: &str| OftError::Key {
            file: file.to_path_buf(),
            key: format!("{key}.{n}"),
            detail: "missing (needed by the normalization)".into(),
        };
        let low = lo.clone().ok_or_else(|| missing(lo_name))?;
        let high = hi.clone().ok_or_else(|| missing(hi_name))?;
        if low.len() != high.len() {
            return Err(OftError::Key {
                file: file.to_path_buf(),
                key: format!("{key}.{hi_name}"),
                detail: format!("has {} entries, {lo_name} has {}", high.len(), low.len()),
            });
        }
        let mask = match &q.mask {
            Some(m) if m.len() != low.len() => {
                return Err(OftError::Key {
                    file: file.to_path_buf(),
                    key: format!("{key}.mask"),
                    detail: format!("has {} entries, {lo_name} has {}", m.len(), low.len()),
                })
            }
            Some(m) => m.clone(),
            None => vec![true; low.len()],
        };
        Ok(Self { low, high, mask })
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// `normalize_proprio`: `clip(where(mask, 2·(x−lo)/(hi−lo+1e-8) − 1, x), −1, 1)` —
    /// the clip applies to every dimension, and constant dimensions are not special-cased
    /// (inference, §7.10).
    pub fn normalize(&self, x: &[f32], out: &mut [f32]) {
        for (i, (o, &v)) in out.iter_mut().zip(x).enumerate() {
            let v = v as f64;
            let n = if self.mask[i] {
                2.0 * (v - self.low[i]) / (self.high[i] - self.low[i] + 1e-8) - 1.0
            } else {
                v
            };
            *o = n.clamp(-1.0, 1.0) as f32;
        }
    }

    /// `_unnormalize_actions`: `where(mask, 0.5·(a+1)·(hi−lo+1e-8) + lo, a)`, no clip.
    pub fn unnormalize(&self, a: &[f32], out: &mut [f32]) {
        let d = self.dim();
        for (j, (o, &v)) in out.iter_mut().zip(a).enumerate() {
            let i = j % d;
            *o = if self.mask[i] {
                (0.5 * (v as f64 + 1.0) * (self.high[i] - self.low[i] + 1e-8) + self.low[i]) as f32
            } else {
                v
            };
        }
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
    fn bounds_follow_the_upstream_formulas() {
        let b = Bounds {
            low: vec![-1.0, 0.0, 2.0],
            high: vec![1.0, 4.0, 2.0],
            mask: vec![true, true, false],
        };
        let mut n = [0.0; 3];
        b.normalize(&[0.5, 5.0, 3.0], &mut n);
        assert!((n[0] - 0.5).abs() < 1e-6);
        assert_eq!(n[1], 1.0, "clipped");
        assert_eq!(n[2], 1.0, "masked dims are still clipped");
        let mut a = [0.0; 6];
        b.unnormalize(&[0.0, 0.0, 0.7, 1.0, -1.0, 3.0], &mut a);
        assert!((a[1] - 2.0).abs() < 1e-6 && a[2] == 0.7 && a[5] == 3.0);
        assert!((a[4] - 0.0).abs() < 1e-6);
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
