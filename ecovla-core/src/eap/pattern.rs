//! The sparsity pattern a sparse pass runs with, and the energies a dense pass leaves.
//!
//! Both are indexed by prunable block, in the order the backbone lists its blocks. Their
//! buffers are sized once from the block structures; updating them never allocates, so
//! they can travel between the inference stream and the pruning stream by move.

use ecovla_kernels::ViewMut;

use super::temporal::GroupStructure;

/// Kept groups per block — channel indices for MLP blocks, query-head indices for
/// attention blocks, ascending. A block without a kept list runs dense (a skipped layer,
/// or method `none`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PruningPattern {
    kept: Vec<Vec<u32>>,
    pruned: Vec<bool>,
    generation: u64,
}

impl PruningPattern {
    /// All blocks dense; every kept list can hold all of its block's groups without
    /// reallocating.
    pub fn dense(structures: &[GroupStructure]) -> Self {
        Self {
            kept: structures
                .iter()
                .map(|s| Vec::with_capacity(s.groups()))
                .collect(),
            pruned: vec![false; structures.len()],
            generation: 0,
        }
    }

    pub fn blocks(&self) -> usize {
        self.kept.len()
    }

    /// The kept groups of block `b`, or `None` when it runs dense.
    pub fn kept(&self, b: usize) -> Option<&[u32]> {
        self.pruned[b].then(|| self.kept[b].as_slice())
    }

    /// Sets block `b`'s kept groups (copied into the preallocated list).
    pub fn set_kept(&mut self, b: usize, kept: &[u32]) {
        self.kept[b].clear();
        self.kept[b].extend_from_slice(kept);
        self.pruned[b] = true;
    }

    /// Makes block `b` run dense.
    pub fn set_dense(&mut self, b: usize) {
        self.kept[b].clear();
        self.pruned[b] = false;
    }

    /// Which update produced this pattern: 0 before the first, then counting up.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    pub fn set_generation(&mut self, generation: u64) {
        self.generation = generation;
    }

    /// Copies `other` into `self` without reallocating (same block count).
    pub fn copy_from(&mut self, other: &PruningPattern) {
        debug_assert_eq!(self.blocks(), other.blocks());
        for b in 0..self.kept.len() {
            self.kept[b].clear();
            self.kept[b].extend_from_slice(&other.kept[b]);
        }
        self.pruned.copy_from_slice(&other.pruned);
        self.generation = other.generation;
    }

    /// Whether any block runs pruned.
    pub fn is_sparse(&self) -> bool {
        self.pruned.iter().any(|&p| p)
    }
}

/// Per-block channel energies `ε_k = Σ_j X_int[j,k]²` accumulated by a dense pass
/// (MLP: down_proj input channels; attention: o_proj input channels, heads × head_dim).
#[derive(Debug, Clone, PartialEq)]
pub struct EnergySet {
    energies: Vec<Vec<f32>>,
}

impl EnergySet {
    pub fn new(structures: &[GroupStructure]) -> Self {
        Self {
            energies: structures.iter().map(|s| vec![0.0; s.channels()]).collect(),
        }
    }

    pub fn blocks(&self) -> usize {
        self.energies.len()
    }

    pub fn block(&self, b: usize) -> &[f32] {
        &self.energies[b]
    }

    /// The buffer a dense pass accumulates block `b`'s energies into.
    pub fn block_mut(&mut self, b: usize) -> &mut [f32] {
        &mut self.energies[b]
    }

    /// [`EnergySet::block_mut`] as the output an op accumulates into (one row of the
    /// block's channels, in host memory: the pruning stream reads it on the CPU).
    pub fn view_mut(&mut self, b: usize) -> ViewMut<'_> {
        let e = &mut self.energies[b];
        let cols = e.len().max(1);
        ViewMut::host(e, cols).expect("one row of the block's channels")
    }

    /// Zeroes every block (before a dense pass accumulates).
    pub fn clear(&mut self) {
        for e in &mut self.energies {
            e.fill(0.0);
        }
    }

    /// Adds `other` into `self` (calibration sums over frames).
    pub fn accumulate(&mut self, other: &EnergySet) {
        for (a, b) in self.energies.iter_mut().zip(&other.energies) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += *y;
            }
        }
    }

    /// Multiplies every energy by `s` (calibration: the mean over frames).
    pub fn scale(&mut self, s: f32) {
        for e in &mut self.energies {
            for x in e.iter_mut() {
                *x *= s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: [GroupStructure; 2] = [
        GroupStructure::Channels { channels: 6 },
        GroupStructure::Heads {
            heads: 4,
            head_dim: 2,
        },
    ];

    #[test]
    fn pattern_starts_dense_and_updates_in_place() {
        let mut p = PruningPattern::dense(&S);
        assert_eq!(p.blocks(), 2);
        assert!(!p.is_sparse());
        assert_eq!(p.kept(0), None);
        let cap = p.kept[0].capacity();
        p.set_kept(0, &[1, 4, 5]);
        assert_eq!(p.kept(0), Some(&[1, 4, 5][..]));
        assert_eq!(p.kept[0].capacity(), cap, "no reallocation");
        assert!(p.is_sparse());
        p.set_dense(0);
        assert_eq!(p.kept(0), None);
        let mut q = PruningPattern::dense(&S);
        p.set_kept(1, &[0, 3]);
        p.set_generation(7);
        q.copy_from(&p);
        assert_eq!(q, p);
    }

    #[test]
    fn energies_are_sized_by_channels_and_average() {
        let mut e = EnergySet::new(&S);
        assert_eq!(e.block(0).len(), 6);
        assert_eq!(e.block(1).len(), 8);
        e.block_mut(1)[3] = 2.0;
        let mut sum = EnergySet::new(&S);
        sum.accumulate(&e);
        sum.accumulate(&e);
        sum.scale(0.5);
        assert_eq!(sum.block(1)[3], 2.0);
        e.clear();
        assert_eq!(e.block(1)[3], 0.0);
    }
}
