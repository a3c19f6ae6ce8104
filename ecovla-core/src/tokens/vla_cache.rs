//! VLA-Cache's selection rules (Xu et al., NeurIPS 2025; `siyuhsu/vla-cache`,
//! `src/openvla-oft/experiments/robot/vla_cache_utils.py`, with the LLM side in the
//! authors' `transformers` fork), and the history one step leaves for the next.
//!
//! ```text
//! static     per camera, the patches whose pixels' cosine similarity to the previous
//!            frame is ≥ τ (0.996), the `static_top_k` (150) most similar
//! relevant   per camera, the `relevant_top_k` (100) visual tokens the text rows attended
//!            most at layer A (15) of the previous step (mean over text rows and heads)
//! reusable   static − relevant, most similar first (over all cameras)
//! entropy    H_l = mean over the text rows of −Σ_j p_j log p_j, p = the head-averaged
//!            attention row of layer l (previous step), renormalised
//! reuse      r_l = 1 − (H_l − min H)/(max H − min H); a rise is damped:
//!            r_l = r_{l−1} + γ·(r_l − r_{l−1}) when r_l > r_{l−1} (γ = 0.55)
//! at each    location l (2, 6, 9, 11): n_l = max(1, ⌊r_l · |reusable|⌋), never fewer than
//!            the location before; the first n_l reusable tokens leave the residual stream
//!            and their keys/values at every later layer are last step's
//! ```
//!
//! What is approximated (`docs/pruning.md#vla-cache`): the entropy averages the text rows'
//! attention, where the original averages every row of the map; the reusable list is
//! ranked most similar first, where the order the fork takes its first n_l from is not
//! published; the similarity is over the model-input frame (resized, before normalisation)
//! as in the original.

use std::ops::Range;
use std::sync::Arc;

use super::{ReusePlan, TokenReduction, VisualTokens};
use crate::error::ModelError;
use crate::observation::RgbImage;

/// `[tokens.vla-cache]`.
#[derive(Debug, Clone, PartialEq)]
pub struct VlaCache {
    /// τ: a patch is static when its cosine similarity to the last frame is ≥ τ.
    pub similarity: f64,
    /// Static patches kept per camera, most similar first.
    pub static_top_k: usize,
    /// Per camera, the most-attended visual tokens, never reused.
    pub relevant_top_k: usize,
    /// The layer whose text→vision attention ranks relevance (A).
    pub attention_layer: usize,
    /// Layers at which reusable tokens leave the stream, ascending.
    pub locations: Vec<usize>,
    /// γ: how much of a rise in the reuse proportion from one layer to the next is kept.
    pub growth: f64,
}

impl Default for VlaCache {
    /// The original's settings for OpenVLA-OFT (32 layers).
    fn default() -> Self {
        Self {
            similarity: 0.996,
            static_top_k: 150,
            relevant_top_k: 100,
            attention_layer: 15,
            locations: vec![2, 6, 9, 11],
            growth: 0.55,
        }
    }
}

impl VlaCache {
    /// That the locations and the attention layer name layers of an LLM of `layers` layers.
    pub fn check_layers(&self, layers: usize) -> Result<(), ModelError> {
        let ascending = self.locations.windows(2).all(|w| w[0] < w[1]);
        if self.locations.is_empty()
            || !ascending
            || self.locations.last().is_some_and(|&l| l >= layers)
        {
            return Err(ModelError::Input {
                what: "tokens.vla-cache.locations".into(),
                expected: format!(
                    "ascending layers below {layers} (the LLM's layers), at least one"
                ),
                found: format!("{:?}", self.locations),
            });
        }
        if self.attention_layer >= layers {
            return Err(ModelError::Input {
                what: "tokens.vla-cache.attention_layer".into(),
                expected: format!("a layer below {layers} (the LLM's layers)"),
                found: self.attention_layer.to_string(),
            });
        }
        Ok(())
    }

    /// This step's plan, from the last step's `history` (none at an episode's first step,
    /// or after a pass whose keys lack some of this pass's heads, [`PassKind::reads_cache_of`]:
    /// then nothing is reused). `stamp` names this pass.
    pub fn plan(
        &self,
        history: Option<&VlaCacheHistory>,
        visual: &VisualTokens,
        kind: PassKind,
        stamp: u64,
    ) -> Result<ReusePlan, ModelError> {
        let Some(text) = visual.text() else {
            return Err(ModelError::Unsupported {
                what: "VLA-Cache".into(),
                detail: "the backbone names no task-instruction positions".into(),
            });
        };
        let mut plan = ReusePlan::reusing_nothing(&self.locations, text.clone().collect(), stamp);
        let usable = history.filter(|h| {
            kind.reads_cache_of(h.pattern)
                && !visual.frames().is_empty()
                && h.frames.len() == visual.frames().len()
        });
        let Some(h) = usable else {
            return Ok(plan);
        };
        let reusable = self.reusable(&h.frames, visual.frames(), visual.cameras(), &h.relevance)?;
        let counts = self.counts(&layer_reuse(&h.entropies, self.growth), reusable.len());
        for ((_, reused), n) in plan.cuts.iter_mut().zip(counts) {
            *reused = reusable[..n].to_vec();
            reused.sort_unstable();
        }
        plan.reuse_from = Some(h.stamp);
        Ok(plan)
    }

