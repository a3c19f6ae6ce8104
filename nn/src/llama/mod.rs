//! Llama-2 as the OpenVLA family runs it — token embedding, decoder layers (RMSNorm `w·x̂`,
//! SwiGLU, RoPE θ), final RMSNorm — with bidirectional attention (OpenVLA-OFT's pinned
//! transformers fork) or causal attention (stock transformers: CogACT). Each model builds
//! its own input sequence (images, proprio, prompt, action slots) and reads its own
//! positions of the output; [`Llama`] runs the rest. `embed_tokens` stays in its stored
//! dtype (bf16 in the real checkpoints) and only the rows of a step's tokens are
//! converted.

use std::ops::Range;
use std::path::Path;

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::eap::PruningPattern;
use ecovla_core::flops::{layer_flops_reading, LayerShape, MlpKind};
use ecovla_core::model::{LlmPass, Module, ModuleVisitor, PrunableBlock};
use ecovla_core::tokens::{KeptTokens, Probe, TokenReduction};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Gain, Mask, Rope};
use ecovla_kernels::{Device, Role, Tensor, ViewMut, Weight};
use serde::Deserialize;

use crate::attention::AttentionContext;
use crate::decoder::{keep_tokens, DecoderLayer, DecoderLayerConfig, LayerOutputs, LayerWorkspace};
use crate::files::LoadError;
use crate::param;
use crate::reuse::{ReuseSequence, ReuseState};

/// transformers' `LlamaConfig` as a checkpoint's `config.json` stores it, with the
/// **transformers 4.40.1** defaults for absent keys (what OpenVLA's `text_config` relies on:
/// it holds only the keys that differ from the defaults, `docs/architectures.md`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct LlamaConfig {
    #[serde(default = "text_defaults::model_type")]
    pub model_type: String,
    #[serde(default = "text_defaults::hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "text_defaults::intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "text_defaults::num_hidden_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "text_defaults::num_attention_heads")]
    pub num_attention_heads: usize,
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default = "text_defaults::rms_norm_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "text_defaults::rope_theta")]
    pub rope_theta: f64,
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    #[serde(default = "text_defaults::hidden_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default = "text_defaults::max_position_embeddings")]
    pub max_position_embeddings: usize,
    #[serde(default = "text_defaults::vocab_size")]
    pub vocab_size: usize,
    #[serde(default)]
    pub pad_token_id: Option<i64>,
}

impl Default for LlamaConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("every key has a default")
    }
}

mod text_defaults {
    pub fn model_type() -> String {
        "llama".into()
    }
    pub fn hidden_size() -> usize {
        4096
    }
    pub fn intermediate_size() -> usize {
        11008
    }
    pub fn num_hidden_layers() -> usize {
        32
    }
    pub fn num_attention_heads() -> usize {
        32
    }
    pub fn rms_norm_eps() -> f64 {
        1e-6
    }
    pub fn rope_theta() -> f64 {
        10000.0
    }
    pub fn hidden_act() -> String {
        "silu".into()
    }
    pub fn max_position_embeddings() -> usize {
        2048
    }
    pub fn vocab_size() -> usize {
        32000
    }
}

