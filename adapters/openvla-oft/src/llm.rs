//! The Llama-2 backbone as OFT runs it (`vla-architectures.md` §0.5, §1.4 steps 1–5, §7.1):
//!
//! ```text
//! input  [BOS_emb, patches (256·n_img), proprio (0|1), t1 … tn, ▁, 0 × A·K, STOP_emb]
//! layers × L   DecoderLayer (RMSNorm w·x̂, SwiGLU, RoPE θ), attention BIDIRECTIONAL over
//!              the whole sequence (the pinned transformers fork: SDPA, is_causal=False)
//! norm         final RMSNorm → H = hidden_states[-1]
//! output       H[NUM_PATCHES + P : NUM_PATCHES + P + A·K]   (NUM_PATCHES counts proprio)
//! ```
//! The output slice starts one position *before* the first action placeholder (the `▁`
//! position and placeholders 1 … A·K−1): the hidden state of the token before each action
//! token, exactly as training used it. The placeholders enter as all-zero vectors
//! (`input_embeddings * ~all_actions_mask`); STOP keeps its `</s>` embedding.
//!
//! `embed_tokens` stays in its stored dtype (bf16 in the real checkpoint) and only the rows
//! of this step's tokens are converted. Prunable blocks: each layer's attention (query heads;
//! MHA: q/k/v rows and o columns per head together) and MLP (gate/up rows, down columns).

use std::sync::Arc;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::flops::{layer_flops, LayerShape, MlpKind};
use ecovla_core::model::{LlmPass, ModelError, PrunableBlock};
use ecovla_kernels::cpu::attention::Mask;
use ecovla_kernels::cpu::norm::{rms_norm, RmsWeight};
use ecovla_kernels::cpu::rope::RopeTable;
use ecovla_kernels::cpu::Cpu;
use ecovla_kernels::tensor::Tensor;
use ecovla_nn::{AttentionContext, DecoderLayer, DecoderLayerConfig, LayerWorkspace};

use crate::config::TextConfig;
use crate::error::OftError;

pub const LLM_PREFIX: &str = "language_model.model";

/// What the action head reads, plus the full last hidden state for `llm.hidden_last`.
#[derive(Debug, Clone, PartialEq)]
pub struct OftHidden {
    /// The shifted action slice, `A·K × hidden`.
    pub actions: Vec<f32>,
    /// `hidden_states[-1]` (after the final norm), `seq × hidden`.
    pub last: Vec<f32>,
    pub seq: usize,
    pub hidden: usize,
}

/// Dimensions of the LLM.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LlmShape {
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

impl LlmShape {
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

/// One step's LLM input, before embedding.
pub struct LlmInput<'a> {
    /// `[BOS, t1 … tn, ▁, placeholders, STOP]`.
    pub ids: &'a [i64],
    /// Indices into `ids` of the action placeholders (zeroed).
    pub action_range: std::ops::Range<usize>,
    /// `NUM_PROMPT_TOKENS` (P).
    pub prompt_len: usize,
    /// Projected patch tokens of all images, `tokens × hidden`.
    pub patches: &'a [f32],
    /// The proprio token (`hidden`), when the checkpoint has a projector.
    pub proprio: Option<&'a [f32]>,
}

impl LlmInput<'_> {
    pub fn num_patches(&self, hidden: usize) -> usize {
        self.patches.len() / hidden + usize::from(self.proprio.is_some())
    }

    pub fn seq_len(&self, hidden: usize) -> usize {
        self.ids.len() + self.num_patches(hidden)
    }
}

/// The bidirectional Llama-2 backbone.
pub struct OftLlm {
    cpu: Arc<Cpu>,
    shape: LlmShape,
    embed: Tensor,
    layers: Vec<DecoderLayer>,
    norm: Tensor,
    blocks: Vec<BlockDescriptor>,
    ws: LayerWorkspace,
    rope: Option<(usize, RopeTable)>,
    x: Vec<f32>,
}

impl OftLlm {
    /// Loads `language_model.model.*` with the dimensions of `text_config`.
    pub fn load(cpu: Arc<Cpu>, ckpt: &Checkpoint, t: &TextConfig) -> Result<Self, OftError> {
        let embed_name = format!("{LLM_PREFIX}.embed_tokens.weight");
        let embed = ckpt.get(&embed_name)?.clone();
        let vocab_rows = match embed.shape() {
            [v, d] if *d == t.hidden_size => *v,
            found => {
                return Err(OftError::Checkpoint(
                    ecovla_checkpoint::CheckpointError::ShapeMismatch {
                        file: ckpt
                            .origin(&embed_name)
                            .map_or_else(|| ckpt.path().to_path_buf(), |o| o.file.clone()),
                        tensor: embed_name,
                        expected: vec![t.vocab_size, t.hidden_size],
                        found: found.to_vec(),
                    },
                ))
            }
        };
        ckpt.weight(&embed_name, &[vocab_rows, t.hidden_size])?;
        let shape = LlmShape {
            hidden: t.hidden_size,
            layers: t.num_hidden_layers,
            heads: t.num_attention_heads,
            kv_heads: t.kv_heads(),
            head_dim: t.head_dim(),
            intermediate: t.intermediate_size,
            vocab_rows,
            rms_eps: t.rms_norm_eps as f32,
            rope_theta: t.rope_theta as f32,
        };
        let cfg = DecoderLayerConfig::llama(
            shape.hidden,
            shape.heads,
            shape.kv_heads,
            shape.intermediate,
            shape.rms_eps,
        );
        let layers = (0..shape.layers)
            .map(|l| DecoderLayer::load(ckpt, &format!("{LLM_PREFIX}.layers.{l}"), l, cfg))
            .collect::<Result<Vec<_>, _>>()?;
        let norm_name = format!("{LLM_PREFIX}.norm.weight");
        ckpt.weight(&norm_name, &[shape.hidden])?;
        let blocks = layers
            .iter()
            .flat_map(|l| [l.attn.descriptor().clone(), l.mlp.descriptor().clone()])
            .collect();
        Ok(Self {
            cpu,
            shape,
            embed,
            layers,
            norm: ckpt.get(&norm_name)?.clone(),
            blocks,
            ws: LayerWorkspace::default(),
            rope: None,
            x: Vec::new(),
        })
    }

