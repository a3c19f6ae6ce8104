//! The pattern computers behind `[pruning] method`: temporal-consistency pruning (EAP) over
//! all blocks, and the static Wanda-sp baseline. Both write a [`PruningPattern`] in place.

use super::block::BlockDescriptor;
use super::pattern::{EnergySet, PruningPattern};
use super::selection::select_top;
use super::temporal::{BlockPruner, ChannelCountMismatch, GroupStructure, TemporalParams};

/// The amount and the exclusions shared by every method.
#[derive(Debug, Clone, PartialEq)]
pub struct PruningAmount {
    /// r ∈ [0, 1)
    pub ratio: f64,
    /// Layers never pruned.
    pub skip_layers: Vec<usize>,
    /// MLP kept counts are rounded up to a multiple of this.
    pub channel_multiple: usize,
}

impl PruningAmount {
    fn prunes(&self, block: &BlockDescriptor) -> bool {
        self.ratio > 0.0 && !self.skip_layers.contains(&block.layer)
    }

    fn keep(&self, block: &BlockDescriptor) -> usize {
        block
            .structure
            .kept_groups(self.ratio, self.channel_multiple)
    }
}

/// EAP's temporal-consistency pruning over every block of a backbone: the per-block
/// histories, and the rule that turns a dense pass's energies into the next pattern.
#[derive(Debug, Clone)]
pub struct TemporalConsistencyPruner {
    blocks: Vec<BlockDescriptor>,
    /// `None` for blocks that are never pruned (skip layers, r = 0).
    pruners: Vec<Option<BlockPruner>>,
    keep: Vec<usize>,
    params: TemporalParams,
    updates: u64,
}

impl TemporalConsistencyPruner {
    /// `calibration`, when given, holds `E^(0)` for every block (an [`EnergySet`] in block
    /// order).
    pub fn new(
        blocks: Vec<BlockDescriptor>,
        amount: &PruningAmount,
        params: TemporalParams,
        calibration: Option<&EnergySet>,
    ) -> Result<Self, ChannelCountMismatch> {
        let mut pruners = Vec::with_capacity(blocks.len());
        let mut keep = Vec::with_capacity(blocks.len());
        for (b, block) in blocks.iter().enumerate() {
            keep.push(amount.keep(block));
            pruners.push(if amount.prunes(block) {
                let e0 = calibration.map(|c| c.block(b).to_vec());
                Some(BlockPruner::new(
                    block.structure,
                    block.weight_stats.l4_squared.clone(),
                    e0,
                )?)
            } else {
                None
            });
        }
        Ok(Self {
            blocks,
            pruners,
            keep,
            params,
            updates: 0,
        })
    }

    pub fn blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    /// The group structures, in block order (to size patterns and energy sets).
    pub fn structures(&self) -> Vec<GroupStructure> {
        self.blocks.iter().map(|b| b.structure).collect()
    }

    /// One sparsity update τ: fuses every pruned block's energies with its history, scores,
    /// selects, and writes the result into `pattern` (generation = τ). Allocates nothing.
    pub fn update(&mut self, energies: &EnergySet, pattern: &mut PruningPattern) {
        self.updates += 1;
        for (b, pruner) in self.pruners.iter_mut().enumerate() {
            match pruner {
                Some(p) => {
                    let kept = p.update(energies.block(b), self.params, self.keep[b]);
                    pattern.set_kept(b, kept);
                }
                None => pattern.set_dense(b),
            }
        }
        pattern.set_generation(self.updates);
    }

    /// The state of block `b` after the last update (`None`: never pruned).
    pub fn block_state(&self, b: usize) -> Option<&BlockPruner> {
        self.pruners[b].as_ref()
    }

    /// Sparsity updates so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }
}

