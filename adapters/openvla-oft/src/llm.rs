//! The Llama-2 backbone as OFT runs it (`docs/architectures.md`), on the shared
//! bidirectional [`Llama`]:
//!
//! ```text
//! input  [BOS_emb, patches (256·n_img), proprio (0|1), t1 … tn, ▁, 0 × A·K, STOP_emb]
//! layers × L   Llama decoder layers, attention BIDIRECTIONAL over the whole sequence
//!              (the pinned transformers fork: SDPA, is_causal=False)
//! norm         final RMSNorm → H = hidden_states[-1]
//! output       H[NUM_PATCHES + P : NUM_PATCHES + P + A·K]   (NUM_PATCHES counts proprio)
//! ```
//! The output slice starts one position *before* the first action placeholder (the `▁`
//! position and placeholders 1 … A·K−1): the hidden state of the token before each action
//! token, exactly as training used it. The placeholders enter as all-zero vectors
//! (`input_embeddings * ~all_actions_mask`); STOP keeps its `</s>` embedding.
//!
//! The patch tokens (rows `1 … 256·n_img`) are the visual tokens a token reduction may drop;
//! BOS, proprio, the prompt and the action positions always stay, so the action slice is
//! the same positions, found in the shortened output by position.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::eap::PruningPattern;
use ecovla_core::model::{LlmPass, Module, ModuleVisitor};
use ecovla_core::tokens::{KeptTokens, TokenReduction, VisualTokens};
use ecovla_core::ModelError;
use ecovla_kernels::{ops, Device, Tensor, View};
use ecovla_nn::{Attention, Llama, LlamaConfig, LlamaShape};

pub const LLM_PREFIX: &str = "language_model.model";

/// What the action head reads: the action slice of the last hidden state.
#[derive(Debug, Clone)]
pub struct OftHidden {
    /// The rows of `hidden_states[-1]` (after the final norm) the head reads, `A·K ×
    /// hidden`: the only rows the last layer computes.
    pub last: Tensor,
    /// The sequence positions of those rows.
    pub positions: std::ops::Range<usize>,
}

impl OftHidden {
    /// The shifted action slice, `A·K × hidden`.
    pub fn actions(&self) -> View<'_> {
        self.last.view()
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
    pub patches: View<'a>,
    /// The proprio token (`1 × hidden`), when the checkpoint has a projector.
    pub proprio: Option<View<'a>>,
}

impl LlmInput<'_> {
    /// `NUM_PATCHES`: patch tokens plus the proprio token.
    pub fn num_patches(&self) -> usize {
        self.patches.row_count() + usize::from(self.proprio.is_some())
    }

    pub fn seq_len(&self) -> usize {
        self.ids.len() + self.num_patches()
    }

    /// The positions whose last hidden states the head reads: from the one before the first
    /// action placeholder, `A·K` of them.
    pub fn read_positions(&self) -> std::ops::Range<usize> {
        let start = self.num_patches() + self.prompt_len;
        start..start + self.action_range.len()
    }

    /// The task instruction's positions: the prompt after BOS, up to the first action slot.
    pub fn text_positions(&self) -> std::ops::Range<usize> {
        self.num_patches() + 1..self.num_patches() + self.prompt_len
    }

    /// The patch tokens' positions, `per_image` per camera, after BOS.
    pub fn visual_tokens(&self, per_image: usize) -> Result<VisualTokens, ModelError> {
        let n = self.patches.row_count() / per_image.max(1);
        VisualTokens::new(
            (0..n)
                .map(|i| 1 + i * per_image..1 + (i + 1) * per_image)
                .collect(),
        )
    }
}

/// The bidirectional Llama-2 backbone and its input sequence.
pub struct OftLlm {
    llm: Llama,
    /// The assembled input and residual stream.
    x: Tensor,
}

impl OftLlm {
    /// Loads `language_model.model.*` with the dimensions of `text_config`.
    pub fn load(ckpt: &Checkpoint, text: &LlamaConfig) -> Result<Self, ModelError> {
        Ok(Self {
            llm: Llama::load(ckpt, LLM_PREFIX, text, Attention::Bidirectional)?,
            x: Tensor::default(),
        })
    }

    pub fn shape(&self) -> &LlamaShape {
        self.llm.shape()
    }

    /// Builds the input sequence `seq × hidden` into `self.x`.
    fn assemble(&mut self, device: &Device, input: &LlmInput<'_>) -> Result<(), ModelError> {
        let d = self.llm.shape().hidden;
        if input.patches.cols() != d {
            return Err(ModelError::Input {
                what: "projected patches".into(),
                expected: format!("rows of hidden = {d}"),
                found: format!("{} columns", input.patches.cols()),
            });
        }
        let s = input.seq_len();
        let patches = input.patches.row_count();
        let text0 = 1 + input.num_patches();
        let err = |what: &'static str| ModelError::kernel(format!("llm.input.{what}"));
        self.x.resize(device, &[s, d])?;
        self.llm
            .embed(device, &input.ids[..1], self.x.rows_mut(0..1)?)?;
        ops::copy(device, input.patches, self.x.rows_mut(1..1 + patches)?)
            .map_err(err("patches"))?;
        if let Some(p) = input.proprio {
            ops::copy(device, p, self.x.rows_mut(1 + patches..text0)?).map_err(err("proprio"))?;
        }
        self.llm
            .embed(device, &input.ids[1..], self.x.rows_mut(text0..s)?)?;
        // `input_embeddings * ~all_actions_mask`: the placeholders are all-zero vectors.
        let a = &input.action_range;
        let rows = text0 + a.start - 1..text0 + a.end - 1;
        ops::fill(device, self.x.rows_mut(rows)?, 0.0).map_err(err("action_placeholders"))?;
        Ok(())
    }

    /// The whole LLM pass, with `tokens`' reduction; the last layer computes only the
    /// action slice the head reads (the rest of it is its keys and values).
    pub fn forward(
        &mut self,
        device: &Device,
        input: &LlmInput<'_>,
        pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
    ) -> Result<OftHidden, ModelError> {
        self.assemble(device, input)?;
        let mut last = Tensor::default();
        let read = input.read_positions();
        // Non-visual positions are never dropped: the slice stays contiguous.
        self.llm.forward(
            device,
            &mut self.x,
            pass,
            tokens,
            Some(read.clone()),
            &mut last,
        )?;
        Ok(OftHidden {
            last,
            positions: read,
        })
    }

    /// FLOPs of the decoder layers and the final norm over `seq` tokens, the layers after a
    /// token reduction over the kept ones, the last layer over the positions `read` the head
    /// reads unless the pass is `collecting` energies ([`Llama::flops_tokens`]).
    pub fn flops(
        &self,
        seq: usize,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
        read: std::ops::Range<usize>,
        collecting: bool,
    ) -> u64 {
        self.llm
            .flops_tokens(seq, pattern, kept, Some(read), collecting)
    }
}

impl Module for OftLlm {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.llm.visit(v)
    }
}