    pub fn shape(&self) -> &LlmShape {
        &self.shape
    }

    /// Attention then MLP of each layer: blocks `2l` and `2l + 1`.
    pub fn blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    /// Converts the embedding row of `id` into `out`.
    fn embed_row(&self, id: i64, out: &mut [f32]) -> Result<(), ModelError> {
        let d = self.shape.hidden;
        if id < 0 || id as usize >= self.shape.vocab_rows {
            return Err(ModelError::Input {
                what: "token id".into(),
                expected: format!("0 ≤ id < {} (embed_tokens rows)", self.shape.vocab_rows),
                found: id.to_string(),
            });
        }
        let view = self.embed.weight_view().expect("float checked at load");
        view.read_into(id as usize * d, out);
        Ok(())
    }

    /// Builds the input sequence `seq × hidden` into `x`.
    fn assemble(&self, input: &LlmInput<'_>, x: &mut Vec<f32>) -> Result<usize, ModelError> {
        let d = self.shape.hidden;
        if input.patches.len() % d != 0 {
            return Err(ModelError::Input {
                what: "projected patches".into(),
                expected: format!("a multiple of hidden = {d}"),
                found: input.patches.len().to_string(),
            });
        }
        let s = input.seq_len(d);
        x.clear();
        x.resize(s * d, 0.0);
        self.embed_row(input.ids[0], &mut x[..d])?;
        let mut row = 1;
        x[row * d..(row * d + input.patches.len())].copy_from_slice(input.patches);
        row += input.patches.len() / d;
        if let Some(p) = input.proprio {
            x[row * d..(row + 1) * d].copy_from_slice(p);
            row += 1;
        }
        for (i, &id) in input.ids.iter().enumerate().skip(1) {
            let out = &mut x[row * d..(row + 1) * d];
            if input.action_range.contains(&i) {
                // `input_embeddings * ~all_actions_mask`: all-zero vectors.
                out.fill(0.0);
            } else {
                self.embed_row(id, out)?;
            }
            row += 1;
        }
        debug_assert_eq!(row, s);
        Ok(s)
    }

    /// The whole LLM pass.
    pub fn forward(
        &mut self,
        input: &LlmInput<'_>,
        mut pass: LlmPass<'_>,
    ) -> Result<OftHidden, ModelError> {
        let d = self.shape.hidden;
        let mut x = std::mem::take(&mut self.x);
        let s = self.assemble(input, &mut x)?;
        if self.rope.as_ref().is_none_or(|(n, _)| *n != s) {
            let positions: Vec<i64> = (0..s as i64).collect();
            let table = RopeTable::new(&positions, self.shape.head_dim, self.shape.rope_theta)
                .map_err(ModelError::kernel("llm.rope"))?;
            self.rope = Some((s, table));
        }
        let rope = &self.rope.as_ref().expect("built above").1;
        let ctx = AttentionContext::new(Some(rope), Mask::Full);
        for (l, layer) in self.layers.iter().enumerate() {
            let (a, m) = pass.layer(2 * l);
            layer.forward(&self.cpu, &mut x, s, &ctx, a, m, &mut self.ws)?;
        }
        let mut last = vec![0.0; s * d];
        rms_norm(
            &self.cpu,
            &x,
            d,
            RmsWeight::Mul(self.norm.weight_view().expect("float checked at load")),
            self.shape.rms_eps,
            &mut last,
        )
        .map_err(ModelError::kernel("llm.norm"))?;
        self.x = x;
        let start = input.num_patches(d) + input.prompt_len;
        let n = input.action_range.len();
        let actions = last[start * d..(start + n) * d].to_vec();
        Ok(OftHidden {
            actions,
            last,
            seq: s,
            hidden: d,
        })
    }

    /// FLOPs of the decoder layers and the final norm over `seq` tokens.
    pub fn flops(&self, seq: usize, pattern: Option<&PruningPattern>) -> u64 {
        let shape = self.shape.layer_shape();
        let kept = |b: usize, all: usize| pattern.and_then(|p| p.kept(b)).map_or(all, |k| k.len());
        let layers: u64 = (0..self.shape.layers)
            .map(|l| {
                layer_flops(
                    &shape,
                    seq,
                    seq,
                    kept(2 * l, self.shape.heads),
                    kept(2 * l + 1, self.shape.intermediate),
                )
            })
            .sum();
        layers + 4 * (seq * self.shape.hidden) as u64
    }
}