    /// Per camera, the reusable visual positions; over all cameras, most similar first
    /// (ties: the earlier position). `relevance` holds one value per sequence position.
    pub fn reusable(
        &self,
        previous: &[PatchFrame],
        current: &[PatchFrame],
        cameras: &[Range<usize>],
        relevance: &[f32],
    ) -> Result<Vec<usize>, ModelError> {
        let mut scored: Vec<(f32, usize)> = Vec::new();
        for ((prev, cur), range) in previous.iter().zip(current).zip(cameras) {
            let sims = cur.similarity(prev)?;
            if sims.len() != range.len() {
                return Err(ModelError::Input {
                    what: "VLA-Cache patch grid".into(),
                    expected: format!("{} patches (the camera's visual tokens)", range.len()),
                    found: sims.len().to_string(),
                });
            }
            let mut stat: Vec<(f32, usize)> = sims
                .iter()
                .enumerate()
                .filter(|(_, &s)| f64::from(s) >= self.similarity)
                .map(|(i, &s)| (s, range.start + i))
                .collect();
            stat.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            stat.truncate(self.static_top_k);
            let relevant = top_positions(range.clone(), relevance, self.relevant_top_k);
            scored.extend(stat.into_iter().filter(|(_, p)| !relevant.contains(p)));
        }
        scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        Ok(scored.into_iter().map(|(_, p)| p).collect())
    }

    /// Tokens reused at each location: `n_l = max(1, ⌊r_l · reusable⌋)`, non-decreasing,
    /// at most `reusable` (0 when nothing is reusable). `reuse` holds r per layer.
    pub fn counts(&self, reuse: &[f64], reusable: usize) -> Vec<usize> {
        let mut prev = 0;
        self.locations
            .iter()
            .map(|&l| {
                let r = reuse.get(l).copied().unwrap_or(0.0).clamp(0.0, 1.0);
                let n = if reusable == 0 {
                    0
                } else {
                    ((r * reusable as f64).floor() as usize).clamp(1, reusable)
                };
                prev = prev.max(n);
                prev
            })
            .collect()
    }
}

/// The `top_k` positions of `range` with the largest `scores` (ties: the earlier position).
fn top_positions(range: Range<usize>, scores: &[f32], top_k: usize) -> Vec<usize> {
    let mut ranked: Vec<usize> = range.filter(|&p| p < scores.len()).collect();
    ranked.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    ranked.truncate(top_k);
    ranked
}

/// `r_l` from the layers' entropies: one minus the min-max normalised entropy, each rise
/// over the layer before damped by `growth`.
pub fn layer_reuse(entropies: &[f64], growth: f64) -> Vec<f64> {
    let (lo, hi) = entropies
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &h| {
            (lo.min(h), hi.max(h))
        });
    let mut reuse: Vec<f64> = entropies
        .iter()
        .map(|&h| 1.0 - (h - lo) / (hi - lo + 1e-10))
        .collect();
    for i in 1..reuse.len() {
        let delta = reuse[i] - reuse[i - 1];
        if delta > 0.0 {
            reuse[i] = reuse[i - 1] + delta * growth;
        }
    }
    reuse
}

/// The mean entropy of attention rows (`rows × keys`, each renormalised to sum 1).
pub fn mean_row_entropy(rows: &[f32], keys: usize) -> f64 {
    if keys == 0 || rows.is_empty() {
        return 0.0;
    }
    let n = rows.len() / keys;
    let total: f64 = rows
        .chunks_exact(keys)
        .map(|row| {
            let sum: f64 = row.iter().map(|&a| f64::from(a)).sum::<f64>() + 1e-10;
            -row.iter()
                .map(|&a| {
                    let p = f64::from(a) / sum;
                    p * (p + 1e-10).ln()
                })
                .sum::<f64>()
        })
        .sum();
    total / n.max(1) as f64
}

/// One camera's model-input frame (resized, before normalisation) and the side of the
/// square patch each of its visual tokens covers, row-major over the patch grid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatchFrame {
    pub image: Arc<RgbImage>,
    pub patch: usize,
}

impl PatchFrame {
    /// Patches of the grid.
    pub fn patches(&self) -> usize {
        match self.patch {
            0 => 0,
            p => (self.image.width / p) * (self.image.height / p),
        }
    }

