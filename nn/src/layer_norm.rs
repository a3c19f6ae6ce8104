//! An affine LayerNorm over checkpoint weights (`{prefix}.weight`, `{prefix}.bias`), as the
//! ViT towers (timm, HF SigLIP) and the OFT action head use it.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::model::{Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::{ops, Device, KernelError, Role, View, ViewMut, Weight};

use crate::param;

/// `y = (x − mean)/sqrt(var + eps) · weight + bias` per row.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Weight,
    bias: Weight,
    eps: f32,
}

impl LayerNorm {
    /// Loads `{prefix}.weight` and `{prefix}.bias`, each `[d]`, any float dtype.
    pub fn load(ckpt: &Checkpoint, prefix: &str, d: usize, eps: f32) -> Result<Self, ModelError> {
        let get = |p: &str| param::load(ckpt, &format!("{prefix}.{p}"), &[d], Role::Values);
        Ok(Self {
            weight: get("weight")?,
            bias: get("bias")?,
            eps,
        })
    }

    /// Normalizes every row of `x` into `y`.
    pub fn forward(&self, device: &Device, x: View<'_>, y: ViewMut<'_>) -> Result<(), KernelError> {
        ops::layer_norm(device, x, Some(&self.weight), Some(&self.bias), self.eps, y)
    }
}

impl Module for LayerNorm {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.weight.visit(v)?;
        self.bias.visit(v)
    }
}
