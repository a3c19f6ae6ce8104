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
//!
//! VLA-Cache ([`VlaCache`], its rules in [`vla_cache`]) does not drop tokens: the static,
//! task-irrelevant ones leave the residual stream at a few layers and their keys and values
//! from then on are the previous step's. The LLM keeps every layer's keys and values of the
//! whole sequence for that, so its attention keys stay the whole sequence.

mod fastv;
pub mod vla_cache;

pub use fastv::FastV;
pub use vla_cache::{PassKind, PatchFrame, VlaCache, VlaCacheHistory};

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
    /// The task instruction's positions (VLA-Cache reads their attention).
    text: Option<Range<usize>>,
    /// Each camera's model-input frame and patch size (VLA-Cache compares them).
    frames: Vec<PatchFrame>,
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
            text: None,
            frames: Vec::new(),
        })
    }

    /// Names the task instruction's positions (the rows whose attention VLA-Cache reads).
    pub fn with_text(mut self, text: Range<usize>) -> Self {
        self.text = Some(text);
        self
    }

    /// Attaches each camera's model-input frame; refused unless one per camera, each with
    /// as many patches as the camera has visual tokens.
    pub fn with_frames(mut self, frames: Vec<PatchFrame>) -> Result<Self, ModelError> {
        let patches: Vec<usize> = frames.iter().map(PatchFrame::patches).collect();
        let tokens: Vec<usize> = self.cameras.iter().map(ExactSizeIterator::len).collect();
        if patches != tokens {
            return Err(ModelError::Input {
                what: "camera frames of the visual tokens".into(),
                expected: format!("one frame per camera with {tokens:?} patches"),
                found: format!("{patches:?}"),
            });
        }
        self.frames = frames;
        Ok(self)
    }

    pub fn text(&self) -> Option<&Range<usize>> {
        self.text.as_ref()
    }

    pub fn frames(&self) -> &[PatchFrame] {
        &self.frames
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
#[derive(Debug, Clone, PartialEq, Default)]
pub enum TokenMethod {
    #[default]
    None,
    FastV(FastV),
    VlaCache(VlaCache),
}

impl TokenMethod {
    pub const fn name(&self) -> &'static str {
        match self {
            TokenMethod::None => "none",
            TokenMethod::FastV(_) => "fastv",
            TokenMethod::VlaCache(_) => "vla-cache",
        }
    }
}

/// Which keys the shortened layers attend.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyRows {
    /// The rows they run on (FastV: the dropped tokens are gone).
    Kept,
    /// Every position of the sequence (VLA-Cache: the reused tokens' keys are cached).
    Whole,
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
    /// Before [`KeptTokens::layer`], further cuts `(first layer, rows)` ascending, where
    /// a reduction shortens the stream in stages (VLA-Cache); empty for one cut.
    pub earlier: Vec<(usize, usize)>,
    pub keys: KeyRows,
    /// Attention rows the reduction reads besides the layers' own work: FastV one row at
    /// layer K − 1, VLA-Cache the text rows at every layer.
    pub probe: Probe,
    /// The positions of [`Probe::EveryLayer`]'s rows (VLA-Cache's text rows), ascending;
    /// empty for FastV.
    pub stat_rows: Vec<usize>,
}