impl LlamaConfig {
    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// Refuses what the Llama model here does not implement, naming the key (under
    /// `prefix`, e.g. `text_config`) in `path`.
    pub fn validate(&self, path: &Path, prefix: &str) -> Result<(), LoadError> {
        let t = self;
        let tkey = |k: &str, d: String| LoadError::key(path, format!("{prefix}.{k}"), d);
        if t.model_type != "llama" {
            return Err(tkey(
                "model_type",
                format!("expected \"llama\", found {:?}", t.model_type),
            ));
        }
        if t.hidden_act != "silu" {
            return Err(tkey(
                "hidden_act",
                format!("expected \"silu\", found {:?}", t.hidden_act),
            ));
        }
        if t.attention_bias {
            return Err(tkey(
                "attention_bias",
                "Llama-2 has no attention biases".into(),
            ));
        }
        if t.rope_scaling.as_ref().is_some_and(|v| !v.is_null()) {
            return Err(tkey("rope_scaling", "RoPE scaling is not supported".into()));
        }
        if t.num_attention_heads == 0 || !t.hidden_size.is_multiple_of(t.num_attention_heads) {
            return Err(tkey(
                "num_attention_heads",
                format!(
                    "{} heads do not divide hidden_size {}",
                    t.num_attention_heads, t.hidden_size
                ),
            ));
        }
        if t.kv_heads() == 0 || !t.num_attention_heads.is_multiple_of(t.kv_heads()) {
            return Err(tkey(
                "num_key_value_heads",
                format!(
                    "{} kv heads do not divide {} heads",
                    t.kv_heads(),
                    t.num_attention_heads
                ),
            ));
        }
        if !t.head_dim().is_multiple_of(2) {
            return Err(tkey("hidden_size", "RoPE needs an even head_dim".into()));
        }
        Ok(())
    }
}

/// Which keys each position attends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Attention {
    /// Every position attends every position (OpenVLA-OFT: SDPA with `is_causal=False`).
    Bidirectional,
    /// Position `i` attends `0..=i` (CogACT, stock Llama-2).
    Causal,
}

/// Dimensions of a loaded Llama.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LlamaShape {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub intermediate: usize,
    /// Rows of `embed_tokens` (the padded vocabulary).
    pub vocab_rows: usize,
    pub rms_eps: f32,
    pub rope_theta: f32,
}

impl LlamaShape {
    pub fn layer_shape(&self) -> LayerShape {
        LayerShape {
            hidden: self.hidden,
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
            intermediate: self.intermediate,
            mlp: MlpKind::Gated,
            rope: true,
        }
    }
}

/// Token embedding, decoder layers and final norm of a Llama under one tensor prefix.
pub struct Llama {
    shape: LlamaShape,
    attention: Attention,
    embed: Weight,
    layers: Vec<DecoderLayer>,
    norm: Weight,
    ws: LayerWorkspace,
    /// The RoPE table of the last sequence length (positions `0..s`).
    rope: Option<(usize, Rope)>,
    /// The residual stream of a token-reduced pass's shortened layers.
    kept_x: Tensor,
    /// VLA-Cache: every layer's keys and values of the whole sequence, as the last reusing
    /// pass left them.
    reuse: ReuseState,
}