    /// Per patch, the cosine similarity of its pixels (RGB values as floats) to the same
    /// patch of `other` (`dot / (‖a‖·‖b‖ + 1e-8)`).
    pub fn similarity(&self, other: &PatchFrame) -> Result<Vec<f32>, ModelError> {
        let (a, b) = (&*self.image, &*other.image);
        let fits = |img: &RgbImage| {
            self.patch > 0
                && img.width.is_multiple_of(self.patch)
                && img.height.is_multiple_of(self.patch)
                && img.data.len() == img.width * img.height * 3
        };
        if a.width != b.width || a.height != b.height || self.patch != other.patch || !fits(a) {
            return Err(ModelError::Input {
                what: "VLA-Cache frames".into(),
                expected: format!(
                    "two {}×{} RGB frames tiled by {}-pixel patches",
                    b.width, b.height, other.patch
                ),
                found: format!("{}×{} with {}-pixel patches", a.width, a.height, self.patch),
            });
        }
        let p = self.patch;
        let cols = a.width / p;
        let mut out = Vec::with_capacity(self.patches());
        for gy in 0..a.height / p {
            for gx in 0..cols {
                let (mut dot, mut na, mut nb) = (0f64, 0f64, 0f64);
                for y in gy * p..(gy + 1) * p {
                    let row = (y * a.width + gx * p) * 3..(y * a.width + (gx + 1) * p) * 3;
                    for (&x, &z) in a.data[row.clone()].iter().zip(&b.data[row]) {
                        let (x, z) = (f64::from(x), f64::from(z));
                        dot += x * z;
                        na += x * x;
                        nb += z * z;
                    }
                }
                out.push((dot / (na.sqrt() * nb.sqrt() + 1e-8)) as f32);
            }
        }
        Ok(out)
    }
}

/// What one VLA-Cache step leaves for the next: its frames, the relevance of every
/// position, each layer's entropy, and which cached pass its keys/values are.
#[derive(Debug, Clone, PartialEq)]
pub struct VlaCacheHistory {
    pub frames: Vec<PatchFrame>,
    pub relevance: Vec<f32>,
    pub entropies: Vec<f64>,
    /// The pass that wrote the LLM's keys/values, and what it ran (its channel pattern):
    /// a step reuses them only if it [reads a cache of that kind](PassKind::reads_cache_of).
    pub stamp: u64,
    pub pattern: PassKind,
}

impl VlaCacheHistory {
    /// What the VLA-Cache pass recorded in `tokens` leaves for the next step, for an LLM of
    /// `layers` layers; `None` if the pass recorded nothing (no VLA-Cache pass ran).
    pub fn after(
        v: &VlaCache,
        tokens: &TokenReduction,
        layers: usize,
        kind: PassKind,
    ) -> Result<Option<Self>, ModelError> {
        let (Some((plan, maps)), Some(kept)) = (tokens.reuse_record(), tokens.kept()) else {
            return Ok(None);
        };
        let (seq, rows) = (kept.seq, plan.stat_rows.len());
        let per_layer = rows * seq;
        if maps.len() != layers * per_layer || v.attention_layer >= layers {
            return Err(ModelError::Input {
                what: "VLA-Cache attention maps".into(),
                expected: format!("{layers} layers × {rows} rows × {seq} keys"),
                found: format!("{} values", maps.len()),
            });
        }
        let layer = |l: usize| &maps[l * per_layer..(l + 1) * per_layer];
        let entropies = (0..layers)
            .map(|l| mean_row_entropy(layer(l), seq))
            .collect();
        let mut relevance = vec![0f32; seq];
        for row in layer(v.attention_layer).chunks_exact(seq.max(1)) {
            for (r, &a) in relevance.iter_mut().zip(row) {
                *r += a / rows as f32;
            }
        }
        Ok(Some(Self {
            frames: tokens.visual().frames().to_vec(),
            relevance,
            entropies,
            stamp: plan.stamp,
            pattern: kind,
        }))
    }
}

/// Which channel pattern a pass ran: the keys/values of pruned heads do not exist, so a
/// cache is only read by a pass whose heads it holds ([`PassKind::reads_cache_of`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PassKind {
    Dense,
    Sparse { generation: u64 },
}

impl PassKind {
    /// Whether a pass of this kind may read the keys/values a pass of kind `writer` left:
    /// one with the same pattern, or a dense pass's, which hold every head (a sparse pass
    /// keeps its heads' columns of them; with GQA/MQA no k/v head is ever pruned). A dense
    /// pass after a sparse one lacks the pruned heads' keys, as does another pattern.
    pub fn reads_cache_of(self, writer: PassKind) -> bool {
        self == writer || writer == PassKind::Dense
    }
}
