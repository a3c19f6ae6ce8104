//! Prunable blocks: one structured unit of the backbone — an intermediate transformation
//! followed by a final projection (MLP: gate/up → down; attention: q/k/v → o).

use ecovla_kernels::ViewMut;

use crate::eap::{BlockDescriptor, BlockId, KeptGroups};

/// How one block runs in one pass.
pub enum BlockPass<'a> {
    /// All groups.
    Dense,
    /// All groups, accumulating `ε_k = Σ_j X_int[j,k]²` over the final projection's input
    /// channels into the view (MLP: C; attention: heads × head_dim).
    Collect(ViewMut<'a>),
    /// Only the kept groups (ascending channel or query-head indices), on the device.
    Sparse(&'a KeptGroups),
}

impl<'a> BlockPass<'a> {
    /// The kept groups, when sparse.
    pub fn kept(&self) -> Option<&KeptGroups> {
        match self {
            BlockPass::Sparse(k) => Some(k),
            _ => None,
        }
    }

    /// `(kept groups when sparse, energy output when collecting)`.
    pub fn split(self) -> (Option<&'a KeptGroups>, Option<ViewMut<'a>>) {
        match self {
            BlockPass::Dense => (None, None),
            BlockPass::Collect(e) => (None, Some(e)),
            BlockPass::Sparse(k) => (Some(k), None),
        }
    }
}

/// A block the pruning engine can see: its group structure (MLP: C channels of one;
/// attention: H query heads of head_dim, with the MHA/GQA/MQA rule for k/v), its
/// precomputed final-weight statistics `n_k = sqrt(Σ_i W_final[i,k]⁴)`, and its place in
/// the model's block list once the model has been walked
/// ([`enumerate_blocks`](super::enumerate_blocks)).
pub trait PrunableBlock {
    fn descriptor(&self) -> &BlockDescriptor;
    /// Its place in the block list; `None` until the model was enumerated (a block that
    /// is not listed — a vision encoder's layer — always runs dense).
    fn id(&self) -> Option<BlockId>;
    fn set_id(&mut self, id: BlockId);
}