impl Llama {
    /// Loads `{prefix}.embed_tokens`, `{prefix}.layers.*` and `{prefix}.norm` with the
    /// dimensions of `cfg` (`embed_tokens` may have more rows than `vocab_size`: a
    /// vocabulary padded to a multiple of 64).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        cfg: &LlamaConfig,
        attention: Attention,
    ) -> Result<Self, ModelError> {
        let embed_name = format!("{prefix}.embed_tokens.weight");
        let vocab_rows = match ckpt.get(&embed_name)?.shape() {
            [v, d] if *d == cfg.hidden_size => *v,
            found => {
                return Err(CheckpointError::ShapeMismatch {
                    file: ckpt
                        .origin(&embed_name)
                        .map_or_else(|| ckpt.path().to_path_buf(), |o| o.file.clone()),
                    tensor: embed_name,
                    expected: vec![cfg.vocab_size, cfg.hidden_size],
                    found: found.to_vec(),
                }
                .into())
            }
        };
        let shape = LlamaShape {
            hidden: cfg.hidden_size,
            layers: cfg.num_hidden_layers,
            heads: cfg.num_attention_heads,
            kv_heads: cfg.kv_heads(),
            head_dim: cfg.head_dim(),
            intermediate: cfg.intermediate_size,
            vocab_rows,
            rms_eps: cfg.rms_norm_eps as f32,
            rope_theta: cfg.rope_theta as f32,
        };
        let layer_cfg = DecoderLayerConfig::llama(
            shape.hidden,
            shape.heads,
            shape.kv_heads,
            shape.intermediate,
            shape.rms_eps,
        );
        let layers = (0..shape.layers)
            .map(|l| DecoderLayer::load(ckpt, &format!("{prefix}.layers.{l}"), l, layer_cfg))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            embed: param::load(ckpt, &embed_name, &[vocab_rows, shape.hidden], Role::Table)?,
            norm: param::load(
                ckpt,
                &format!("{prefix}.norm.weight"),
                &[shape.hidden],
                Role::Values,
            )?,
            shape,
            attention,
            layers,
            ws: LayerWorkspace::default(),
            rope: None,
            kept_x: Tensor::default(),
            reuse: ReuseState::default(),
        })
    }

    pub fn shape(&self) -> &LlamaShape {
        &self.shape
    }

    /// The embeddings of `ids` into the rows of `out` (`ids.len() × hidden`); an id outside
    /// `embed_tokens` is an error naming it.
    pub fn embed(&self, device: &Device, ids: &[i64], out: ViewMut<'_>) -> Result<(), ModelError> {
        if let Some(&id) = ids
            .iter()
            .find(|&&id| id < 0 || id as usize >= self.shape.vocab_rows)
        {
            return Err(ModelError::Input {
                what: "token id".into(),
                expected: format!("0 ≤ id < {} (embed_tokens rows)", self.shape.vocab_rows),
                found: id.to_string(),
            });
        }
        ops::embedding(device, &self.embed, ids, None, out)
            .map_err(ModelError::kernel("llm.embed_tokens"))
    }

    /// The decoder layers over the assembled input `x` (`seq × hidden`, positions
    /// `0..seq`, the residual stream, changed in place), then the final norm into `last`
    /// (`hidden_states[-1]`); each prunable block runs as `pass` says for it.
    ///
    /// `read` names the positions whose hidden states the caller reads (contiguous, never
    /// dropped by a token reduction): `last` holds those rows, in order, and the last layer
    /// computes only them (the rest of it is its keys and values; see [`LayerOutputs`]).
    /// `None`: every row.
    ///
    /// With a token reduction (FastV), layer K − 1 also yields the attention the last
    /// position gives every token, `tokens` picks the kept positions, and layers K… run on
    /// those rows only, with their original RoPE positions; without `read`, `last` then
    /// holds the kept rows (row `i` is position `tokens.kept().positions[i]`). `x` is the
    /// input of layer K then, and otherwise of the last layer where it skipped rows.
    pub fn forward(
        &mut self,
        device: &Device,
        x: &mut Tensor,
        mut pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
        read: Option<Range<usize>>,
        last: &mut Tensor,
    ) -> Result<(), ModelError> {
        let s = x.view().row_count();
        let n_layers = self.layers.len();
        if let Some(r) = read.as_ref().filter(|r| r.is_empty() || r.end > s) {
            return Err(ModelError::Input {
                what: "rows read from the LLM".into(),
                expected: format!("a non-empty range of positions below {s}"),
                found: format!("{r:?}"),
            });
        }
        if let Some(plan) = tokens.reuse_plan(n_layers, s)? {
            let plan = plan.clone();
            let positions: Vec<i64> = (0..s as i64).collect();
            let seq = ReuseSequence {
                positions: &positions,
                head_dim: self.shape.head_dim,
                rope_theta: self.shape.rope_theta,
                causal: self.attention == Attention::Causal,
                key_valid: None,
            };
            let (layers, ws) = (&self.layers, &mut self.ws);
            let stream = self.reuse.run(
                device,
                layers,
                ws,
                x,
                seq,
                pass,
                tokens,
                plan,
                read.clone(),
                |_, _, _| Ok(()),
            )?;
            let rows = read_rows(read, tokens.kept())?;
            return final_norm(device, &self.norm, self.shape.rms_eps, stream, rows, last);
        }
        let probe = tokens.probe(n_layers, s)?;
        if self.rope.as_ref().is_none_or(|(n, _)| *n != s) {
            let positions: Vec<i64> = (0..s as i64).collect();
            let table = self.rope_table(device, &positions)?;
            self.rope = Some((s, table));
        }
        let rope = &self.rope.as_ref().expect("built above").1;
        let mask = match self.attention {
            // Causal over the kept rows is causal over their positions: the order is kept.
            Attention::Bidirectional => Mask::Full,
            Attention::Causal => Mask::Causal { offset: 0 },
        };
        let split = probe.map_or(n_layers, |(l, _)| l + 1);
        let probe_row = probe.map(|(_, q)| [q]);
        // The last layer computes only the read rows (at RoPE positions `positions`). Every
        // table below is rows of the one of `0..s`: position `p` is its row `p`.
        let rope_rows = |positions: &[usize]| {
            rope.rows(device, positions)
                .map_err(ModelError::kernel("llm.rope"))
        };
        let last_reads = |positions: &[usize], rows: Range<usize>| -> Result<_, ModelError> {
            Ok((rows, rope_rows(positions)?))
        };
        let unreduced_read = match (&read, probe) {
            (Some(r), None) => {
                let positions: Vec<usize> = r.clone().collect();
                Some(last_reads(&positions, r.clone())?)
            }
            _ => None,
        };
        for (l, layer) in self.layers[..split].iter().enumerate() {
            let mut ctx = AttentionContext::new(Some(rope), mask);
            if l + 1 == split {
                ctx.received_from = probe_row.as_ref().map_or(&[], |r| &r[..]);
            }
            let outputs = outputs_at(l, n_layers, &unreduced_read);
            layer.forward_reading(device, x, &ctx, &mut pass, &mut self.ws, outputs)?;
        }
        let mut stream = &mut *x;
        if probe.is_some() {
            let kept = keep_tokens(device, tokens, &self.ws, x, &mut self.kept_x)?;
            let positions = &kept.positions;
            let kept_rope = rope_rows(positions)?;
            let reduced_read = match read_rows(read.clone(), Some(kept))? {
                Some(rows) if split < n_layers => Some(last_reads(&positions[rows.clone()], rows)?),
                _ => None,
            };
            let ctx = AttentionContext::new(Some(&kept_rope), mask);
            for (l, layer) in self.layers.iter().enumerate().skip(split) {
                let outputs = outputs_at(l, n_layers, &reduced_read);
                let x = &mut self.kept_x;
                layer.forward_reading(device, x, &ctx, &mut pass, &mut self.ws, outputs)?;
            }
            stream = &mut self.kept_x;
        }
        let rows = read_rows(read, tokens.kept())?;
        final_norm(device, &self.norm, self.shape.rms_eps, stream, rows, last)
    }

    fn rope_table(&self, device: &Device, positions: &[i64]) -> Result<Rope, ModelError> {
        Rope::new(
            device,
            positions,
            self.shape.head_dim,
            self.shape.rope_theta,
        )
        .map_err(ModelError::kernel("llm.rope"))
    }

    /// FLOPs of the decoder layers and the final norm over `seq` tokens, of a pass whose
    /// caller reads positions `read` ([`Llama::forward`]; `None`: every row), `collecting`
    /// energies or not ([`LlmPass::collects`]: then the last layer computes every row).
    pub fn flops(
        &self,
        seq: usize,
        pattern: Option<&PruningPattern>,
        read: Option<Range<usize>>,
        collecting: bool,
    ) -> u64 {
        self.flops_tokens(seq, pattern, None, read, collecting)
    }

    /// [`Llama::flops`] for a pass that ran layers `kept.layer…` on the kept tokens only
    /// (the probe layer's received-attention row included: `2·seq·head_dim` per head).
    pub fn flops_tokens(
        &self,
        seq: usize,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
        read: Option<Range<usize>>,
        collecting: bool,
    ) -> u64 {
        let shape = self.shape.layer_shape();
        let kept_groups = |b: &dyn PrunableBlock, all: usize| {
            pattern
                .zip(b.id())
                .and_then(|(p, id)| p.kept(id.index()))
                .map_or(all, <[u32]>::len)
        };
        let n_layers = self.layers.len();
        let seq_at = |l: usize| kept.map_or(seq, |k| k.seq_at(l));
        // The last layer computes only the read rows (VLA-Cache: and its text rows), except
        // as FastV's probe layer and in a pass collecting energies (see `forward`).
        let last_rows = read
            .as_ref()
            .filter(|_| !collecting)
            .and_then(|r| match kept {
                None => Some(r.len()),
                Some(k) if k.probe == Probe::BeforeCut => (k.layer < n_layers).then_some(r.len()),
                Some(k) => Some(k.last_layer_span(r).len()),
            });
        let layers: u64 = self
            .layers
            .iter()
            .enumerate()
            .map(|(l, layer)| {
                let (s, heads) = (seq_at(l), kept_groups(&layer.attn, self.shape.heads));
                let keys = kept.map_or(s, |k| k.keys_at(l));
                let probe = kept.map_or(0, |k| k.probe_flops(l, self.shape.head_dim, heads));
                let rows = last_rows.filter(|_| l + 1 == n_layers).unwrap_or(s);
                let channels = kept_groups(&layer.mlp, self.shape.intermediate);
                layer_flops_reading(&shape, s, rows, keys, heads, channels) + probe
            })
            .sum();
        let out_rows = read.map_or(seq_at(n_layers), |r| r.len());
        layers + 4 * (out_rows * self.shape.hidden) as u64
    }
}

