//! The L1 regression action head (`L1RegressionActionHead`, `moojink/openvla-oft:
//! prismatic/models/action_heads.py`) and action un-normalization.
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
//! in the file; the chunk length K is the platform constant (`config::PlatformConstants`).

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::flops::linear_flops;
use ecovla_core::model::{ActionChunk, ActionExpert, ModelError, Module, ModuleVisitor};
use ecovla_kernels::ops::{self, Activation};
use ecovla_kernels::{Device, Tensor};
use ecovla_nn::openvla::{Bounds, OFT_RANGE_EPS};
use ecovla_nn::{LayerNorm, Linear};

use crate::error::OftError;
use crate::llm::OftHidden;

/// `nn.LayerNorm` default eps.
pub const HEAD_LN_EPS: f32 = 1e-5;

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
    device: Device,
    shape: HeadShape,
    ln1: LayerNorm,
    fc1: Linear,
    blocks: Vec<(LayerNorm, Linear)>,
    ln2: LayerNorm,
    fc2: Linear,
    bounds: Bounds,
    ws_in: Tensor,
    ws_x: Tensor,
    ws_t: Tensor,
    ws_normed: Tensor,
    ws_out: Tensor,
}

impl L1Head {
    /// Loads `model.*` from the (prefix-stripped) head checkpoint for an LLM of width
    /// `llm_hidden` and chunk length `chunk`, un-normalizing with `bounds`.
    pub fn load(
        device: &Device,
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
                return Err(OftError::Checkpoint(CheckpointError::ShapeMismatch {
                    file: ckpt.path().to_path_buf(),
                    tensor: "model.fc2.weight".into(),
                    expected: vec![0, s1.first().copied().unwrap_or(0)],
                    found: s2.to_vec(),
                }))
            }
        };
        let input_dim = action_dim * llm_hidden;
        let mut n_blocks = 0;
        while ckpt.contains(&format!("model.mlp_resnet_blocks.{n_blocks}.ffn.1.weight")) {
            n_blocks += 1;
        }
        let ln = |prefix: &str, d: usize| LayerNorm::load(ckpt, prefix, d, HEAD_LN_EPS);
        let blocks = (0..n_blocks)
            .map(|b| {
                let p = format!("model.mlp_resnet_blocks.{b}.ffn");
                Ok((
                    ln(&format!("{p}.0"), hidden)?,
                    Linear::load(ckpt, &format!("{p}.1"), hidden, hidden, true)?,
                ))
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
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
            device: device.clone(),
            shape: HeadShape {
                chunk,
                action_dim,
                input_dim,
                hidden,
                blocks: n_blocks,
            },
            ln1: ln("model.layer_norm1", input_dim)?,
            fc1: Linear::load(ckpt, "model.fc1", hidden, input_dim, true)?,
            blocks,
            ln2: ln("model.layer_norm2", hidden)?,
            fc2: Linear::load(ckpt, "model.fc2", action_dim, hidden, true)?,
            bounds,
            ws_in: Tensor::default(),
            ws_x: Tensor::default(),
            ws_t: Tensor::default(),
            ws_normed: Tensor::default(),
            ws_out: Tensor::default(),
        })
    }

    pub fn shape(&self) -> HeadShape {
        self.shape
    }

    /// Number of action tokens the LLM must provide (`A · K`).
    pub fn action_tokens(&self) -> usize {
        self.shape.chunk * self.shape.action_dim
    }

    /// Normalized actions (`K × A`) of the shifted action hidden states (`A·K × D`, read
    /// as `K × A·D`: row `c` is hidden rows `A·c … A·c+A−1`).
    pub fn normalized(&mut self, input: &OftHidden) -> Result<Vec<f32>, ModelError> {
        let HeadShape {
            chunk: k,
            input_dim,
            hidden,
            action_dim,
            ..
        } = self.shape;
        let actions = input.actions();
        if actions.len() != k * input_dim {
            return Err(ModelError::Input {
                what: "action head input".into(),
                expected: format!("{k} × {input_dim}"),
                found: format!("{} values", actions.len()),
            });
        }
        let x = actions.reshape(k, input_dim)?;
        let dev = &self.device;
        let kerr = |w: &str| ModelError::kernel(format!("action_head.{w}"));
        self.ws_in.resize(dev, &[k, input_dim])?;
        self.ln1
            .forward(dev, x, self.ws_in.view_mut())
            .map_err(kerr("layer_norm1"))?;
        self.ws_x.resize(dev, &[k, hidden])?;
        self.fc1
            .forward(dev, self.ws_in.view(), None, self.ws_x.view_mut())
            .map_err(kerr("fc1"))?;
        ops::activate(dev, Activation::Relu, self.ws_x.view_mut()).map_err(kerr("fc1.relu"))?;
        self.ws_t.resize(dev, &[k, hidden])?;
        self.ws_normed.resize(dev, &[k, hidden])?;
        for (b, (ln, lin)) in self.blocks.iter().enumerate() {
            let berr = |w: &str| kerr(&format!("mlp_resnet_blocks.{b}.ffn.{w}"));
            ln.forward(dev, self.ws_x.view(), self.ws_normed.view_mut())
                .map_err(berr("0"))?;
            lin.forward(dev, self.ws_normed.view(), None, self.ws_t.view_mut())
                .map_err(berr("1"))?;
            ops::activate(dev, Activation::Relu, self.ws_t.view_mut()).map_err(berr("2"))?;
            ops::add(dev, self.ws_x.view_mut(), self.ws_t.view()).map_err(berr("residual"))?;
        }
        self.ln2
            .forward(dev, self.ws_x.view(), self.ws_normed.view_mut())
            .map_err(kerr("layer_norm2"))?;
        self.ws_out.resize(dev, &[k, action_dim])?;
        self.fc2
            .forward(dev, self.ws_normed.view(), None, self.ws_out.view_mut())
            .map_err(kerr("fc2"))?;
        Ok(self.ws_out.to_f32_vec()?)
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
        let normalized = self.normalized(input)?;
        let mut actions = vec![0.0; normalized.len()];
        self.bounds
            .unnormalize(&normalized, OFT_RANGE_EPS, &mut actions);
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
        match input.last.clone().into_shape(shape) {
            Ok(t) => vec![("head.input".into(), t)],
            Err(_) => Vec::new(),
        }
    }
}

impl Module for L1Head {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.ln1.visit(v)?;
        self.fc1.visit(v)?;
        for (ln, lin) in &mut self.blocks {
            ln.visit(v)?;
            lin.visit(v)?;
        }
        self.ln2.visit(v)?;
        self.fc2.visit(v)
    }
}
