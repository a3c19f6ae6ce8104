//! The proprio token (`ProprioProjector`, `prismatic/models/projectors.py`; §1.1, §1.3):
//! `fc2(GELU_erf(fc1(p)))` on the normalized proprio `p` (`proprio_projector--*.pt`, keys
//! `fc1.*`, `fc2.*` after stripping `module.`).

use std::sync::Arc;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::flops::linear_flops;
use ecovla_core::model::ModelError;
use ecovla_kernels::cpu::activation::gelu_erf;
use ecovla_kernels::cpu::Cpu;
use ecovla_nn::Linear;

use crate::config::Bounds;
use crate::error::OftError;

pub struct ProprioProjector {
    cpu: Arc<Cpu>,
    fc1: Linear,
    fc2: Linear,
    bounds: Bounds,
    proprio_dim: usize,
    hidden: usize,
}

impl ProprioProjector {
    /// Loads the projector for an LLM of width `hidden`; `fc1`'s column count is the proprio
    /// dimension and must match the statistics.
    pub fn load(
        cpu: Arc<Cpu>,
        ckpt: &Checkpoint,
        hidden: usize,
        bounds: Bounds,
    ) -> Result<Self, OftError> {
        let w = ckpt.get("fc1.weight")?;
        let proprio_dim = match w.shape() {
            [h, p] if *h == hidden => *p,
            found => {
                return Err(OftError::Checkpoint(
                    ecovla_checkpoint::CheckpointError::ShapeMismatch {
                        file: ckpt.path().to_path_buf(),
                        tensor: "fc1.weight".into(),
                        expected: vec![hidden, bounds.dim()],
                        found: found.to_vec(),
                    },
                ))
            }
        };
        if proprio_dim != bounds.dim() {
            return Err(OftError::Inconsistent {
                what: "proprio dimension".into(),
                a_name: "proprio projector fc1.weight columns".into(),
                a: proprio_dim,
                b_name: "dataset statistics proprio bounds".into(),
                b: bounds.dim(),
            });
        }
        Ok(Self {
            fc1: Linear::load(ckpt, "fc1", hidden, proprio_dim, true)?,
            fc2: Linear::load(ckpt, "fc2", hidden, hidden, true)?,
            cpu,
            bounds,
            proprio_dim,
            hidden,
        })
    }

    pub fn proprio_dim(&self) -> usize {
        self.proprio_dim
    }

    /// The normalized proprio of a raw state.
    pub fn normalize(&self, state: &[f32]) -> Result<Vec<f32>, ModelError> {
        if state.len() != self.proprio_dim {
            return Err(ModelError::Input {
                what: "observation state (proprio)".into(),
                expected: format!("{} values", self.proprio_dim),
                found: format!("{} values", state.len()),
            });
        }
        let mut out = vec![0.0; self.proprio_dim];
        self.bounds.normalize(state, &mut out);
        Ok(out)
    }

    /// The proprio token of a normalized proprio vector.
    pub fn forward(&self, normalized: &[f32]) -> Result<Vec<f32>, ModelError> {
        let mut h = vec![0.0; self.hidden];
        self.fc1
            .forward(&self.cpu, normalized, 1, None, &mut h)
            .map_err(ModelError::kernel("proprio_projector.fc1"))?;
        gelu_erf(&self.cpu, &mut h);
        let mut out = vec![0.0; self.hidden];
        self.fc2
            .forward(&self.cpu, &h, 1, None, &mut out)
            .map_err(ModelError::kernel("proprio_projector.fc2"))?;
        Ok(out)
    }

    pub fn flops(&self) -> u64 {
        linear_flops(1, self.proprio_dim, self.hidden)
            + 8 * self.hidden as u64
            + linear_flops(1, self.hidden, self.hidden)
    }
}