impl Module for Llama {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.embed.visit(v)?;
        self.layers.visit(v)?;
        self.norm.visit(v)
    }
}

/// The final RMSNorm (`norm`) of the stream's `rows` (`None`: all) into `last`.
fn final_norm(
    device: &Device,
    norm: &Weight,
    eps: f32,
    stream: &Tensor,
    rows: Option<Range<usize>>,
    last: &mut Tensor,
) -> Result<(), ModelError> {
    let (all, d) = stream.view().shape();
    let rows = rows.unwrap_or(0..all);
    last.resize(device, &[rows.len(), d])?;
    ops::rms_norm(
        device,
        stream.rows(rows)?,
        Gain::Mul(norm),
        eps,
        last.view_mut(),
    )
    .map_err(ModelError::kernel("llm.norm"))
}

/// What layer `l` of `n_layers` computes when the last one computes only `last_rows` (with
/// the RoPE table of their positions).
fn outputs_at(
    l: usize,
    n_layers: usize,
    last_rows: &Option<(Range<usize>, Rope)>,
) -> LayerOutputs<'_> {
    match last_rows {
        Some((rows, rope)) if l + 1 == n_layers => LayerOutputs::Rows {
            rows: rows.clone(),
            rope: Some(rope),
        },
        _ => LayerOutputs::All,
    }
}

/// The stream rows of the read positions `read` after a reduction that kept `kept`.
fn read_rows(
    read: Option<Range<usize>>,
    kept: Option<&KeptTokens>,
) -> Result<Option<Range<usize>>, ModelError> {
    let (Some(read), Some(kept)) = (read.clone(), kept) else {
        return Ok(read);
    };
    let first = kept.row_of(read.start);
    match first.zip(kept.row_of(read.end - 1)) {
        Some((a, b)) if b - a + 1 == read.len() => Ok(Some(a..b + 1)),
        _ => Err(ModelError::Unsupported {
            what: "token reduction".into(),
            detail: format!("it dropped some of the positions {read:?} the model reads"),
        }),
    }
}

#[cfg(test)]
mod tests;