/// The attention rows a reduction computes as its statistic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Probe {
    /// One row at the layer before [`KeptTokens::layer`].
    BeforeCut,
    /// `rows` rows at every layer.
    EveryLayer { rows: usize },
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

    /// The positions the last layer computes when its caller reads positions `read`
    /// (possibly none): those and the rows whose attention the reduction records at every
    /// layer, as the one span that covers them.
    pub fn last_layer_span(&self, read: &Range<usize>) -> Range<usize> {
        Self::span_of(&self.stat_rows, read)
    }

    /// The span over the positions `read` and `stat_rows` (ascending).
    pub fn span_of(stat_rows: &[usize], read: &Range<usize>) -> Range<usize> {
        let stat = stat_rows.first().zip(stat_rows.last());
        match (stat, read.is_empty()) {
            (None, _) => read.clone(),
            (Some((&a, &b)), true) => a..b + 1,
            (Some((&a, &b)), false) => a.min(read.start)..(b + 1).max(read.end),
        }
    }

    /// The extra FLOPs of layer `l`: the probe rows' attention over the layer's keys,
    /// `2 · keys · head_dim` per row and present head.
    pub fn probe_flops(&self, l: usize, head_dim: usize, heads: usize) -> u64 {
        let rows = match self.probe {
            Probe::BeforeCut if l + 1 == self.layer => 1,
            Probe::BeforeCut => 0,
            Probe::EveryLayer { rows } => rows,
        };
        2 * (rows * self.keys_at(l) * head_dim * heads) as u64
    }

    /// Keys that layer `l` attends.
    pub fn keys_at(&self, l: usize) -> usize {
        match self.keys {
            KeyRows::Kept => self.seq_at(l),
            KeyRows::Whole => self.seq,
        }
    }

    /// The row of original position `p` in the shortened sequence (`None`: dropped).
    pub fn row_of(&self, p: usize) -> Option<usize> {
        self.positions.binary_search(&p).ok()
    }

    /// Tokens that layer `l` runs on.
    pub fn seq_at(&self, l: usize) -> usize {
        if l >= self.layer {
            return self.positions.len();
        }
        self.earlier
            .iter()
            .rev()
            .find(|(first, _)| *first <= l)
            .map_or(self.seq, |&(_, rows)| rows)
    }
}

/// One step's token reduction, handed to the LLM pass: what to compute (the probe, the
/// reuse plan) and, after the pass, what was kept (and VLA-Cache's attention maps).
#[derive(Debug, Clone, Default)]
pub struct TokenReduction {
    method: TokenMethod,
    visual: VisualTokens,
    plan: Option<ReusePlan>,
    kept: Option<KeptTokens>,
    maps: Vec<f32>,
}

/// A VLA-Cache pass: from each cut's layer on, the cut's positions are not recomputed (the
/// sets grow); the text rows' attention is recorded at every layer; the LLM's cached keys
/// and values are read only if the pass `reuse_from` wrote them, and `stamp` names this one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReusePlan {
    /// `(layer, reused positions ascending)` per location, the layers ascending.
    pub cuts: Vec<(usize, Vec<usize>)>,
    /// Positions whose attention rows are recorded (the task instruction).
    pub stat_rows: Vec<usize>,
    pub stamp: u64,
    pub reuse_from: Option<u64>,
}

impl ReusePlan {
    /// Cuts at `locations` that reuse nothing (the pass refreshes the cache).
    pub fn reusing_nothing(locations: &[usize], stat_rows: Vec<usize>, stamp: u64) -> Self {
        Self {
            cuts: locations.iter().map(|&l| (l, Vec::new())).collect(),
            stat_rows,
            stamp,
            reuse_from: None,
        }
    }
    /// The first layer whose keys and values the LLM keeps for the whole sequence.
    pub fn first_layer(&self) -> usize {
        self.cuts.first().map_or(0, |c| c.0)
    }

    /// The positions each layer from cut `i` on runs on (`seq` positions minus the cut's).
    pub fn rows_after(&self, i: usize, seq: usize) -> Vec<usize> {
        let reused = &self.cuts[i].1;
        (0..seq)
            .filter(|p| reused.binary_search(p).is_err())
            .collect()
    }

    /// The same plan reusing nothing (the cache cannot serve it).
    pub fn without_reuse(&self) -> Self {
        Self {
            cuts: self.cuts.iter().map(|(l, _)| (*l, Vec::new())).collect(),
            stat_rows: self.stat_rows.clone(),
            stamp: self.stamp,
            reuse_from: None,
        }
    }
}

impl TokenReduction {
    /// No reduction: every layer runs on every token.
    pub fn none() -> Self {
        Self::default()
    }

    /// `method` over `visual`; VLA-Cache starts with a plan that reuses nothing (stamp 0,
    /// which no engine step uses), until [`TokenReduction::with_plan`].
    pub fn new(method: TokenMethod, visual: VisualTokens) -> Self {
        let plan = match &method {
            TokenMethod::VlaCache(v) => Some(ReusePlan::reusing_nothing(
                &v.locations,
                visual
                    .text()
                    .cloned()
                    .map_or_else(Vec::new, Iterator::collect),
                0,
            )),
            _ => None,
        };
        Self {
            method,
            visual,
            plan,
            kept: None,
            maps: Vec::new(),
        }
    }

