//! The L1 regression action head (`L1RegressionActionHead`, `prismatic/models/action_heads.py`;
//! `vla-architectures.md` §1.4 steps 6–7) and action un-normalization.
//!
//! ```text
//! hidden (A·K × D) → reshape (K, A·D)          row c = hidden rows A·c … A·c+A−1
//! x = ReLU(fc1(LN1(x)))                          LayerNorm eps 1e-5
//! for each block: x = x + ReLU(Linear(LN(x)))    model.mlp_resnet_blocks.{i}.ffn.{0,1}
//! â = fc2(LN2(x))                                 (K, A) normalized actions, no clip
//! a = where(mask, 0.5·(â+1)·(hi−lo+1e-8) + lo, â)
//! ```
//! Keys are read from the `.pt` file after stripping `module.` (a DDP state dict). The
//! action dimension is fc2's row count, the inner width fc1's, the block count is counted
//! in the file; the chunk length K is the platform constant (§1.2).

use std::sync::Arc;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::flops::linear_flops;
use ecovla_core::model::{ActionChunk, ActionExpert, ModelError};
use ecovla_kernels::cpu::activation::relu;
use ecovla_kernels::cpu::norm::layer_norm;
use ecovla_kernels::cpu::Cpu;
use ecovla_kernels::tensor::Tensor;
use ecovla_nn::Linear;

use crate::config::Bounds;
use crate::error::OftError;
use crate::llm::OftHidden;

/// `nn.LayerNorm` default eps.
pub const HEAD_LN_EPS: f32 = 1e-5;

/// A LayerNorm with affine weight and bias as stored.
#[derive(Clone)]
struct LayerNormWeights {
    weight: Tensor,
    bias: Tensor,
    dim: usize,
}

impl LayerNormWeights {
    fn load(ckpt: &Checkpoint, prefix: &str, dim: usize) -> Result<Self, OftError> {
        let w = format!("{prefix}.weight");
        let b = format!("{prefix}.bias");
        ckpt.weight(&w, &[dim])?;
        ckpt.weight(&b, &[dim])?;
        Ok(Self {
            weight: ckpt.get(&w)?.clone(),
            bias: ckpt.get(&b)?.clone(),
            dim,
        })
    }

    fn forward(&self, cpu: &Cpu, x: &[f32], y: &mut [f32], what: &str) -> Result<(), ModelError> {
        layer_norm(
            cpu,
            x,
            self.dim,
            Some(self.weight.weight_view().expect("float checked at load")),
            Some(self.bias.weight_view().expect("float checked at load")),
            HEAD_LN_EPS,
            y,
        )
        .map_err(ModelError::kernel(what.to_string()))
    }
}

/// Shapes of the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct HeadShape {
    /// `K`, `NUM_ACTIONS_CHUNK`.
    pub chunk: usize,
    /// `A`, `ACTION_DIM`.
    pub action_dim: usize,
    /// `A · D` (the LLM hidden size times A).
    pub input_dim: usize,
    /// The MLPResNet width.
    pub hidden: usize,
    pub blocks: usize,
}

/// The L1 MLPResNet head plus un-normalization: an [`ActionExpert`] (deterministic).
pub struct L1Head {
    cpu: Arc<Cpu>,
    shape: HeadShape,
    ln1: LayerNormWeights,
    fc1: Linear,
    blocks: Vec<(LayerNormWeights, Linear)>,
    ln2: LayerNormWeights,
    fc2: Linear,
    bounds: Bounds,
    ws_in: Vec<f32>,
    ws_x: Vec<f32>,
    ws_t: Vec<f32>,
}

impl L1Head {
    /// Loads `model.*` from the (prefix-stripped) head checkpoint for an LLM of width
    /// `llm_hidden` and chunk length `chunk`, un-normalizing with `bounds`.
    pub fn load(
        cpu: Arc<Cpu>,
        ckpt: &Checkpoint,
        llm_hidden: usize,
        chunk: usize,
        bounds: Bounds,
    ) -> Result<Self, OftError> {
        let fc2 = ckpt.get("model.fc2.weight")?;
        let fc1 = ckpt.get("model.fc1.weight")?;
        let (action_dim, hidden) = match (fc2.shape(), fc1.shape()) {
            ([a, h], [h1, _]) if h == h1 => (*a, *h),
            (s2, s1) => {
                return Err(OftError::Checkpoint(
                    ecovla_checkpoint::CheckpointError::ShapeMismatch {
                        file: ckpt.path().to_path_buf(),
                        tensor: "model.fc2.weight".into(),
                        expected: vec![0, s1.first().copied().unwrap_or(0)],
                        found: s2.to_vec(),
                    },
                ))
            }
        };
        let input_dim = action_dim * llm_hidden;
        let mut n_blocks = 0;
        while ckpt.contains(&format!("model.mlp_resnet_blocks.{n_blocks}.ffn.1.weight")) {
            n_blocks += 1;
        }
        let blocks = (0..n_blocks)
            .map(|b| {
                let p = format!("model.mlp_resnet_blocks.{b}.ffn");
                Ok((
                    LayerNormWeights::load(ckpt, &format!("{p}.0"), hidden)?,
                    Linear::load(ckpt, &format!("{p}.1"), hidden, hidden, true)?,
                ))
            })
            .collect::<Result<Vec<_>, OftError>>()?;
        if bounds.dim() != action_dim {
            return Err(OftError::Inconsistent {
                what: "action dimension".into(),
                a_name: "model.fc2.weight rows".into(),
                a: action_dim,
                b_name: "dataset statistics action bounds".into(),
                b: bounds.dim(),
            });
        }
        Ok(Self {
            cpu,
            shape: HeadShape {
                chunk,
                action_dim,
                input_dim,
                hidden,
                blocks: n_blocks,
            },
            ln1: LayerNormWeights::load(ckpt, "model.layer_norm1", input_dim)?,
            fc1: Linear::load(ckpt, "model.fc1", hidden, input_dim, true)?,
            blocks,
            ln2: LayerNormWeights::load(ckpt, "model.layer_norm2", hidden)?,
            fc2: Linear::load(ckpt, "model.fc2", action_dim, hidden, true)?,
            bounds,
            ws_in: Vec::new(),
            ws_x: Vec::new(),
            ws_t: Vec::new(),
        })
    }

