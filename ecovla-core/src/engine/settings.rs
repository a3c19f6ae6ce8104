//! The engine's view of the config: which method, how much, and the calibration data.

use std::path::{Path, PathBuf};

use crate::config::{Config, OrchestrationMode, PruningMethod, TokenMethodName};
use crate::eap::{BlockDescriptor, EnergySet, GroupStructure, PruningAmount, TemporalParams};
use crate::tokens::{FastV, TokenMethod, VlaCache};
use ecovla_checkpoint::Checkpoint;

use super::EngineError;

/// Everything the engine needs to run a method (`docs/pruning.md`).
#[derive(Debug, Clone, PartialEq)]
pub struct EngineSettings {
    pub method: PruningMethod,
    pub amount: PruningAmount,
    pub params: TemporalParams,
    /// p, percent.
    pub sensitivity: f64,
    /// T.
    pub window: usize,
    pub mode: OrchestrationMode,
    /// `E^(0)` for EAP (`[pruning.eap] calibration`).
    pub eap_calibration: Option<EnergySet>,
    /// Calibration energies for Wanda-sp (`[pruning.wanda] calibration`); absent: the first
    /// step's dense energies.
    pub wanda_calibration: Option<EnergySet>,
    /// Keep every update's intermediate quantities (for `--dump-pruning`).
    pub record: bool,
    /// Seeds the action expert's sampler.
    pub seed: u64,
    /// The visual-token reduction every step runs (`[tokens]`).
    pub tokens: TokenMethod,
}

impl EngineSettings {
    /// From a validated config; calibration files are read and checked against `blocks`.
    pub fn from_config(config: &Config, blocks: &[BlockDescriptor]) -> Result<Self, EngineError> {
        let p = &config.pruning;
        let load = |path: &Option<PathBuf>| {
            path.as_deref()
                .map(|path| load_calibration(path, blocks))
                .transpose()
        };
        Ok(Self {
            method: p.method,
            amount: PruningAmount {
                ratio: p.ratio,
                skip_layers: p.skip_layers.clone(),
                channel_multiple: p.channel_multiple,
            },
            params: TemporalParams {
                inertia: p.eap.inertia as f32,
                momentum: p.eap.momentum as f32,
            },
            sensitivity: p.eap.sensitivity,
            window: p.eap.window,
            mode: config.orchestration.mode,
            eap_calibration: if p.method == PruningMethod::Eap {
                load(&p.eap.calibration)?
            } else {
                None
            },
            wanda_calibration: if p.method == PruningMethod::Wanda {
                load(&p.wanda.calibration)?
            } else {
                None
            },
            record: false,
            seed: config.model.seed,
            tokens: match config.tokens.method {
                TokenMethodName::None => TokenMethod::None,
                TokenMethodName::Fastv => TokenMethod::FastV(FastV {
                    layer: config.tokens.fastv.layer,
                    ratio: config.tokens.fastv.ratio,
                }),
                TokenMethodName::VlaCache => {
                    let c = &config.tokens.vla_cache;
                    TokenMethod::VlaCache(VlaCache {
                        similarity: c.similarity,
                        static_top_k: c.static_top_k,
                        relevant_top_k: c.relevant_top_k,
                        attention_layer: c.attention_layer,
                        locations: c.locations.clone(),
                        growth: c.growth,
                    })
                }
            },
        })
    }
}

/// The tensor name of block `b`'s calibration energies.
pub fn calibration_tensor_name(block: &BlockDescriptor) -> String {
    format!("{}.energy", block.key())
}

/// Reads calibration energies written by `ecovla calibrate`: one F32 vector
/// `layer{l}.{mlp|attn}.energy` per prunable block, of the block's channel count.
pub fn load_calibration(path: &Path, blocks: &[BlockDescriptor]) -> Result<EnergySet, EngineError> {
    let ckpt = Checkpoint::open(path)?;
    let names: Vec<String> = blocks.iter().map(calibration_tensor_name).collect();
    ckpt.require_all(names.iter())?;
    let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
    let mut set = EnergySet::new(&structures);
    for (b, name) in names.iter().enumerate() {
        let channels = blocks[b].structure.channels();
        let t = ckpt.get_with_shape(name, &[channels])?;
        let values = t.to_f32_vec()?;
        if let Some(bad) = values.iter().find(|v| !v.is_finite() || **v < 0.0) {
            return Err(EngineError::Calibration {
                path: path.to_path_buf(),
                detail: format!(
                    "`{name}` holds {bad}; channel energies are finite and non-negative"
                ),
            });
        }
        set.block_mut(b).copy_from_slice(&values);
    }
    Ok(set)
}
