//! The VLA-Cache pass over a stack of decoder layers (Llama-2, π0.5's Gemma prefix): at
//! each of the plan's cuts the reused positions leave the residual stream; from the first
//! cut on every layer attends the whole sequence's keys and values, the recomputed rows'
//! fresh and the reused rows' as the last pass left them (`ecovla_core::tokens::vla_cache`).
//! Position ids stay the original ones; under a causal mask query `p` attends keys `j ≤ p`
//! of the whole sequence.
//!
//! The cache is only read when the plan names the pass that wrote it (its stamp) over a
//! sequence of the same length; otherwise the pass recomputes every token and refreshes it.

use std::ops::Range;

use ecovla_core::model::LlmPass;
use ecovla_core::tokens::{KeptTokens, ReusePlan, TokenReduction};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Mask, Rope};
use ecovla_kernels::{Device, Tensor};

use crate::attention::{AttentionContext, WholeSequence};
use crate::decoder::{DecoderLayer, LayerOutputs, LayerWorkspace};

/// Every layer's whole-sequence keys and values after the last reusing pass, and the
/// scratch of a pass.
#[derive(Debug, Default, Clone)]
pub struct ReuseState {
    /// `(k, v)` per layer (empty before the plan's first cut).
    kv: Vec<(Tensor, Tensor)>,
    stamp: Option<u64>,
    seq: usize,
    /// The text rows' attention maps of a pass, `layers · rows × seq`.
    maps: Tensor,
    /// The residual stream from the first cut on, and its other buffer between cuts.
    stream: Tensor,
    spare: Tensor,
}

/// The sequence a reusing pass runs over.
#[derive(Clone, Copy, Debug)]
pub struct ReuseSequence<'a> {
    /// The RoPE position of each row.
    pub positions: &'a [i64],
    pub head_dim: usize,
    pub rope_theta: f32,
    /// Causal (Llama as CogACT runs it) or bidirectional (OpenVLA-OFT, a prefix-LM prefix).
    pub causal: bool,
    /// Per-key validity over the whole sequence (padding).
    pub key_valid: Option<&'a [bool]>,
}