    pub fn shape(&self) -> HeadShape {
        self.shape
    }

    /// Number of action tokens the LLM must provide (`A · K`).
    pub fn action_tokens(&self) -> usize {
        self.shape.chunk * self.shape.action_dim
    }

    /// Normalized actions (`K × A`) of `x` (`K × A·D`).
    pub fn normalized(&mut self, x: &[f32]) -> Result<Vec<f32>, ModelError> {
        let HeadShape {
            chunk: k,
            input_dim,
            hidden,
            action_dim,
            ..
        } = self.shape;
        if x.len() != k * input_dim {
            return Err(ModelError::Input {
                what: "action head input".into(),
                expected: format!("{k} × {input_dim}"),
                found: format!("{} values", x.len()),
            });
        }
        let cpu = &*self.cpu;
        let kerr = |w: &str| ModelError::kernel(format!("action_head.{w}"));
        self.ws_in.resize(k * input_dim, 0.0);
        self.ln1
            .forward(cpu, x, &mut self.ws_in, "action_head.layer_norm1")?;
        self.ws_x.resize(k * hidden, 0.0);
        self.fc1
            .forward(cpu, &self.ws_in, k, None, &mut self.ws_x)
            .map_err(kerr("fc1"))?;
        relu(cpu, &mut self.ws_x);
        self.ws_t.resize(k * hidden, 0.0);
        let mut normed = vec![0.0; k * hidden];
        for (b, (ln, lin)) in self.blocks.iter().enumerate() {
            ln.forward(
                cpu,
                &self.ws_x,
                &mut normed,
                "action_head.mlp_resnet_blocks.ffn.0",
            )?;
            lin.forward(cpu, &normed, k, None, &mut self.ws_t)
                .map_err(kerr(&format!("mlp_resnet_blocks.{b}.ffn.1")))?;
            relu(cpu, &mut self.ws_t);
            for (a, t) in self.ws_x.iter_mut().zip(&self.ws_t) {
                *a += *t;
            }
        }
        self.ln2
            .forward(cpu, &self.ws_x, &mut normed, "action_head.layer_norm2")?;
        let mut out = vec![0.0; k * action_dim];
        self.fc2
            .forward(cpu, &normed, k, None, &mut out)
            .map_err(kerr("fc2"))?;
        Ok(out)
    }

    /// FLOPs of one prediction (linear layers, LayerNorms, ReLUs and the residual adds).
    pub fn prediction_flops(&self) -> u64 {
        let HeadShape {
            chunk: k,
            input_dim,
            hidden,
            action_dim,
            blocks,
        } = self.shape;
        let ln = |d: usize| 5 * (k * d) as u64;
        linear_flops(k, input_dim, hidden)
            + ln(input_dim)
            + (k * hidden) as u64
            + blocks as u64
                * (linear_flops(k, hidden, hidden) + ln(hidden) + 2 * (k * hidden) as u64)
            + ln(hidden)
            + linear_flops(k, hidden, action_dim)
    }
}

impl ActionExpert for L1Head {
    type Input = OftHidden;

    fn predict(&mut self, input: &OftHidden) -> Result<ActionChunk, ModelError> {
        let normalized = self.normalized(&input.actions)?;
        let mut actions = vec![0.0; normalized.len()];
        self.bounds.unnormalize(&normalized, &mut actions);
        Ok(ActionChunk {
            horizon: self.shape.chunk,
            dim: self.shape.action_dim,
            actions,
            normalized,
        })
    }

    fn flops(&self, _: &OftHidden) -> u64 {
        self.prediction_flops()
    }

    /// Deterministic: nothing to re-seed.
    fn reset(&mut self, _seed: u64) {}

    fn intermediates(&self, input: &OftHidden) -> Vec<(String, Tensor)> {
        let shape = vec![self.shape.chunk, self.shape.input_dim];
        match Tensor::from_f32(shape, &input.actions) {
            Ok(t) => vec![("head.input".into(), t)],
            Err(_) => Vec::new(),
        }
    }
}
