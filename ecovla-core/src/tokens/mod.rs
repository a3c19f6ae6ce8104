//! Visual-token reduction beside the channel pruner (`docs/pruning.md#visual-token-reduction-tokens`).
//!
//! An adapter declares which positions of its LLM input are visual tokens, per camera
//! ([`VisualTokens`], from the backbone's `visual_tokens`);
//! the engine decides per step which reduction runs ([`TokenReduction`]); the LLM runs it
//! and records what it kept ([`KeptTokens`]). The reduction composes with any channel
//! pattern: the two act on different axes of the same pass (tokens × channels).
//!
//! FastV (Chen et al., ECCV 2024; `pkunlp-icler/FastV`,
//! `src/transformers/src/transformers/models/llama/modeling_llama.py`, the in-place mode):
//!
//! ```text
//! layer K−1   a[j] = mean over heads of softmax(q_last · k_jᵀ / √d)      (last position)
//! after it    keep the ⌈(1 − R)·N⌉ visual tokens with the largest a[j] (N visual tokens),
//!             every other position, in their order; drop the rest from the residual stream
//! layers K…   run on the shorter sequence; the kept tokens keep their position ids (RoPE)
//! ```
//!
//! The ranking is over all cameras' visual tokens together (the original has one image);
//! ties go to the earlier position.

mod fastv;

pub use fastv::FastV;

use std::ops::Range;

use crate::error::ModelError;

/// The LLM input positions of the visual tokens, one range per camera, ascending and
/// disjoint, and the position whose attention row ranks them (FastV's "last token": the
/// sequence's last position unless the adapter names another, e.g. the last valid one
/// before padding).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct VisualTokens {
    cameras: Vec<Range<usize>>,
    query: Option<usize>,
}

impl VisualTokens {
    /// Per-camera ranges of positions; refused unless ascending, disjoint and non-empty.
    pub fn new(cameras: Vec<Range<usize>>) -> Result<Self, ModelError> {
        let bad = cameras.iter().any(|r| r.is_empty())
            || cameras.windows(2).any(|w| w[0].end > w[1].start);
        if bad {
            return Err(ModelError::Input {
                what: "visual token positions".into(),
                expected: "non-empty, ascending, disjoint ranges (one per camera)".into(),
                found: format!("{cameras:?}"),
            });
        }
        Ok(Self {
            cameras,
            query: None,
        })
    }

    /// The tokens of a single camera.
    pub fn one_camera(positions: Range<usize>) -> Result<Self, ModelError> {
        Self::new(std::iter::once(positions).collect())
    }

    /// Ranks by the attention row of position `query` instead of the last position.
    pub fn with_query(mut self, query: usize) -> Self {
        self.query = Some(query);
        self
    }

    /// The position whose attention row ranks the visual tokens in a `seq`-token sequence.
    pub fn query(&self, seq: usize) -> usize {
        self.query.unwrap_or(seq.saturating_sub(1))
    }

    pub fn cameras(&self) -> &[Range<usize>] {
        &self.cameras
    }

    /// Visual tokens over all cameras.
    pub fn count(&self) -> usize {
        self.cameras.iter().map(ExactSizeIterator::len).sum()
    }

    pub fn contains(&self, position: usize) -> bool {
        self.cameras.iter().any(|r| r.contains(&position))
    }

    /// The visual tokens lie inside the sequence, and the query position is inside it and
    /// not visual (FastV reads its attention row).
    fn check_sequence(&self, seq: usize) -> Result<(), ModelError> {
        let query = self.query(seq);
        let inside = self.cameras.last().is_none_or(|r| r.end <= seq);
        if !inside || seq == 0 || query >= seq || self.contains(query) {
            return Err(ModelError::Input {
                what: "visual token positions".into(),
                expected: format!(
                    "inside a {seq}-token sequence, apart from the ranking query position"
                ),
                found: format!("{:?}, query {query}", self.cameras),
            });
        }
        Ok(())
    }
}

/// Which token reduction a step runs (`[tokens] method`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum TokenMethod {
    #[default]
    None,
    FastV(FastV),
}

