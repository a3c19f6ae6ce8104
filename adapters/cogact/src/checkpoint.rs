//! The CogACT release layout (`CogACT/CogACT-{Small,Base,Large}`; `docs/checkpoints.md`):
//!
//! ```text
//! config.json                    the training run's TrainConfig (`vla.base_vlm`, action model keys)
//! dataset_statistics.json        {unnorm_key: {action: {q01, q99, mask, …}, …}}
//! checkpoints/<name>.pt          ONE torch.save({"model": {"vision_backbone", "projector",
//!                                  "llm_backbone", "action_model"[, "ema_diffusion"]}})
//! ```
//!
//! `model.path` is the directory, or the `.pt` itself (its run directory is then two levels
//! up, as upstream's `load_vla` takes it). The `.pt` is read by the restricted reader and
//! memory-mapped: the ~30 GB fp32 release is never copied into RAM. Its nested dicts are
//! flattened into `model.<module>.<state-dict key>`; the `model.` is stripped here. The
//! release ships no tokenizer: `[model] tokenizer` names Llama-2's `tokenizer.json`, and
//! `<PAD>` is added to it as upstream's `LLaMa2LLMBackbone` does. A run trained with a
//! frozen vision backbone saves no `vision_backbone`: `[model] vision_checkpoint` then names
//! a checkpoint holding the towers. `ema_diffusion` (saved only with `save_full_model`) is
//! not what `predict_action` samples with, and is not loaded.

use std::path::{Path, PathBuf};

use ecovla_checkpoint::{Checkpoint, LoadOptions, NameRemap};
use ecovla_nn::openvla::DatasetStatistics;
use ecovla_nn::LoadError;
use tokenizers::AddedToken;

use crate::config::CogactConfig;
use crate::error::CogactError;

pub const CONFIG_FILE: &str = "config.json";
pub const STATISTICS_FILE: &str = "dataset_statistics.json";
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// The modules of the checkpoint's `model` dict, in the order upstream loads them.
pub const MODULES: [&str; 4] = [
    "vision_backbone",
    "projector",
    "llm_backbone",
    "action_model",
];
pub const EMA_MODULE: &str = "ema_diffusion";
/// The pad token upstream adds to the Llama-2 tokenizer.
pub const PAD_TOKEN: &str = "<PAD>";

/// Tensor prefixes inside the checkpoint (after `model.`).
pub const DINO_PREFIX: &str = "vision_backbone.dino_featurizer";
pub const SIGLIP_PREFIX: &str = "vision_backbone.siglip_featurizer";
pub const PROJECTOR_PREFIX: &str = "projector.projector";
pub const LLM_PREFIX: &str = "llm_backbone.llm.model";
pub const DIT_PREFIX: &str = "action_model.net";

/// The paths of one release.
#[derive(Debug, Clone, PartialEq)]
pub struct CogactFiles {
    pub dir: PathBuf,
    pub config: PathBuf,
    pub statistics: PathBuf,
    pub checkpoint: PathBuf,
}

impl CogactFiles {
    /// The release at `path`: a run directory with `checkpoints/*.pt` (exactly one), or the
    /// `.pt` file itself.
    pub fn discover(path: &Path) -> Result<Self, CogactError> {
        let (dir, checkpoint) = if path.is_file() {
            let dir = path
                .parent()
                .and_then(Path::parent)
                .unwrap_or(Path::new("."))
                .to_path_buf();
            (dir, path.to_path_buf())
        } else if path.is_dir() {
            let ckpts = path.join(CHECKPOINTS_DIR);
            let mut found = Vec::new();
            if ckpts.is_dir() {
                for entry in std::fs::read_dir(&ckpts).map_err(|e| CogactError::io(&ckpts, e))? {
                    let p = entry.map_err(|e| CogactError::io(&ckpts, e))?.path();
                    if p.is_file() && p.extension().is_some_and(|e| e == "pt") {
                        found.push(p);
                    }
                }
            }
            found.sort();
            match found.len() {
                1 => (path.to_path_buf(), found.remove(0)),
                0 => {
                    return Err(CogactError::MissingFile {
                        dir: path.to_path_buf(),
                        what: "the model checkpoint".into(),
                        expected: format!("one file `{CHECKPOINTS_DIR}/*.pt`"),
                    })
                }
                n => {
                    return Err(CogactError::MissingFile {
                        dir: path.to_path_buf(),
                        what: "a single model checkpoint".into(),
                        expected: format!(
                            "exactly one `{CHECKPOINTS_DIR}/*.pt`, found {n}; point `model.path` at the one to load"
                        ),
                    })
                }
            }
        } else {
            return Err(CogactError::io(
                path,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "not a CogACT release directory or .pt file",
                ),
            ));
        };
        let required = |name: &str, what: &str| -> Result<PathBuf, CogactError> {
            let p = dir.join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(CogactError::MissingFile {
                    dir: dir.clone(),
                    what: what.into(),
                    expected: format!("`{name}` next to `{CHECKPOINTS_DIR}/`"),
                })
            }
        };
        Ok(Self {
            config: required(CONFIG_FILE, "the run configuration")?,
            statistics: required(STATISTICS_FILE, "the dataset statistics")?,
            dir,
            checkpoint,
        })
    }
}

