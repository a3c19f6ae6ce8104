//! Prunable blocks: one structured unit of the backbone — an intermediate transformation
//! followed by a final projection (MLP: gate/up → down; attention: q/k/v → o).

use crate::eap::BlockDescriptor;

/// How one block runs in one pass.
pub enum BlockPass<'a> {
    /// All groups.
    Dense,
    /// All groups, accumulating `ε_k = Σ_j X_int[j,k]²` over the final projection's input
    /// channels into the slice (MLP: C; attention: heads × head_dim).
    Collect(&'a mut [f32]),
    /// Only the kept groups (ascending channel or query-head indices).
    Sparse(&'a [u32]),
}

impl<'a> BlockPass<'a> {
    /// The kept groups, when sparse.
    pub fn kept(&self) -> Option<&[u32]> {
        match self {
            BlockPass::Sparse(k) => Some(k),
            _ => None,
        }
    }

    /// `(kept groups when sparse, energy buffer when collecting)`.
    pub fn split(self) -> (Option<&'a [u32]>, Option<&'a mut [f32]>) {
        match self {
            BlockPass::Dense => (None, None),
            BlockPass::Collect(e) => (None, Some(e)),
            BlockPass::Sparse(k) => (Some(k), None),
        }
    }
}

/// A block the pruning engine can see: its place, its group structure (MLP: C channels of
/// one; attention: H query heads of head_dim, with the MHA/GQA/MQA rule for k/v) and its
/// precomputed final-weight statistics `n_k = sqrt(Σ_i W_final[i,k]⁴)`.
pub trait PrunableBlock {
    fn descriptor(&self) -> &BlockDescriptor;
}
