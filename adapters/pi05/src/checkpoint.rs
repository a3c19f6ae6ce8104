//! The files of a π0.5 checkpoint directory (`docs/checkpoints.md`):
//! `model.safetensors` (openpi-PyTorch / LeRobot naming, an optional `model.` prefix is
//! stripped), `config.json`, `tokenizer.json` (PaliGemma), and the normalization statistics:
//! openpi `norm_stats.json` (top level or `assets/<asset_id>/`, the asset chosen by
//! `unnorm_key` when there are several) or LeRobot `policy_*normalizer_processor.safetensors`.

use std::path::{Path, PathBuf};

use ecovla_checkpoint::{Checkpoint, LoadOptions, NameRemap};
use ecovla_nn::LoadError;

use crate::config::Pi05Config;
use crate::error::Pi05Error;
use crate::norm::NormStats;

pub const MODEL_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub const NORM_STATS_FILE: &str = "norm_stats.json";

/// The PaliGemma tensors' prefix (after the optional `model.`).
pub const PALIGEMMA: &str = "paligemma_with_expert.paligemma";
/// The expert's prefix.
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";

/// An opened checkpoint directory.
pub struct Pi05Checkpoint {
    pub dir: PathBuf,
    pub config: Pi05Config,
    pub model: Checkpoint,
    pub tokenizer: tokenizers::Tokenizer,
    pub tokenizer_file: PathBuf,
    pub norm: NormStats,
    pub(crate) _keep: Option<tempfile::TempDir>,
}

pub(crate) fn load_tokenizer(path: &Path) -> Result<tokenizers::Tokenizer, Pi05Error> {
    tokenizers::Tokenizer::from_file(path).map_err(|e| {
        LoadError::Tokenizer {
            file: path.to_path_buf(),
            detail: e.to_string(),
        }
        .into()
    })
}

fn find_norm_stats(dir: &Path, unnorm_key: Option<&str>) -> Result<NormStats, Pi05Error> {
    let top = dir.join(NORM_STATS_FILE);
    if top.is_file() {
        return NormStats::from_openpi_json(&top);
    }
    let assets = dir.join("assets");
    let mut found: Vec<PathBuf> = Vec::new();
    if assets.is_dir() {
        for e in std::fs::read_dir(&assets).map_err(|e| Pi05Error::io(&assets, e))? {
            let p = e
                .map_err(|e| Pi05Error::io(&assets, e))?
                .path()
                .join(NORM_STATS_FILE);
            if p.is_file() {
                found.push(p);
            }
        }
    }
    found.sort();
    if !found.is_empty() {
        let asset = |p: &PathBuf| {
            p.parent()
                .and_then(|a| a.file_name())
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        let pick = match unnorm_key {
            Some(k) => found.iter().find(|p| asset(p) == k).ok_or_else(|| {
                Pi05Error::key(
                    &assets,
                    "unnorm_key",
                    format!(
                        "no assets/{k}/norm_stats.json; available: {}",
                        found.iter().map(asset).collect::<Vec<_>>().join(", ")
                    ),
                )
            })?,
            None if found.len() == 1 => &found[0],
            None => {
                return Err(Pi05Error::key(
                    &assets,
                    "unnorm_key",
                    format!(
                        "several assets, set model.unnorm_key to one of: {}",
                        found.iter().map(asset).collect::<Vec<_>>().join(", ")
                    ),
                ))
            }
        };
        return NormStats::from_openpi_json(pick);
    }
    let mut lerobot: Vec<PathBuf> = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| Pi05Error::io(dir, e))? {
        let p = e.map_err(|e| Pi05Error::io(dir, e))?.path();
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if name.starts_with("policy_") && name.ends_with("normalizer_processor.safetensors") {
            lerobot.push(p);
        }
    }
    if lerobot.is_empty() {
        return Err(Pi05Error::MissingFile {
            dir: dir.to_path_buf(),
            what: "normalization statistics".into(),
            looked_for: "norm_stats.json, assets/*/norm_stats.json, \
                         policy_*normalizer_processor.safetensors"
                .into(),
        });
    }
    // The postprocessor (unnormalizer) first: it is what the actions use.
    lerobot.sort_by_key(|p| !p.to_string_lossy().contains("postprocessor"));
    NormStats::from_lerobot(&lerobot)
}

impl Pi05Checkpoint {
    /// Opens `dir`.
    pub fn open(dir: &Path, unnorm_key: Option<&str>) -> Result<Self, Pi05Error> {
        let need = |name: &str, what: &str| -> Result<PathBuf, Pi05Error> {
            let p = dir.join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(Pi05Error::MissingFile {
                    dir: dir.to_path_buf(),
                    what: what.into(),
                    looked_for: name.into(),
                })
            }
        };
        let model_file = need(MODEL_FILE, "the weights")?;
        let config = Pi05Config::load(&need(CONFIG_FILE, "the model config")?)?;
        let tokenizer_file = need(TOKENIZER_FILE, "the PaliGemma tokenizer")?;
        let tokenizer = load_tokenizer(&tokenizer_file)?;
        let norm = find_norm_stats(dir, unnorm_key)?;
        let options = LoadOptions::default().remap(NameRemap::new().strip_prefix("model."));
        let model = Checkpoint::open_with(&model_file, &options)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            config,
            model,
            tokenizer,
            tokenizer_file,
            norm,
            _keep: None,
        })
    }
}
