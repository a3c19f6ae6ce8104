//! The checkpoint's `config.json` (LeRobot `PI05Config` keys, `huggingface/lerobot:
//! src/lerobot/policies/pi05/configuration_pi05.py`) and the model sizes it implies.
//!
//! Read keys: `type` (must be `pi05` when present), `paligemma_variant` (`gemma_2b`),
//! `action_expert_variant` (`gemma_300m`), `chunk_size`, `num_inference_steps`,
//! `min_period`, `max_period`, `tokenizer_max_length`, `input_features` (cameras: entries of
//! type `VISUAL`, in key order; the state: `observation.state`), `output_features.action`
//! (the robot's action dimension), and `discrete_state_input` (openpi's switch; LeRobot
//! always puts the state in the prompt, so the default is `true`).
//!
//! The variant names fix the sizes (LeRobot rejects any other). A small model of the
//! same structure states its sizes in the extension key `ecovla_sizes` (`vision`, `prefix`,
//! `expert`: objects with `hidden`, `layers`, `heads`, `intermediate` and, for the Gemma
//! towers, `head_dim`; `vocab`), which overrides the variants' sizes. Sizes are checked
//! against the tensor shapes when the model loads.

use std::path::{Path, PathBuf};

use ecovla_nn::LoadError;
use serde_json::Value;

use crate::error::Pi05Error;

/// One Gemma tower (MQA: one K/V head).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmaSize {
    pub width: usize,
    pub depth: usize,
    pub mlp: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// `gemma_2b` (the PaliGemma LM).
pub const GEMMA_2B: GemmaSize = GemmaSize {
    width: 2048,
    depth: 18,
    mlp: 16384,
    heads: 8,
    head_dim: 256,
};

/// `gemma_300m` (the action expert).
pub const GEMMA_300M: GemmaSize = GemmaSize {
    width: 1024,
    depth: 18,
    mlp: 4096,
    heads: 8,
    head_dim: 256,
};

/// The SigLIP tower's sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VisionSize {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub intermediate: usize,
}

/// So400m/14.
pub const SO400M: VisionSize = VisionSize {
    hidden: 1152,
    layers: 27,
    heads: 16,
    intermediate: 4304,
};

/// Everything the model needs from `config.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Pi05Config {
    pub file: PathBuf,
    pub vision: VisionSize,
    pub prefix: GemmaSize,
    pub expert: GemmaSize,
    pub vocab: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub chunk_size: usize,
    pub num_steps: usize,
    pub min_period: f64,
    pub max_period: f64,
    pub max_token_len: usize,
    /// Camera feature names, in slot order.
    pub cameras: Vec<String>,
    /// The robot's state dimension (`observation.state`), if configured.
    pub state_dim: Option<usize>,
    /// The robot's action dimension (`output_features.action`), if configured.
    pub action_dim: Option<usize>,
    pub discrete_state_input: bool,
}

fn variant(
    file: &Path,
    key: &str,
    v: Option<&Value>,
    default: &str,
) -> Result<GemmaSize, Pi05Error> {
    match v.map(|v| v.as_str()) {
        None => variant_size(file, key, default),
        Some(Some(s)) => variant_size(file, key, s),
        Some(None) => Err(Pi05Error::key(file, key, "expected a string")),
    }
}

fn variant_size(file: &Path, key: &str, name: &str) -> Result<GemmaSize, Pi05Error> {
    match name {
        "gemma_2b" => Ok(GEMMA_2B),
        "gemma_300m" => Ok(GEMMA_300M),
        other => Err(Pi05Error::key(
            file,
            key,
            format!("unknown variant `{other}` (π0.5 uses gemma_2b and gemma_300m)"),
        )),
    }
}

fn usize_of(file: &Path, key: &str, v: &Value) -> Result<usize, Pi05Error> {
    v.as_u64()
        .map(|n| n as usize)
        .filter(|&n| n > 0)
        .ok_or_else(|| Pi05Error::key(file, key, format!("expected a positive integer, found {v}")))
}

fn opt_usize(file: &Path, obj: &Value, key: &str, default: usize) -> Result<usize, Pi05Error> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(v) => usize_of(file, key, v),
    }
}

