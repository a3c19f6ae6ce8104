//! What one sparsity update computed, block by block — the content of `--dump-pruning`.

use crate::eap::{GroupStructure, TemporalConsistencyPruner};

/// One block's intermediate quantities of one update.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BlockRecord {
    /// Whether the block was pruned at all (skip layers are not).
    pub pruned: bool,
    pub energy: Vec<f32>,
    pub history_prev: Vec<f32>,
    pub fused: Vec<f32>,
    pub score: Vec<f32>,
    pub kept: Vec<u32>,
}

/// Every block's [`BlockRecord`] of one update; buffers sized once, refilled in place.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateRecord {
    pub blocks: Vec<BlockRecord>,
}

impl UpdateRecord {
    pub fn new(structures: &[GroupStructure]) -> Self {
        Self {
            blocks: structures
                .iter()
                .map(|s| BlockRecord {
                    pruned: false,
                    energy: Vec::with_capacity(s.channels()),
                    history_prev: Vec::with_capacity(s.channels()),
                    fused: Vec::with_capacity(s.channels()),
                    score: Vec::with_capacity(s.groups()),
                    kept: Vec::with_capacity(s.groups()),
                })
                .collect(),
        }
    }

    /// Copies the state the pruner left after its last update, and the energies it used.
    pub fn fill(&mut self, pruner: &TemporalConsistencyPruner, energies: &crate::eap::EnergySet) {
        for (b, rec) in self.blocks.iter_mut().enumerate() {
            let fill = |dst: &mut Vec<f32>, src: &[f32]| {
                dst.clear();
                dst.extend_from_slice(src);
            };
            fill(&mut rec.energy, energies.block(b));
            match pruner.block_state(b) {
                Some(state) => {
                    rec.pruned = true;
                    fill(&mut rec.history_prev, state.history_prev());
                    fill(&mut rec.fused, state.fused());
                    fill(&mut rec.score, state.score());
                    rec.kept.clear();
                    rec.kept.extend_from_slice(state.kept());
                }
                None => {
                    rec.pruned = false;
                    rec.history_prev.clear();
                    rec.fused.clear();
                    rec.score.clear();
                    rec.kept.clear();
                }
            }
        }
    }
}
