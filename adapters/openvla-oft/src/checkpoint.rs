//! The OpenVLA-OFT checkpoint directory (`docs/checkpoints.md`):
//!
//! ```text
//! config.json                                 OpenVLAConfig (text_config, timm ids, …)
//! model.safetensors.index.json + model-0000k-of-0000N.safetensors   (bf16 stays bf16)
//! preprocessor_config.json                    image normalisation (tvf_normalize_params)
//! tokenizer.json                              Llama-2 tokenizer
//! dataset_statistics.json                     {unnorm_key: {action, proprio}}
//! action_head--<step>_checkpoint.pt           L1 regression MLPResNet (`module.` prefix)
//! proprio_projector--<step>_checkpoint.pt     optional: proprio token (`module.` prefix)
//! ```
//! Variants this adapter does not run are refused with the file that betrays them:
//! `vision_backbone--*.pt` (FiLM, OFT+) and `noisy_action_projector--*.pt` (diffusion head).

use std::path::{Path, PathBuf};

use ecovla_checkpoint::{Checkpoint, LoadOptions, NameRemap};
use ecovla_nn::openvla::DatasetStatistics;
use ecovla_nn::LoadError;

use crate::config::OpenVlaConfig;
use crate::error::OftError;

pub const CONFIG_FILE: &str = "config.json";
pub const PREPROCESSOR_FILE: &str = "preprocessor_config.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub const STATISTICS_FILE: &str = "dataset_statistics.json";
pub const ACTION_HEAD_PATTERN: &str = "action_head--*.pt";
pub const PROPRIO_PATTERN: &str = "proprio_projector--*.pt";
pub const FILM_PATTERN: &str = "vision_backbone--*.pt";
pub const DIFFUSION_PATTERN: &str = "noisy_action_projector--*.pt";

/// The paths of one checkpoint directory.
#[derive(Debug, Clone, PartialEq)]
pub struct OftFiles {
    pub dir: PathBuf,
    pub config: PathBuf,
    pub preprocessor: PathBuf,
    pub tokenizer: PathBuf,
    pub statistics: PathBuf,
    pub action_head: PathBuf,
    pub proprio_projector: Option<PathBuf>,
}

/// Files in `dir` named `{prefix}*{suffix}` (a one-star glob), sorted.
fn matching(dir: &Path, pattern: &str) -> Result<Vec<PathBuf>, OftError> {
    let (prefix, suffix) = pattern.split_once('*').expect("patterns have one star");
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| OftError::io(dir, e))? {
        let path = entry.map_err(|e| OftError::io(dir, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        if path.is_file()
            && name.len() >= prefix.len() + suffix.len()
            && name.starts_with(prefix)
            && name.ends_with(suffix)
        {
            found.push(path);
        }
    }
    found.sort();
    Ok(found)
}

/// At most one file matching `pattern`; more is ambiguous.
fn at_most_one(dir: &Path, pattern: &str, what: &str) -> Result<Option<PathBuf>, OftError> {
    let mut found = matching(dir, pattern)?;
    if found.len() > 1 {
        return Err(OftError::UnsupportedVariant {
            file: found[1].clone(),
            variant: format!("several {what} files"),
            detail: format!(
                "{} files match `{pattern}` ({}); keep exactly one",
                found.len(),
                found
                    .iter()
                    .filter_map(|p| p.file_name().and_then(|n| n.to_str()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    Ok(found.pop())
}

impl OftFiles {
    /// Finds every file of the layout in `dir`, refusing unsupported variants.
    pub fn discover(dir: &Path) -> Result<Self, OftError> {
        if !dir.is_dir() {
            return Err(OftError::io(
                dir,
                std::io::Error::new(std::io::ErrorKind::NotFound, "not a checkpoint directory"),
            ));
        }
        if let Some(f) = matching(dir, FILM_PATTERN)?.into_iter().next() {
            return Err(OftError::UnsupportedVariant {
                file: f,
                variant: "FiLM (OFT+) vision backbone".into(),
                detail: "FiLM-conditioned ViT blocks with unmerged LoRA are not implemented; \
                         use a checkpoint without vision_backbone--*.pt"
                    .into(),
            });
        }
        if let Some(f) = matching(dir, DIFFUSION_PATTERN)?.into_iter().next() {
            return Err(OftError::UnsupportedVariant {
                file: f,
                variant: "diffusion action head".into(),
                detail: "the DDIM diffusion head (noisy action projector) is not implemented; \
                         only the L1 regression head is"
                    .into(),
            });
        }
        let required = |name: &str, what: &str| -> Result<PathBuf, OftError> {
            let p = dir.join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(OftError::MissingFile {
                    dir: dir.to_path_buf(),
                    what: what.into(),
                    pattern: name.into(),
                })
            }
        };
        let action_head =
            at_most_one(dir, ACTION_HEAD_PATTERN, "action head")?.ok_or_else(|| {
                OftError::MissingFile {
                    dir: dir.to_path_buf(),
                    what: "the L1 regression action head".into(),
                    pattern: ACTION_HEAD_PATTERN.into(),
                }
            })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            config: required(CONFIG_FILE, "the model config")?,
            preprocessor: required(PREPROCESSOR_FILE, "the image processor config")?,
            tokenizer: required(TOKENIZER_FILE, "the tokenizer")?,
            statistics: required(STATISTICS_FILE, "the dataset statistics")?,
            action_head,
            proprio_projector: at_most_one(dir, PROPRIO_PATTERN, "proprio projector")?,
        })
    }
}

/// Everything of a checkpoint, parsed and memory-mapped, before the model is built.
pub struct OftCheckpoint {
    pub files: OftFiles,
    pub config: OpenVlaConfig,
    pub statistics: DatasetStatistics,
    pub preprocessor: serde_json::Value,
    pub tokenizer: tokenizers::Tokenizer,
    /// The merged VLA (vision, projector, LLM).
    pub model: Checkpoint,
    /// The action head, `module.` stripped.
    pub action_head: Checkpoint,
    /// The proprio projector, `module.` stripped.
    pub proprio_projector: Option<Checkpoint>,
    /// A built-in demo keeps its generated files alive here.
    pub(crate) _keep: Option<tempfile::TempDir>,
}

pub(crate) fn open_pt(path: &Path) -> Result<Checkpoint, OftError> {
    let opts = LoadOptions::default().remap(NameRemap::new().strip_prefix("module."));
    Ok(Checkpoint::open_with(path, &opts)?)
}

pub(crate) fn load_tokenizer(path: &Path) -> Result<tokenizers::Tokenizer, OftError> {
    tokenizers::Tokenizer::from_file(path).map_err(|e| {
        LoadError::Tokenizer {
            file: path.to_path_buf(),
            detail: e.to_string(),
        }
        .into()
    })
}

impl OftCheckpoint {
    /// Opens the directory `dir`.
    pub fn open(dir: &Path) -> Result<Self, OftError> {
        let files = OftFiles::discover(dir)?;
        let config = OpenVlaConfig::load(&files.config)?;
        let statistics = DatasetStatistics::load(&files.statistics)?;
        let preprocessor = ecovla_nn::files::read_json(&files.preprocessor)?;
        let tokenizer = load_tokenizer(&files.tokenizer)?;
        let model = Checkpoint::open(dir)?;
        let action_head = open_pt(&files.action_head)?;
        let proprio_projector = files
            .proprio_projector
            .as_deref()
            .map(open_pt)
            .transpose()?;
        Ok(Self {
            files,
            config,
            statistics,
            preprocessor,
            tokenizer,
            model,
            action_head,
            proprio_projector,
            _keep: None,
        })
    }
}