impl TokenMethod {
    pub const fn name(&self) -> &'static str {
        match self {
            TokenMethod::None => "none",
            TokenMethod::FastV(_) => "fastv",
        }
    }
}

/// What a reduced pass kept: from layer [`KeptTokens::layer`] on, the LLM ran on
/// [`KeptTokens::positions`] only (original positions, ascending).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeptTokens {
    /// The input sequence length.
    pub seq: usize,
    /// The first layer that ran on the shorter sequence.
    pub layer: usize,
    /// Every kept position (visual and not), ascending.
    pub positions: Vec<usize>,
    /// The kept visual positions, ascending.
    pub visual: Vec<usize>,
    /// Each camera's visual positions.
    pub cameras: Vec<Range<usize>>,
}

impl KeptTokens {
    /// Visual tokens before the reduction, over all cameras.
    pub fn visual_count(&self) -> usize {
        self.cameras.iter().map(ExactSizeIterator::len).sum()
    }

    /// Kept visual tokens per camera.
    pub fn kept_per_camera(&self) -> Vec<usize> {
        self.cameras
            .iter()
            .map(|r| self.visual.iter().filter(|p| r.contains(p)).count())
            .collect()
    }

    /// The extra FLOPs of layer `l`: the probe layer's received-attention row over the
    /// `seq` keys, `2 · seq · head_dim` per present head.
    pub fn probe_flops(&self, l: usize, head_dim: usize, heads: usize) -> u64 {
        if l + 1 == self.layer {
            2 * (self.seq * head_dim * heads) as u64
        } else {
            0
        }
    }

    /// The row of original position `p` in the shortened sequence (`None`: dropped).
    pub fn row_of(&self, p: usize) -> Option<usize> {
        self.positions.binary_search(&p).ok()
    }

    /// Tokens that layer `l` runs on.
    pub fn seq_at(&self, l: usize) -> usize {
        if l < self.layer {
            self.seq
        } else {
            self.positions.len()
        }
    }
}

/// One step's token reduction, handed to the LLM pass: what to compute (the probe) and,
/// after the pass, what was kept.
#[derive(Debug, Clone, Default)]
pub struct TokenReduction {
    method: TokenMethod,
    visual: VisualTokens,
    kept: Option<KeptTokens>,
}

impl TokenReduction {
    /// No reduction: every layer runs on every token.
    pub fn none() -> Self {
        Self::default()
    }

    pub fn new(method: TokenMethod, visual: VisualTokens) -> Self {
        Self {
            method,
            visual,
            kept: None,
        }
    }

    pub fn method(&self) -> TokenMethod {
        self.method
    }

    pub fn is_active(&self) -> bool {
        self.method != TokenMethod::None
    }

    pub fn visual(&self) -> &VisualTokens {
        &self.visual
    }

    /// The layer whose attention the reduction reads and the query row it reads, for an
    /// LLM of `layers` layers over `seq` tokens: FastV `(K − 1, the query position)`. Refuses a layer
    /// outside the model, and visual positions outside the sequence.
    pub fn probe(&self, layers: usize, seq: usize) -> Result<Option<(usize, usize)>, ModelError> {
        match self.method {
            TokenMethod::None => Ok(None),
            TokenMethod::FastV(f) => {
                f.check_layer(layers)?;
                self.visual.check_sequence(seq)?;
                Ok(Some((f.layer - 1, self.visual.query(seq))))
            }
        }
    }

    /// Decides the kept tokens from the probe layer's received attention (`seq` values, one
    /// per key), records them and returns them; the LLM runs layers `K…` on them.
    pub fn select(&mut self, received: &[f32]) -> Result<&KeptTokens, ModelError> {
        let kept = match self.method {
            TokenMethod::None => {
                return Err(ModelError::Unsupported {
                    what: "token selection".into(),
                    detail: "the step runs no token reduction".into(),
                })
            }
            TokenMethod::FastV(f) => f.select(&self.visual, received)?,
        };
        Ok(self.kept.insert(kept))
    }

    /// What the pass kept (`None`: no reduction ran).
    pub fn kept(&self) -> Option<&KeptTokens> {
        self.kept.as_ref()
    }
}

#[cfg(test)]
mod tests;