fn opt_f64(file: &Path, obj: &Value, key: &str, default: f64) -> Result<f64, Pi05Error> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(v) => v.as_f64().filter(|x| *x > 0.0).ok_or_else(|| {
            Pi05Error::key(file, key, format!("expected a positive number, found {v}"))
        }),
    }
}

/// The last entry of a feature's `shape`.
fn feature_dim(file: &Path, key: &str, f: &Value) -> Result<usize, Pi05Error> {
    let shape = f
        .get("shape")
        .and_then(Value::as_array)
        .ok_or_else(|| Pi05Error::key(file, format!("{key}.shape"), "expected an array"))?;
    let last = shape
        .last()
        .ok_or_else(|| Pi05Error::key(file, format!("{key}.shape"), "empty"))?;
    usize_of(file, &format!("{key}.shape"), last)
}

impl Pi05Config {
    /// Reads `config.json`.
    pub fn load(path: &Path) -> Result<Self, Pi05Error> {
        let text = std::fs::read_to_string(path).map_err(|e| Pi05Error::io(path, e))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| LoadError::Json {
            file: path.to_path_buf(),
            detail: e.to_string(),
        })?;
        Self::from_value(path, &v)
    }

    /// Parses a `config.json` value; `file` names it in errors.
    pub fn from_value(file: &Path, v: &Value) -> Result<Self, Pi05Error> {
        if let Some(t) = v.get("type") {
            if t.as_str() != Some("pi05") {
                return Err(Pi05Error::key(
                    file,
                    "type",
                    format!("expected \"pi05\", found {t}"),
                ));
            }
        }
        let mut prefix = variant(
            file,
            "paligemma_variant",
            v.get("paligemma_variant"),
            "gemma_2b",
        )?;
        let mut expert = variant(
            file,
            "action_expert_variant",
            v.get("action_expert_variant"),
            "gemma_300m",
        )?;
        let mut vision = SO400M;
        let mut vocab = 257_152;
        if let Some(s) = v.get("ecovla_sizes") {
            let tower = |name: &str| -> Result<Option<[usize; 5]>, Pi05Error> {
                let Some(t) = s.get(name) else {
                    return Ok(None);
                };
                let k = |f: &str| {
                    let key = format!("ecovla_sizes.{name}.{f}");
                    t.get(f)
                        .ok_or_else(|| Pi05Error::key(file, &key, "missing"))
                        .and_then(|x| usize_of(file, &key, x))
                };
                let hd = if name == "vision" { 0 } else { k("head_dim")? };
                Ok(Some([
                    k("hidden")?,
                    k("layers")?,
                    k("heads")?,
                    k("intermediate")?,
                    hd,
                ]))
            };
            if let Some([hidden, layers, heads, intermediate, _]) = tower("vision")? {
                vision = VisionSize {
                    hidden,
                    layers,
                    heads,
                    intermediate,
                };
            }
            for (name, g) in [("prefix", &mut prefix), ("expert", &mut expert)] {
                if let Some([width, depth, heads, mlp, head_dim]) = tower(name)? {
                    *g = GemmaSize {
                        width,
                        depth,
                        mlp,
                        heads,
                        head_dim,
                    };
                }
            }
            vocab = opt_usize(file, s, "vocab", vocab)?;
        }
        if prefix.depth != expert.depth
            || prefix.heads != expert.heads
            || prefix.head_dim != expert.head_dim
        {
            return Err(Pi05Error::key(
                file,
                "action_expert_variant",
                format!(
                    "the expert must match the prefix in depth, heads and head_dim ({prefix:?} vs {expert:?})"
                ),
            ));
        }
        if prefix.head_dim % 2 != 0 {
            return Err(Pi05Error::key(
                file,
                "ecovla_sizes.prefix.head_dim",
                "must be even (RoPE)",
            ));
        }
        let image_size = match v.get("image_resolution") {
            None | Some(Value::Null) => 224,
            Some(Value::Array(a)) if a.len() == 2 && a[0] == a[1] => {
                usize_of(file, "image_resolution", &a[0])?
            }
            Some(other) => {
                return Err(Pi05Error::key(
                    file,
                    "image_resolution",
                    format!("expected a square [S, S], found {other}"),
                ))
            }
        };
        let mut cameras = Vec::new();
        let mut state_dim = None;
        if let Some(f) = v.get("input_features").and_then(Value::as_object) {
            for (name, feat) in f {
                match feat.get("type").and_then(Value::as_str) {
                    Some("VISUAL") => cameras.push(name.clone()),
                    Some("STATE") => {
                        state_dim =
                            Some(feature_dim(file, &format!("input_features.{name}"), feat)?)
                    }
                    _ => {}
                }
            }
        }
        if cameras.is_empty() {
            cameras = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
                .map(|c| format!("observation.images.{c}"))
                .to_vec();
        }
        let action_dim = match v.get("output_features").and_then(|o| o.get("action")) {
            Some(a) => Some(feature_dim(file, "output_features.action", a)?),
            None => None,
        };
        let discrete_state_input = match v.get("discrete_state_input") {
            None | Some(Value::Null) => true,
            Some(Value::Bool(b)) => *b,
            Some(other) => {
                return Err(Pi05Error::key(
                    file,
                    "discrete_state_input",
                    format!("expected a boolean, found {other}"),
                ))
            }
        };
        let cfg = Self {
            file: file.to_path_buf(),
            vision,
            prefix,
            expert,
            vocab,
            image_size,
            patch_size: 14,
            chunk_size: opt_usize(file, v, "chunk_size", 50)?,
            num_steps: opt_usize(file, v, "num_inference_steps", 10)?,
            min_period: opt_f64(file, v, "min_period", 4e-3)?,
            max_period: opt_f64(file, v, "max_period", 4.0)?,
            max_token_len: opt_usize(file, v, "tokenizer_max_length", 200)?,
            cameras,
            state_dim,
            action_dim,
            discrete_state_input,
        };
        if !cfg.image_size.is_multiple_of(cfg.patch_size) {
            return Err(Pi05Error::key(
                file,
                "image_resolution",
                "must be a multiple of the patch size 14",
            ));
        }
        Ok(cfg)
    }

    pub fn siglip(&self) -> ecovla_nn::SiglipVisionConfig {
        ecovla_nn::SiglipVisionConfig {
            hidden: self.vision.hidden,
            layers: self.vision.layers,
            heads: self.vision.heads,
            intermediate: self.vision.intermediate,
            patch_size: self.patch_size,
            image_size: self.image_size,
            ln_eps: 1e-6,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn real_variants_and_lerobot_features() {
        let v = json!({"type": "pi05", "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m", "chunk_size": 50,
            "input_features": {
                "observation.images.base_0_rgb": {"type": "VISUAL", "shape": [3, 224, 224]},
                "observation.images.left_wrist_0_rgb": {"type": "VISUAL", "shape": [3, 224, 224]},
                "observation.state": {"type": "STATE", "shape": [8]}},
            "output_features": {"action": {"type": "ACTION", "shape": [7]}}});
        let c = Pi05Config::from_value(Path::new("config.json"), &v).unwrap();
        assert_eq!(
            (c.prefix, c.expert, c.vision),
            (GEMMA_2B, GEMMA_300M, SO400M)
        );
        assert_eq!(c.cameras.len(), 2);
        assert_eq!((c.state_dim, c.action_dim), (Some(8), Some(7)));
        assert!(c.discrete_state_input);
        assert_eq!((c.num_steps, c.max_token_len, c.vocab), (10, 200, 257_152));
    }

    #[test]
    fn errors_name_the_key() {
        let bad = |v: Value, key: &str| {
            let e = Pi05Config::from_value(Path::new("cfg.json"), &v)
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains("cfg.json"), "{e}");
        };
        bad(json!({"type": "pi0"}), "`type`");
        bad(
            json!({"paligemma_variant": "gemma_7b"}),
            "paligemma_variant",
        );
        bad(
            json!({"ecovla_sizes": {"prefix": {"hidden": 8}}}),
            "ecovla_sizes.prefix.head_dim",
        );
        bad(json!({"chunk_size": 0}), "chunk_size");
    }
}
