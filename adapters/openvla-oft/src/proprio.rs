//! The proprio token (`ProprioProjector`, `moojink/openvla-oft:
//! prismatic/models/projectors.py`): `fc2(GELU_erf(fc1(p)))` on the normalized proprio `p`
//! (`proprio_projector--*.pt`, keys `fc1.*`, `fc2.*` after stripping `module.`).

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::flops::linear_flops;
use ecovla_core::model::{Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Activation};
use ecovla_kernels::{Device, Tensor, View};
use ecovla_nn::openvla::Bounds;
use ecovla_nn::Linear;

use crate::error::OftError;

pub struct ProprioProjector {
    fc1: Linear,
    fc2: Linear,
    bounds: Bounds,
    proprio_dim: usize,
    hidden: usize,
}

impl ProprioProjector {
    /// Loads the projector for an LLM of width `hidden`; `fc1`'s column count is the proprio
    /// dimension and must match the statistics.
    pub fn load(ckpt: &Checkpoint, hidden: usize, bounds: Bounds) -> Result<Self, OftError> {
        let w = ckpt.get("fc1.weight")?;
        let proprio_dim = match w.shape() {
            [h, p] if *h == hidden => *p,
            found => {
                return Err(OftError::Checkpoint(CheckpointError::ShapeMismatch {
                    file: ckpt.path().to_path_buf(),
                    tensor: "fc1.weight".into(),
                    expected: vec![hidden, bounds.dim()],
                    found: found.to_vec(),
                }))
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

    /// The proprio token (`1 × hidden`, on `device`) of a normalized proprio vector.
    pub fn forward(&self, device: &Device, normalized: &[f32]) -> Result<Tensor, ModelError> {
        let err = |w: &'static str| ModelError::kernel(format!("proprio_projector.{w}"));
        let mut h = Tensor::zeros(device, &[1, self.hidden])?;
        let p = View::host(normalized, self.proprio_dim)?;
        self.fc1
            .forward(device, p, None, h.view_mut())
            .map_err(err("fc1"))?;
        ops::activate(device, Activation::GeluErf, h.view_mut()).map_err(err("act"))?;
        let mut out = Tensor::zeros(device, &[1, self.hidden])?;
        self.fc2
            .forward(device, h.view(), None, out.view_mut())
            .map_err(err("fc2"))?;
        Ok(out)
    }

    pub fn flops(&self) -> u64 {
        linear_flops(1, self.proprio_dim, self.hidden)
            + 8 * self.hidden as u64
            + linear_flops(1, self.hidden, self.hidden)
    }
}

impl Module for ProprioProjector {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.fc1.visit(v)?;
        self.fc2.visit(v)
    }
}
