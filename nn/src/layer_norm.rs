//! An affine LayerNorm over checkpoint weights (`{prefix}.weight`, `{prefix}.bias`, stored
//! dtype), as the ViT towers (timm, HF SigLIP) use it.

use ecovla_kernels::cpu::norm::layer_norm;
use ecovla_kernels::cpu::Cpu;
use ecovla_kernels::KernelError;

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_kernels::tensor::Tensor;

/// `y = (x − mean)/sqrt(var + eps) · weight + bias` per row.
#[derive(Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// Loads `{prefix}.weight` and `{prefix}.bias`, each `[d]`, any float dtype.
    pub fn load(ckpt: &Checkpoint, prefix: &str, d: usize) -> Result<Self, CheckpointError> {
        let get = |p: &str| -> Result<Tensor, CheckpointError> {
            let name = format!("{prefix}.{p}");
            ckpt.weight(&name, &[d])?;
            Ok(ckpt.get(&name)?.clone())
        };
        Ok(Self {
            weight: get("weight")?,
            bias: get("bias")?,
        })
    }

    /// Normalizes every row of `x` (`rows × d`) into `y`.
    pub fn apply(
        &self,
        cpu: &Cpu,
        x: &[f32],
        d: usize,
        eps: f32,
        y: &mut [f32],
    ) -> Result<(), KernelError> {
        let w = self
            .weight
            .weight_view()
            .expect("float dtype checked at load");
        let b = self
            .bias
            .weight_view()
            .expect("float dtype checked at load");
        layer_norm(cpu, x, d, Some(w), Some(b), eps, y)
    }
}