/// Wanda-sp (structured Wanda, `docs/pruning.md`): per input channel of the final
/// projection `S_k = mean_i |W[i,k]| · sqrt(E_k)` with `E` the calibration energies; heads
/// sum their channels' scores. One fixed pattern, no history, no trigger.
pub fn wanda_sp_pattern(
    blocks: &[BlockDescriptor],
    amount: &PruningAmount,
    calibration: &EnergySet,
) -> PruningPattern {
    let structures: Vec<_> = blocks.iter().map(|b| b.structure).collect();
    let mut pattern = PruningPattern::dense(&structures);
    let (mut order, mut kept) = (Vec::new(), Vec::new());
    for (b, block) in blocks.iter().enumerate() {
        if !amount.prunes(block) {
            continue;
        }
        let channel: Vec<f32> = block
            .weight_stats
            .mean_abs
            .iter()
            .zip(calibration.block(b))
            .map(|(w, e)| w * e.max(0.0).sqrt())
            .collect();
        let scores: Vec<f32> = match block.structure {
            GroupStructure::Channels { .. } => channel,
            GroupStructure::Heads { head_dim, .. } => channel
                .chunks_exact(head_dim)
                .map(|h| h.iter().sum())
                .collect(),
        };
        select_top(&scores, amount.keep(block), &mut order, &mut kept);
        pattern.set_kept(b, &kept);
    }
    pattern.set_generation(1);
    pattern
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eap::block::{BlockKind, FinalWeightStats};

    fn block(layer: usize, kind: BlockKind, structure: GroupStructure) -> BlockDescriptor {
        let c = structure.channels();
        BlockDescriptor {
            layer,
            kind,
            structure,
            weight_stats: FinalWeightStats {
                l4_squared: (0..c).map(|k| 1.0 + k as f32 * 0.1).collect(),
                mean_abs: (0..c).map(|k| 1.0 + (c - k) as f32 * 0.1).collect(),
            },
        }
    }

    fn two_layers() -> Vec<BlockDescriptor> {
        let attn = GroupStructure::Heads {
            heads: 4,
            head_dim: 2,
        };
        let mlp = GroupStructure::Channels { channels: 8 };
        vec![
            block(0, BlockKind::Attention, attn),
            block(0, BlockKind::Mlp, mlp),
            block(1, BlockKind::Attention, attn),
            block(1, BlockKind::Mlp, mlp),
        ]
    }

    const PARAMS: TemporalParams = TemporalParams {
        inertia: 0.7,
        momentum: 0.99,
    };

    #[test]
    fn skip_layers_stay_dense_and_others_keep_the_configured_count() {
        let blocks = two_layers();
        let amount = PruningAmount {
            ratio: 0.25,
            skip_layers: vec![1],
            channel_multiple: 1,
        };
        let mut tcp = TemporalConsistencyPruner::new(blocks, &amount, PARAMS, None).unwrap();
        let mut energies = EnergySet::new(&tcp.structures());
        for b in 0..4 {
            for (k, e) in energies.block_mut(b).iter_mut().enumerate() {
                *e = ((k * 7 + b) % 5) as f32;
            }
        }
        let mut pattern = PruningPattern::dense(&tcp.structures());
        tcp.update(&energies, &mut pattern);
        assert_eq!(pattern.generation(), 1);
        assert_eq!(pattern.kept(0).unwrap().len(), 3); // 4 heads − ⌊1⌋
        assert_eq!(pattern.kept(1).unwrap().len(), 6); // 8 channels − ⌊2⌋
        assert_eq!(pattern.kept(2), None);
        assert_eq!(pattern.kept(3), None);
        assert!(tcp.block_state(2).is_none());
    }

    #[test]
    fn zero_ratio_prunes_nothing() {
        let amount = PruningAmount {
            ratio: 0.0,
            skip_layers: vec![],
            channel_multiple: 1,
        };
        let mut tcp = TemporalConsistencyPruner::new(two_layers(), &amount, PARAMS, None).unwrap();
        let energies = EnergySet::new(&tcp.structures());
        let mut pattern = PruningPattern::dense(&tcp.structures());
        tcp.update(&energies, &mut pattern);
        assert!(!pattern.is_sparse());
    }

    #[test]
    fn wanda_sp_scores_hand_computed() {
        // One MLP block, 4 channels: mean|W| = [1, 2, 0.5, 1], E = [4, 1, 16, 0]
        // S = [2, 2, 2, 0] → keep 2: ties broken by lower index → {0, 1}.
        // One attention block, 2 heads × 2: mean|W| = [1,1,1,1], E = [1, 4, 9, 0]
        // S_ch = [1, 2, 3, 0] → heads [3, 3] → keep 1 → head 0.
        let blocks = vec![
            BlockDescriptor {
                layer: 0,
                kind: BlockKind::Mlp,
                structure: GroupStructure::Channels { channels: 4 },
                weight_stats: FinalWeightStats {
                    l4_squared: vec![1.0; 4],
                    mean_abs: vec![1.0, 2.0, 0.5, 1.0],
                },
            },
            BlockDescriptor {
                layer: 0,
                kind: BlockKind::Attention,
                structure: GroupStructure::Heads {
                    heads: 2,
                    head_dim: 2,
                },
                weight_stats: FinalWeightStats {
                    l4_squared: vec![1.0; 4],
                    mean_abs: vec![1.0; 4],
                },
            },
        ];
        let structures: Vec<_> = blocks.iter().map(|b| b.structure).collect();
        let mut calib = EnergySet::new(&structures);
        calib.block_mut(0).copy_from_slice(&[4.0, 1.0, 16.0, 0.0]);
        calib.block_mut(1).copy_from_slice(&[1.0, 4.0, 9.0, 0.0]);
        let amount = PruningAmount {
            ratio: 0.5,
            skip_layers: vec![],
            channel_multiple: 1,
        };
        let p = wanda_sp_pattern(&blocks, &amount, &calib);
        assert_eq!(p.kept(0), Some(&[0, 1][..]));
        assert_eq!(p.kept(1), Some(&[0][..]));
    }
}
