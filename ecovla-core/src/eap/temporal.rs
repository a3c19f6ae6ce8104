//! Temporal-consistency pruning of one prunable block (`docs/pruning.md`).
//!
//! Per block `l` and input channel `k` of its final projection (MLP: the down_proj input,
//! C channels; attention: the o_proj input, H heads × head_dim channels):
//!
//! ```text
//! ε_k   = Σ_j X_int[j,k]²                       instantaneous feature (from the dense pass)
//! Ẽ_k   = α·E_k + (1−α)·ε_k                     fused feature            (α = inertia)
//! E_k  ← λ·E_k + (1−λ)·ε_k                      history, on all channels (λ = momentum)
//! S_k   = Ẽ_k · n_k,  n_k = sqrt(Σ_i W_final[i,k]⁴)     channel score (MLP)
//! S_h   = sqrt(Σ_{k∈h} (Ẽ_k·n_k)²)                       head score (attention)
//! ```
//!
//! `E` starts as the calibration mean ε (`E^(0)`) or, without calibration, as the ε of the
//! first dense step — so the first update then fuses ε with itself (`Ẽ = ε`, `E = ε`).
//! Every buffer is allocated at construction; [`BlockPruner::update`] allocates nothing.

use super::selection::{kept_channels, kept_heads, select_top};

/// The group structure of a block's final-projection input channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroupStructure {
    /// MLP: `channels` groups of one channel each.
    Channels { channels: usize },
    /// Attention: `heads` query heads of `head_dim` channels each (the o_proj input).
    Heads { heads: usize, head_dim: usize },
}

impl GroupStructure {
    /// Input channels of the final projection.
    pub fn channels(&self) -> usize {
        match *self {
            GroupStructure::Channels { channels } => channels,
            GroupStructure::Heads { heads, head_dim } => heads * head_dim,
        }
    }

    /// Prunable groups: channels or heads.
    pub fn groups(&self) -> usize {
        match *self {
            GroupStructure::Channels { channels } => channels,
            GroupStructure::Heads { heads, .. } => heads,
        }
    }

    /// How many groups survive ratio `r` (see `selection`).
    pub fn kept_groups(&self, ratio: f64, channel_multiple: usize) -> usize {
        match *self {
            GroupStructure::Channels { channels } => {
                kept_channels(ratio, channels, channel_multiple)
            }
            GroupStructure::Heads { heads, .. } => kept_heads(ratio, heads),
        }
    }
}

/// A per-channel vector does not match the block's channel count.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} has {found} channels, the block has {expected}")]
pub struct ChannelCountMismatch {
    pub what: &'static str,
    pub expected: usize,
    pub found: usize,
}

/// The fusion parameters (`docs/pruning.md`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemporalParams {
    /// α
    pub inertia: f32,
    /// λ
    pub momentum: f32,
}

/// The pruning state of one block: its history, its weight norms, and the buffers of the
/// last update (kept for `--dump-pruning`).
#[derive(Debug, Clone)]
pub struct BlockPruner {
    structure: GroupStructure,
    weight_norm: Vec<f32>,
    history: Vec<f32>,
    has_history: bool,
    history_prev: Vec<f32>,
    fused: Vec<f32>,
    channel_score: Vec<f32>,
    score: Vec<f32>,
    order: Vec<u32>,
    kept: Vec<u32>,
}