/// Where the vision towers' weights are.
pub struct VisionSource {
    /// `None`: the model checkpoint itself.
    pub checkpoint: Option<Checkpoint>,
    pub dino_prefix: String,
    pub siglip_prefix: String,
}

/// Everything of one release, opened.
pub struct CogactCheckpoint {
    pub files: CogactFiles,
    pub config: CogactConfig,
    pub statistics: DatasetStatistics,
    pub tokenizer: tokenizers::Tokenizer,
    pub tokenizer_file: PathBuf,
    /// Tensors named `<module>.<key>`.
    pub model: Checkpoint,
    pub vision: VisionSource,
    /// The checkpoint also holds the EMA copy of the action model (not loaded).
    pub has_ema: bool,
    /// Keeps a generated demo's files alive.
    pub(crate) _keep: Option<tempfile::TempDir>,
}

/// The Llama-2 `tokenizer.json` with `<PAD>` added as a special token, as upstream does.
pub fn load_tokenizer(
    path: Option<&Path>,
) -> Result<(tokenizers::Tokenizer, PathBuf), CogactError> {
    let path = path.ok_or_else(|| CogactError::Setting {
        key: "model.tokenizer".into(),
        detail: "missing: a CogACT release ships no tokenizer; set it to the tokenizer.json of \
                 meta-llama/Llama-2-7b-hf"
            .into(),
    })?;
    let mut tok = tokenizers::Tokenizer::from_file(path).map_err(|e| LoadError::Tokenizer {
        file: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    if tok.token_to_id(PAD_TOKEN).is_none() {
        tok.add_special_tokens(&[AddedToken::from(PAD_TOKEN, true)]);
    }
    Ok((tok, path.to_path_buf()))
}

/// The two tower prefixes of a separate vision checkpoint: CogACT / native Prismatic names
/// (with or without `vision_backbone.`) or HF OpenVLA names.
const VISION_NAMINGS: [(&str, &str); 3] = [
    (
        "vision_backbone.dino_featurizer",
        "vision_backbone.siglip_featurizer",
    ),
    ("dino_featurizer", "siglip_featurizer"),
    (
        "vision_backbone.featurizer",
        "vision_backbone.fused_featurizer",
    ),
];

fn open_vision_checkpoint(path: &Path) -> Result<VisionSource, CogactError> {
    let opts = LoadOptions::default().remap(NameRemap::new().strip_prefix("model."));
    let ckpt = Checkpoint::open_with(path, &opts)?;
    let (dino, siglip) = VISION_NAMINGS
        .iter()
        .find(|(d, _)| ckpt.contains(&format!("{d}.patch_embed.proj.weight")))
        .ok_or_else(|| {
            CogactError::entry(
                path,
                "vision_backbone.dino_featurizer.patch_embed.proj.weight",
                "missing: `[model] vision_checkpoint` must hold the DINOv2 and SigLIP towers \
                 (vision_backbone.{dino,siglip}_featurizer.*, or the HF names \
                 vision_backbone.{featurizer,fused_featurizer}.*)",
            )
        })?;
    Ok(VisionSource {
        checkpoint: Some(ckpt),
        dino_prefix: dino.to_string(),
        siglip_prefix: siglip.to_string(),
    })
}

/// Checks the `model` dict of an opened release: tensors and dicts only, the modules
/// present. Returns whether `vision_backbone` and `ema_diffusion` are there.
fn check_modules(ckpt: &Checkpoint, file: &Path) -> Result<(bool, bool), CogactError> {
    if let Some((_, name, kind)) = ckpt.other_entries().first() {
        return Err(CogactError::entry(
            file,
            name.clone(),
            format!("a {kind}: a CogACT checkpoint holds only tensors in nested dicts"),
        ));
    }
    let stored_model = ckpt
        .names()
        .filter_map(|n| ckpt.origin(n))
        .any(|o| o.stored_name.starts_with("model."));
    if !stored_model {
        return Err(CogactError::entry(
            file,
            "model",
            "missing: expected torch.save({\"model\": {\"vision_backbone\", \"projector\", \
             \"llm_backbone\", \"action_model\"}})",
        ));
    }
    let has = |m: &str| {
        let p = format!("{m}.");
        ckpt.names().any(|n| n.starts_with(&p))
    };
    for m in &MODULES[1..] {
        if !has(m) {
            return Err(CogactError::entry(
                file,
                format!("model.{m}"),
                "missing: a CogACT checkpoint holds vision_backbone (when trained), projector, \
                 llm_backbone and action_model",
            ));
        }
    }
    Ok((has(MODULES[0]), has(EMA_MODULE)))
}

impl CogactCheckpoint {
    /// Opens the release at `path` with the tokenizer and optional vision checkpoint the
    /// config names.
    pub fn open(
        path: &Path,
        tokenizer: Option<&Path>,
        vision_checkpoint: Option<&Path>,
    ) -> Result<Self, CogactError> {
        let files = CogactFiles::discover(path)?;
        let config = CogactConfig::load(&files.config)?;
        let statistics = DatasetStatistics::load(&files.statistics)?;
        let (tokenizer, tokenizer_file) = load_tokenizer(tokenizer)?;
        let opts = LoadOptions::default().remap(NameRemap::new().strip_prefix("model."));
        let model = Checkpoint::open_with(&files.checkpoint, &opts)?;
        Self::assemble(
            files,
            config,
            statistics,
            tokenizer,
            tokenizer_file,
            model,
            vision_checkpoint,
            None,
        )
    }

    /// Checks the opened parts and resolves where the vision towers come from.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn assemble(
        files: CogactFiles,
        config: CogactConfig,
        statistics: DatasetStatistics,
        tokenizer: tokenizers::Tokenizer,
        tokenizer_file: PathBuf,
        model: Checkpoint,
        vision_checkpoint: Option<&Path>,
        keep: Option<tempfile::TempDir>,
    ) -> Result<Self, CogactError> {
        let (has_vision, has_ema) = check_modules(&model, &files.checkpoint)?;
        let vision = match (has_vision, vision_checkpoint) {
            (true, None) => VisionSource {
                checkpoint: None,
                dino_prefix: crate::checkpoint::DINO_PREFIX.into(),
                siglip_prefix: crate::checkpoint::SIGLIP_PREFIX.into(),
            },
            (true, Some(v)) => {
                return Err(CogactError::Setting {
                    key: "model.vision_checkpoint".into(),
                    detail: format!(
                        "{} has its own vision_backbone (a fine-tuned vision tower); remove the \
                         key, or {} would be ignored",
                        files.checkpoint.display(),
                        v.display()
                    ),
                })
            }
            (false, Some(v)) => open_vision_checkpoint(v)?,
            (false, None) => {
                return Err(CogactError::entry(
                    &files.checkpoint,
                    "model.vision_backbone",
                    "missing (a run with a frozen vision backbone saves none): set \
                     `[model] vision_checkpoint` to the base Prismatic checkpoint with the \
                     DINOv2 + SigLIP towers",
                ))
            }
        };
        Ok(Self {
            files,
            config,
            statistics,
            tokenizer,
            tokenizer_file,
            model,
            vision,
            has_ema,
            _keep: keep,
        })
    }
}