impl ReuseState {
    /// Runs `layers` over `x` (`seq × hidden`, not changed) with `plan`, recording what ran
    /// and the attention maps in `tokens`; `each_layer(l, k, v)` sees every layer's keys
    /// and values of the whole sequence. Returns the stream after the last layer: the rows
    /// of the last cut (row `i` is position `tokens.kept().positions[i]`). With `read`, the
    /// last layer computed only the span over those positions (none: the caller reads only
    /// the keys and values) and the text rows ([`KeptTokens::last_layer_span`]), except in
    /// a pass collecting energies; without, every row.
    ///
    /// [`KeptTokens::last_layer_span`]: ecovla_core::tokens::KeptTokens::last_layer_span
    #[allow(clippy::too_many_arguments)]
    pub fn run<'s>(
        &'s mut self,
        device: &Device,
        layers: &[DecoderLayer],
        ws: &mut LayerWorkspace,
        x: &Tensor,
        seq: ReuseSequence<'_>,
        mut pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
        plan: ReusePlan,
        read: Option<Range<usize>>,
        mut each_layer: impl FnMut(usize, &Tensor, &Tensor) -> Result<(), ModelError>,
    ) -> Result<&'s Tensor, ModelError> {
        let (s, d) = x.view().shape();
        let cache_serves =
            plan.reuse_from.is_some() && plan.reuse_from == self.stamp && self.seq == s;
        let plan = if cache_serves {
            plan
        } else {
            plan.without_reuse()
        };
        // Written layer by layer from here: no later pass may read a half-written cache.
        self.stamp = None;
        let t = plan.stat_rows.len();
        self.kv.resize_with(layers.len(), Default::default);
        self.maps.resize(device, &[layers.len() * t, s])?;
        self.stream.resize(device, &[s, d])?;
        ops::copy(device, x.view(), self.stream.view_mut())
            .map_err(ModelError::kernel("token_reuse.stream"))?;
        let err = || ModelError::kernel("token_reuse.rope");
        // Row `p` of the whole sequence's table is row `p`'s position; a cut's table is
        // rows of it.
        let whole_rope =
            Rope::new(device, seq.positions, seq.head_dim, seq.rope_theta).map_err(err())?;
        let rope_of = |rows: &[usize]| whole_rope.rows(device, rows).map_err(err());
        let mut rows: Vec<usize> = (0..s).collect();
        // The table of `rows`: `whole_rope` until the first cut.
        let mut cut_rope: Option<Rope> = None;
        let k_groups: Vec<u32> = (0..s as u32).collect();
        let mut q_groups = k_groups.clone();
        let mut next_cut = 0;
        for (l, layer) in layers.iter().enumerate() {
            if plan.cuts.get(next_cut).is_some_and(|c| c.0 == l) {
                let kept = plan.rows_after(next_cut, s);
                if kept.len() != rows.len() {
                    let picks: Vec<usize> = kept
                        .iter()
                        .map(|p| rows.binary_search(p).expect("the cuts only grow"))
                        .collect();
                    self.spare.resize(device, &[kept.len(), d])?;
                    ops::select_rows(device, self.stream.view(), &picks, self.spare.view_mut())
                        .map_err(ModelError::kernel("token_reuse"))?;
                    std::mem::swap(&mut self.stream, &mut self.spare);
                    cut_rope = Some(rope_of(&kept)?);
                    q_groups = kept.iter().map(|&p| p as u32).collect();
                    rows = kept;
                }
                next_cut += 1;
            }
            let whole = l >= plan.first_layer();
            let mask = match (seq.causal, whole) {
                (false, _) => Mask::Full,
                (true, false) => Mask::Causal { offset: 0 },
                // Query p attends keys j ≤ p of the whole sequence.
                (true, true) => Mask::Block {
                    q_groups: &q_groups,
                    k_groups: &k_groups,
                },
            };
            // The text rows are never reused: each is a row of the stream.
            let mut stat: Vec<usize> = plan
                .stat_rows
                .iter()
                .map(|p| rows.binary_search(p).expect("text rows are never reused"))
                .collect();
            let last = read
                .as_ref()
                .filter(|_| l + 1 == layers.len() && !pass.collects())
                .map(|read| last_layer_rows(&plan, read, &rows))
                .transpose()?;
            let last_rope = last
                .as_ref()
                .filter(|span| !span.is_empty())
                .map(|span| rope_of(&rows[span.clone()]))
                .transpose()?;
            let outputs = match (&last, &last_rope) {
                (Some(span), Some(rope)) => {
                    // The text rows' indices count from the span's first row.
                    stat.iter_mut().for_each(|r| *r -= span.start);
                    let rows = span.clone();
                    match read.as_ref().is_some_and(Range::is_empty) {
                        // Nothing but the keys, values and the text rows' maps is read.
                        true => LayerOutputs::AttentionMaps {
                            rows,
                            rope: Some(rope),
                        },
                        false => LayerOutputs::Rows {
                            rows,
                            rope: Some(rope),
                        },
                    }
                }
                (Some(_), None) => LayerOutputs::KeysValues,
                (None, _) => LayerOutputs::All,
            };
            let rope = cut_rope.as_ref().unwrap_or(&whole_rope);
            let mut ctx = AttentionContext::new(Some(rope), mask);
            ctx.key_valid = seq.key_valid;
            ctx.received_from = &stat;
            if whole {
                ctx.whole_sequence = Some(WholeSequence {
                    rows: &rows,
                    len: s,
                });
                let (k, v) = &mut self.kv[l];
                std::mem::swap(k, &mut ws.attention.whole_k);
                std::mem::swap(v, &mut ws.attention.whole_v);
            }
            let ran = layer.forward_reading(device, &mut self.stream, &ctx, &mut pass, ws, outputs);
            if whole {
                let (k, v) = &mut self.kv[l];
                std::mem::swap(k, &mut ws.attention.whole_k);
                std::mem::swap(v, &mut ws.attention.whole_v);
            }
            ran?;
            match whole {
                true => each_layer(l, &self.kv[l].0, &self.kv[l].1)?,
                false => each_layer(l, &ws.attention.k, &ws.attention.v)?,
            }
            let maps = self.maps.rows_mut(l * t..(l + 1) * t)?;
            ops::copy(device, ws.attention.received.view(), maps)
                .map_err(ModelError::kernel("token_reuse.maps"))?;
        }
        self.stamp = Some(plan.stamp);
        self.seq = s;
        let maps = self.maps.to_f32_vec()?;
        tokens.record_reuse(&plan, s, maps);
        Ok(&self.stream)
    }
}

/// The stream rows the last layer computes: the span over the positions `read` and the plan's
/// text rows, each of them a row of the stream (`rows`: the stream's positions); empty when
/// it computes only keys and values.
fn last_layer_rows(
    plan: &ReusePlan,
    read: &Range<usize>,
    rows: &[usize],
) -> Result<Range<usize>, ModelError> {
    let span = KeptTokens::span_of(&plan.stat_rows, read);
    if span.is_empty() {
        return Ok(0..0);
    }
    let first = rows.binary_search(&span.start);
    let last = rows.binary_search(&(span.end - 1));
    match (first, last) {
        (Ok(a), Ok(b)) if b + 1 - a == span.len() => Ok(a..b + 1),
        _ => Err(ModelError::Unsupported {
            what: "VLA-Cache".into(),
            detail: format!("it reused some of the positions {span:?} the model reads"),
        }),
    }
}