    /// Replaces the reuse plan (VLA-Cache).
    pub fn with_plan(mut self, plan: ReusePlan) -> Self {
        self.plan = Some(plan);
        self
    }

    pub fn method(&self) -> &TokenMethod {
        &self.method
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
        match &self.method {
            TokenMethod::None | TokenMethod::VlaCache(_) => Ok(None),
            TokenMethod::FastV(f) => {
                f.check_layer(layers)?;
                self.visual.check_sequence(seq)?;
                Ok(Some((f.layer - 1, self.visual.query(seq))))
            }
        }
    }

    /// VLA-Cache's plan for an LLM of `layers` layers over `seq` tokens; refuses locations
    /// outside the model, positions outside the sequence, and a pass without text rows.
    pub fn reuse_plan(&self, layers: usize, seq: usize) -> Result<Option<&ReusePlan>, ModelError> {
        let (TokenMethod::VlaCache(v), Some(plan)) = (&self.method, &self.plan) else {
            return Ok(None);
        };
        v.check_layers(layers)?;
        self.visual.check_sequence(seq)?;
        let outside = plan.stat_rows.iter().any(|&p| p >= seq)
            || plan
                .cuts
                .iter()
                .flat_map(|c| &c.1)
                .any(|&p| !self.visual.contains(p));
        if plan.stat_rows.is_empty() || outside {
            return Err(ModelError::Input {
                what: "VLA-Cache plan".into(),
                expected: format!(
                    "text rows inside the {seq}-token sequence, reused positions among the visual tokens"
                ),
                found: format!("text rows {:?}", self.visual.text()),
            });
        }
        Ok(Some(plan))
    }

    /// Decides the kept tokens from the probe layer's received attention (`seq` values, one
    /// per key), records them and returns them; the LLM runs layers `K…` on them.
    pub fn select(&mut self, received: &[f32]) -> Result<&KeptTokens, ModelError> {
        let kept = match &self.method {
            TokenMethod::FastV(f) => f.select(&self.visual, received)?,
            TokenMethod::None | TokenMethod::VlaCache(_) => {
                return Err(ModelError::Unsupported {
                    what: "token selection".into(),
                    detail: format!("the step runs {} (no ranking probe)", self.method.name()),
                })
            }
        };
        Ok(self.kept.insert(kept))
    }

    /// Records what a VLA-Cache pass ran (`plan`, the one it could serve) and the text
    /// rows' head-averaged attention of every layer (`layers × rows × seq`).
    pub fn record_reuse(&mut self, plan: &ReusePlan, seq: usize, maps: Vec<f32>) {
        let last = plan.cuts.len() - 1;
        let rows: Vec<usize> = plan.rows_after(last, seq);
        let visual = rows
            .iter()
            .copied()
            .filter(|&p| self.visual.contains(p))
            .collect();
        let earlier = (0..last)
            .map(|i| (plan.cuts[i].0, seq - plan.cuts[i].1.len()))
            .collect();
        self.kept = Some(KeptTokens {
            seq,
            layer: plan.cuts[last].0,
            positions: rows,
            visual,
            cameras: self.visual.cameras().to_vec(),
            earlier,
            keys: KeyRows::Whole,
            probe: Probe::EveryLayer {
                rows: plan.stat_rows.len(),
            },
            stat_rows: plan.stat_rows.clone(),
        });
        self.plan = Some(plan.clone());
        self.maps = maps;
    }

    /// What the pass kept (`None`: no reduction ran).
    pub fn kept(&self) -> Option<&KeptTokens> {
        self.kept.as_ref()
    }

    /// After a VLA-Cache pass: the plan it ran and its attention maps (`layers × rows × seq`).
    pub fn reuse_record(&self) -> Option<(&ReusePlan, &[f32])> {
        match (&self.method, &self.plan, &self.kept) {
            (TokenMethod::VlaCache(_), Some(p), Some(_)) => Some((p, &self.maps)),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests;