impl BlockPruner {
    /// `weight_norm` has one entry per final-projection input channel; `calibration`, when
    /// given, is `E^(0)` of the same length.
    pub fn new(
        structure: GroupStructure,
        weight_norm: Vec<f32>,
        calibration: Option<Vec<f32>>,
    ) -> Result<Self, ChannelCountMismatch> {
        let c = structure.channels();
        let g = structure.groups();
        let check = |what: &'static str, found: usize| {
            if found == c {
                Ok(())
            } else {
                Err(ChannelCountMismatch {
                    what,
                    expected: c,
                    found,
                })
            }
        };
        check("weight norm", weight_norm.len())?;
        let (history, has_history) = match calibration {
            Some(e0) => {
                check("calibration energy", e0.len())?;
                (e0, true)
            }
            None => (vec![0.0; c], false),
        };
        Ok(Self {
            structure,
            weight_norm,
            history,
            has_history,
            history_prev: vec![0.0; c],
            fused: vec![0.0; c],
            channel_score: vec![0.0; c],
            score: vec![0.0; g],
            order: Vec::with_capacity(g),
            kept: Vec::with_capacity(g),
        })
    }

    pub fn structure(&self) -> GroupStructure {
        self.structure
    }

    /// One sparsity update from this step's energies `ε`: fuse, update the history, score,
    /// and keep the `keep` best groups. Returns the kept group indices, ascending.
    pub fn update(&mut self, energy: &[f32], params: TemporalParams, keep: usize) -> &[u32] {
        assert_eq!(energy.len(), self.history.len(), "one energy per channel");
        if !self.has_history {
            self.history.copy_from_slice(energy);
            self.has_history = true;
        }
        let (a, l) = (params.inertia, params.momentum);
        for (k, &eps) in energy.iter().enumerate() {
            let e = self.history[k];
            self.history_prev[k] = e;
            self.fused[k] = a * e + (1.0 - a) * eps;
            self.history[k] = l * e + (1.0 - l) * eps;
            self.channel_score[k] = self.fused[k] * self.weight_norm[k];
        }
        match self.structure {
            GroupStructure::Channels { .. } => self.score.copy_from_slice(&self.channel_score),
            GroupStructure::Heads { head_dim, .. } => {
                for (s, head) in self
                    .score
                    .iter_mut()
                    .zip(self.channel_score.chunks_exact(head_dim))
                {
                    *s = head.iter().map(|x| x * x).sum::<f32>().sqrt();
                }
            }
        }
        select_top(&self.score, keep, &mut self.order, &mut self.kept);
        &self.kept
    }

    /// `n_k`, per channel.
    pub fn weight_norm(&self) -> &[f32] {
        &self.weight_norm
    }
    /// `E` after the last update.
    pub fn history(&self) -> &[f32] {
        &self.history
    }
    /// `E` before the last update.
    pub fn history_prev(&self) -> &[f32] {
        &self.history_prev
    }
    /// `Ẽ` of the last update.
    pub fn fused(&self) -> &[f32] {
        &self.fused
    }
    /// Per-group scores of the last update.
    pub fn score(&self) -> &[f32] {
        &self.score
    }
    /// Kept groups of the last update, ascending.
    pub fn kept(&self) -> &[u32] {
        &self.kept
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eap::block::FinalWeightStats;

    const P: TemporalParams = TemporalParams {
        inertia: 0.7,
        momentum: 0.9,
    };

    #[test]
    fn mlp_update_matches_hand_computation() {
        let n = vec![1.0, 2.0, 0.5, 1.0];
        let e0 = vec![4.0, 1.0, 2.0, 0.0];
        let mut b =
            BlockPruner::new(GroupStructure::Channels { channels: 4 }, n, Some(e0)).unwrap();
        let eps = [1.0, 1.0, 10.0, 3.0];
        let kept = b.update(&eps, P, 2).to_vec();
        // Ẽ = 0.7·E + 0.3·ε = [3.1, 1.0, 4.4, 0.9]
        let want_fused = [3.1, 1.0, 4.4, 0.9];
        // E ← 0.9·E + 0.1·ε = [3.7, 1.0, 2.8, 0.3]
        let want_hist = [3.7, 1.0, 2.8, 0.3];
        // S = Ẽ·n = [3.1, 2.0, 2.2, 0.9] → keep {0, 2}
        let want_score = [3.1, 2.0, 2.2, 0.9];
        for k in 0..4 {
            assert!((b.fused()[k] - want_fused[k]).abs() < 1e-6);
            assert!((b.history()[k] - want_hist[k]).abs() < 1e-6);
            assert!((b.score()[k] - want_score[k]).abs() < 1e-6);
        }
        assert_eq!(b.history_prev(), &[4.0, 1.0, 2.0, 0.0]);
        assert_eq!(kept, [0, 2]);
    }

    #[test]
    fn without_calibration_the_first_update_fuses_epsilon_with_itself() {
        let mut b =
            BlockPruner::new(GroupStructure::Channels { channels: 3 }, vec![1.0; 3], None).unwrap();
        b.update(&[2.0, 5.0, 1.0], P, 2);
        assert_eq!(b.fused(), &[2.0, 5.0, 1.0]);
        assert_eq!(b.history(), &[2.0, 5.0, 1.0]);
        assert_eq!(b.kept(), &[0, 1]);
        // The second update uses that history.
        b.update(&[0.0, 0.0, 11.0], P, 1);
        let f = b.fused();
        assert!((f[0] - 1.4).abs() < 1e-6 && (f[1] - 3.5).abs() < 1e-6);
        assert!((f[2] - 4.0).abs() < 1e-6);
        assert_eq!(b.kept(), &[2]);
    }

    #[test]
    fn mismatched_lengths_are_errors() {
        let s = GroupStructure::Heads {
            heads: 2,
            head_dim: 4,
        };
        let err = BlockPruner::new(s, vec![1.0; 7], None).unwrap_err();
        assert_eq!(
            err.to_string(),
            "weight norm has 7 channels, the block has 8"
        );
        let err = BlockPruner::new(s, vec![1.0; 8], Some(vec![0.0; 2])).unwrap_err();
        assert_eq!(
            err.to_string(),
            "calibration energy has 2 channels, the block has 8"
        );
    }

    #[test]
    fn head_score_is_the_frobenius_norm_of_squared_weights_times_fused() {
        // 2 heads × head_dim 2, o_proj weight W (3 × 4), brute force from the full matrix:
        // S_h = ‖ W[:, h]² · Ẽ_h ‖_F.
        let w = [
            0.5, -1.0, 2.0, 0.1, //
            1.5, 0.2, -0.3, 1.0, //
            -0.7, 0.9, 0.4, -2.0,
        ];
        let norms = FinalWeightStats::from_out_in(&w, 3, 4).l4_squared;
        let mut b = BlockPruner::new(
            GroupStructure::Heads {
                heads: 2,
                head_dim: 2,
            },
            norms,
            None,
        )
        .unwrap();
        let eps = [0.3, 2.0, 1.1, 0.4];
        b.update(&eps, P, 1);
        for h in 0..2 {
            let mut f = 0.0f64;
            for i in 0..3 {
                for k in 2 * h..2 * h + 2 {
                    let v = (w[i * 4 + k] as f64).powi(2) * eps[k] as f64;
                    f += v * v;
                }
            }
            assert!((b.score()[h] as f64 - f.sqrt()).abs() < 1e-5, "head {h}");
        }
    }
}
