//! A pre-norm transformer decoder layer covering Llama-2 and Gemma (`docs/architectures.md`:
//! Llama-2 in the OpenVLA family, π0.5):
//!
//! ```text
//! x ← x + attn(RMSNorm₁(x))        Llama: w·x̂, SwiGLU, MHA, RoPE
//! x ← x + mlp(RMSNorm₂(x))         Gemma: (1+w)·x̂, GeGLU-tanh, MQA (head_dim 256), RoPE
//! ```
//! Its two halves are prunable blocks; each runs dense, dense while collecting energies,
//! or sparse with a kept set, without copying weights.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::model::{LlmPass, Module, ModuleVisitor, PrunableBlock};
use ecovla_core::tokens::{KeptTokens, TokenReduction};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Gain, GateActivation, Rope};
use ecovla_kernels::{Device, Role, Tensor, Weight};

use crate::attention::{
    AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace, QueryRows,
};
use crate::mlp::GatedMlpBlock;
use crate::param;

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
    normed: Tensor,
    branch: Tensor,
    mlp: Tensor,
    pub attention: AttentionWorkspace,
}

/// A token reduction's cut, after its probe layer ran with
/// [`AttentionContext::received_from`]: `tokens` picks the kept positions from the attention
/// the probe row gave (left in `ws`), and their rows of the residual stream `x` go to
/// `kept_x`, in order — the input of the shortened layers.
pub fn keep_tokens<'t>(
    device: &Device,
    tokens: &'t mut TokenReduction,
    ws: &LayerWorkspace,
    x: &Tensor,
    kept_x: &mut Tensor,
) -> Result<&'t KeptTokens, ModelError> {
    let received = ws.attention.received.to_f32_vec()?;
    let kept = tokens.select(&received)?;
    kept_x.resize(device, &[kept.positions.len(), x.view().cols()])?;
    ops::select_rows(device, x.view(), &kept.positions, kept_x.view_mut())
        .map_err(ModelError::kernel("token_reduction"))?;
    Ok(kept)
}

/// One decoder layer over checkpoint weights (HF tensor names).
#[derive(Clone, Debug)]
pub struct DecoderLayer {
    cfg: DecoderLayerConfig,
    input_norm: Weight,
    post_norm: Weight,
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
    ) -> Result<Self, ModelError> {
        let d = cfg.attention.hidden;
        let norm =
            |name: &str| param::load(ckpt, &format!("{prefix}.{name}.weight"), &[d], Role::Values);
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

    fn gain<'a>(&self, w: &'a Weight) -> Gain<'a> {
        match self.cfg.rms_gain {
            RmsGain::Weight => Gain::Mul(w),
            RmsGain::OnePlusWeight => Gain::OnePlus(w),
        }
    }

    /// Runs the layer on `x` (`s × hidden`, the residual stream) in place; each half runs
    /// as `pass` says for it.
    pub fn forward(
        &self,
        device: &Device,
        x: &mut Tensor,
        ctx: &AttentionContext<'_>,
        pass: &mut LlmPass<'_>,
        ws: &mut LayerWorkspace,
    ) -> Result<(), ModelError> {
        self.forward_reading(device, x, ctx, pass, ws, LayerOutputs::All)
    }

    /// [`DecoderLayer::forward`] when only `outputs` of the layer are read: the rest is not
    /// computed (see [`LayerOutputs`]), except in a pass that collects energies, which
    /// computes every row so that they sum over every token.
    pub fn forward_reading(
        &self,
        device: &Device,
        x: &mut Tensor,
        ctx: &AttentionContext<'_>,
        pass: &mut LlmPass<'_>,
        ws: &mut LayerWorkspace,
        outputs: LayerOutputs<'_>,
    ) -> Result<(), ModelError> {
        let (s, d) = x.view().shape();
        let layer = self.attn.descriptor().layer;
        let err = |what: &str| ModelError::kernel(format!("layer{layer}.{what}"));
        let eps = self.cfg.rms_eps;
        ws.normed.resize(device, &[s, d])?;
        ops::rms_norm(
            device,
            x.view(),
            self.gain(&self.input_norm),
            eps,
            ws.normed.view_mut(),
        )
        .map_err(err("input_layernorm"))?;

        let outputs = if pass.collects() {
            LayerOutputs::All
        } else {
            outputs
        };
        let (rows, ctx) = match outputs {
            LayerOutputs::All => (0..s, ctx.clone()),
            LayerOutputs::Rows { rows, rope } => {
                let queries = Some(QueryRows {
                    rows: rows.clone(),
                    rope,
                });
                (
                    rows,
                    AttentionContext {
                        queries,
                        ..ctx.clone()
                    },
                )
            }
            LayerOutputs::KeysValues => {
                let attn = pass.block(&self.attn);
                return self.attn.keys_values(
                    device,
                    ws.normed.view(),
                    ctx,
                    attn,
                    &mut ws.attention,
                );
            }
            LayerOutputs::AttentionMaps { rows, rope } => {
                let queries = Some(QueryRows { rows, rope });
                let ctx = AttentionContext {
                    queries,
                    ..ctx.clone()
                };
                let attn = pass.block(&self.attn);
                return self.attn.attention_only(
                    device,
                    ws.normed.view(),
                    &ctx,
                    attn,
                    &mut ws.attention,
                );
            }
        };
        let n = rows.len();
        ws.branch.resize(device, &[n, d])?;
        self.attn.forward(
            device,
            ws.normed.view(),
            &ctx,
            pass.block(&self.attn),
            &mut ws.attention,
            ws.branch.view_mut(),
        )?;
        ops::add(device, x.rows_mut(rows.clone())?, ws.branch.view()).map_err(err("residual"))?;

        ws.normed.resize(device, &[n, d])?;
        ops::rms_norm(
            device,
            x.rows(rows.clone())?,
            self.gain(&self.post_norm),
            eps,
            ws.normed.view_mut(),
        )
        .map_err(err("post_attention_layernorm"))?;
        self.mlp.forward(
            device,
            ws.normed.view(),
            pass.block(&self.mlp),
            &mut ws.mlp,
            ws.branch.view_mut(),
        )?;
        ops::add(device, x.rows_mut(rows)?, ws.branch.view()).map_err(err("residual"))?;
        Ok(())
    }
}

/// Which rows of a layer's output anything downstream reads (the last layer's: the rows an
/// action expert takes its hidden states from, or none when it reads only the K/V cache).
/// Rows are independent after attention — the projections, norms and MLP act row by row, and
/// a query row's attention does not depend on the other query rows — so computing fewer
/// rows gives the read rows exactly the values of the whole layer.
#[derive(Clone)]
pub enum LayerOutputs<'a> {
    /// Every row.
    All,
    /// Rows `rows` of the stream: only they are updated (the other rows of `x` keep the
    /// layer's input), their queries rotated with `rope` (their positions).
    Rows {
        rows: std::ops::Range<usize>,
        rope: Option<&'a Rope>,
    },
    /// None: only the keys and values (left in the attention workspace); `x` is unchanged.
    KeysValues,
    /// None, but rows `rows` attend: the keys and values, and the attention maps
    /// [`AttentionContext::received_from`] asks for (its indices counting from
    /// `rows.start`); nothing after the attention runs, `x` is unchanged.
    AttentionMaps {
        rows: std::ops::Range<usize>,
        rope: Option<&'a Rope>,
    },
}

impl Module for DecoderLayer {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.input_norm.visit(v)?;
        self.attn.visit(v)?;
        self.post_norm.visit(v)?;
        self.mlp.visit(v)
    }
}
