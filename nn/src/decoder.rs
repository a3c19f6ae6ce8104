//! A pre-norm transformer decoder layer covering Llama-2 and Gemma (`vla-architectures.md`
//! §0.5, §2.4):
//!
//! ```text
//! x ← x + attn(RMSNorm₁(x))        Llama: w·x̂, SwiGLU, MHA, RoPE
//! x ← x + mlp(RMSNorm₂(x))         Gemma: (1+w)·x̂, GeGLU-tanh, MQA (head_dim 256), RoPE
//! ```
//! Its two halves are prunable blocks; each runs dense, dense while collecting energies,
//! or sparse with a kept set, without copying weights.

use ecovla_kernels::cpu::norm::{rms_norm, RmsWeight};
use ecovla_kernels::cpu::{Cpu, GateActivation};

use crate::attention::{AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace};
use crate::mlp::GatedMlpBlock;
use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::model::{BlockPass, ModelError};
use ecovla_kernels::tensor::Tensor;

/// How the layer's RMSNorms apply their weight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RmsGain {
    /// `w ⊙ x̂` (Llama).
    Weight,
    /// `(1 + w) ⊙ x̂` (Gemma).
    OnePlusWeight,
}

/// Everything that distinguishes one decoder-layer family from another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecoderLayerConfig {
    pub attention: AttentionConfig,
    pub intermediate: usize,
    pub activation: GateActivation,
    pub rms_eps: f32,
    pub rms_gain: RmsGain,
}

impl DecoderLayerConfig {
    /// Llama-2 (RMSNorm `w`, SwiGLU, no biases).
    pub fn llama(
        hidden: usize,
        heads: usize,
        kv_heads: usize,
        intermediate: usize,
        rms_eps: f32,
    ) -> Self {
        Self {
            attention: AttentionConfig {
                hidden,
                heads,
                kv_heads,
                head_dim: hidden / heads,
                qkv_bias: false,
                o_bias: false,
            },
            intermediate,
            activation: GateActivation::Silu,
            rms_eps,
            rms_gain: RmsGain::Weight,
        }
    }

    /// Gemma (RMSNorm `1+w`, GeGLU-tanh, explicit head_dim, no biases).
    pub fn gemma(
        hidden: usize,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        intermediate: usize,
        rms_eps: f32,
    ) -> Self {
        Self {
            attention: AttentionConfig {
                hidden,
                heads,
                kv_heads,
                head_dim,
                qkv_bias: false,
                o_bias: false,
            },
            intermediate,
            activation: GateActivation::GeluTanh,
            rms_eps,
            rms_gain: RmsGain::OnePlusWeight,
        }
    }
}

/// Scratch of one layer call, reused across layers and steps.
#[derive(Debug, Default, Clone)]
pub struct LayerWorkspace {
    normed: Vec<f32>,
    branch: Vec<f32>,
    mlp: Vec<f32>,
    pub attention: AttentionWorkspace,
}

/// One decoder layer over checkpoint weights (HF tensor names).
#[derive(Clone)]
pub struct DecoderLayer {
    cfg: DecoderLayerConfig,
    input_norm: Tensor,
    post_norm: Tensor,
    pub attn: AttentionBlock,
    pub mlp: GatedMlpBlock,
}

impl DecoderLayer {
    /// Loads `{prefix}.input_layernorm`, `.self_attn.*`, `.post_attention_layernorm`,
    /// `.mlp.*` (e.g. `prefix = "language_model.model.layers.3"`).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        layer: usize,
        cfg: DecoderLayerConfig,
    ) -> Result<Self, CheckpointError> {
        let d = cfg.attention.hidden;
        let norm = |name: &str| -> Result<Tensor, CheckpointError> {
            let n = format!("{prefix}.{name}.weight");
            ckpt.weight(&n, &[d])?;
            Ok(ckpt.get(&n)?.clone())
        };
        Ok(Self {
            input_norm: norm("input_layernorm")?,
            post_norm: norm("post_attention_layernorm")?,
            attn: AttentionBlock::load(ckpt, &format!("{prefix}.self_attn"), layer, cfg.attention)?,
            mlp: GatedMlpBlock::load(
                ckpt,
                &format!("{prefix}.mlp"),
                layer,
                d,
                cfg.intermediate,
                cfg.activation,
            )?,
            cfg,
        })
    }

    pub fn config(&self) -> &DecoderLayerConfig {
        &self.cfg
    }

    fn gain<'a>(&self, w: &'a Tensor) -> RmsWeight<'a> {
        let view = w.weight_view().expect("float dtype checked at load");
        match self.cfg.rms_gain {
            RmsGain::Weight => RmsWeight::Mul(view),
            RmsGain::OnePlusWeight => RmsWeight::OnePlus(view),
        }
    }

    /// Runs the layer on `x` (`s × hidden`, the residual stream) in place.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        cpu: &Cpu,
        x: &mut [f32],
        s: usize,
        ctx: &AttentionContext<'_>,
        attn_pass: BlockPass<'_>,
        mlp_pass: BlockPass<'_>,
        ws: &mut LayerWorkspace,
    ) -> Result<(), ModelError> {
        let d = self.cfg.attention.hidden;
        let layer = self.attn_layer();
        let err = |what: &str| ModelError::kernel(format!("layer{layer}.{what}"));
        ws.normed.resize(s * d, 0.0);
        ws.branch.resize(s * d, 0.0);

        rms_norm(
            cpu,
            x,
            d,
            self.gain(&self.input_norm),
            self.cfg.rms_eps,
            &mut ws.normed,
        )
        .map_err(err("input_layernorm"))?;
        self.attn.forward(
            cpu,
            &ws.normed,
            s,
            ctx,
            attn_pass,
            &mut ws.attention,
            &mut ws.branch,
        )?;
        add_into(x, &ws.branch);

        rms_norm(
            cpu,
            x,
            d,
            self.gain(&self.post_norm),
            self.cfg.rms_eps,
            &mut ws.normed,
        )
        .map_err(err("post_attention_layernorm"))?;
        self.mlp
            .forward(cpu, &ws.normed, s, mlp_pass, &mut ws.mlp, &mut ws.branch)?;
        add_into(x, &ws.branch);
        Ok(())
    }

    fn attn_layer(&self) -> usize {
        use ecovla_core::model::PrunableBlock;
        self.attn.descriptor().layer
    }
}

/// `x += y`.
fn add_into(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += *b;
    }
}
