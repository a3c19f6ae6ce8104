//! What the pruning engine knows of a prunable block: where it sits, its group structure,
//! and statistics of its final projection computed once at load.

use super::temporal::GroupStructure;

/// Which half of a transformer layer a block is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BlockKind {
    /// gate/up → down: channels of the intermediate dimension.
    Mlp,
    /// q/k/v → o: query heads.
    Attention,
}

impl BlockKind {
    /// The spelling used in dumps and reports (`mlp`, `attn`).
    pub const fn name(self) -> &'static str {
        match self {
            BlockKind::Mlp => "mlp",
            BlockKind::Attention => "attn",
        }
    }
}

/// Per-input-channel statistics of a block's final projection `W_final` (`[C_out, C_in]`).
#[derive(Debug, Clone, PartialEq)]
pub struct FinalWeightStats {
    /// `n_k = sqrt(Σ_i W[i,k]⁴)` — the EAP score's weight term.
    pub l4_squared: Vec<f32>,
    /// `mean_i |W[i,k]|` — Wanda-sp's weight term.
    pub mean_abs: Vec<f32>,
}

impl FinalWeightStats {
    /// From the final weight as stored in PyTorch order, row-major `[C_out, C_in]`.
    pub fn from_out_in(w: &[f32], c_out: usize, c_in: usize) -> Self {
        debug_assert_eq!(w.len(), c_out * c_in);
        let mut l4 = vec![0.0f64; c_in];
        let mut abs = vec![0.0f64; c_in];
        for row in w.chunks_exact(c_in) {
            for k in 0..c_in {
                let x = row[k] as f64;
                let x2 = x * x;
                l4[k] += x2 * x2;
                abs[k] += x.abs();
            }
        }
        Self::finish(l4, abs, c_out)
    }

    /// From the final weight stored transposed, row-major `[C_in, C_out]` (how down/o are
    /// kept for the column-sparse kernel): row `k` is input channel `k`.
    pub fn from_in_out(wt: &[f32], c_in: usize, c_out: usize) -> Self {
        debug_assert_eq!(wt.len(), c_out * c_in);
        let mut l4 = vec![0.0f64; c_in];
        let mut abs = vec![0.0f64; c_in];
        for (k, row) in wt.chunks_exact(c_out).enumerate() {
            for &x in row {
                let x = x as f64;
                let x2 = x * x;
                l4[k] += x2 * x2;
                abs[k] += x.abs();
            }
        }
        Self::finish(l4, abs, c_out)
    }

    fn finish(l4: Vec<f64>, abs: Vec<f64>, c_out: usize) -> Self {
        Self {
            l4_squared: l4.into_iter().map(|a| a.sqrt() as f32).collect(),
            mean_abs: abs.into_iter().map(|a| (a / c_out as f64) as f32).collect(),
        }
    }
}

/// A prunable block's place in its model's block list — the index of its kept list in a
/// [`PruningPattern`](super::PruningPattern) and of its energies in an
/// [`EnergySet`](super::EnergySet). Assigned once, by walking the model
/// (`model::enumerate_blocks`), never computed from a layer number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BlockId(usize);

impl BlockId {
    pub const fn new(index: usize) -> Self {
        BlockId(index)
    }

    pub const fn index(self) -> usize {
        self.0
    }
}

/// One prunable block as the engine sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockDescriptor {
    /// The decoder layer it belongs to (what `skip_layers` names).
    pub layer: usize,
    pub kind: BlockKind,
    pub structure: GroupStructure,
    pub weight_stats: FinalWeightStats,
}

impl BlockDescriptor {
    /// `layer{l}.{mlp|attn}` — the prefix of this block's tensors in dumps and calibration.
    pub fn key(&self) -> String {
        format!("layer{}.{}", self.layer, self.kind.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_storage_orders_give_the_same_statistics() {
        // W [C_out = 3, C_in = 2] and its transpose.
        let w = [1.0, 2.0, -1.0, 0.0, 2.0, 1.0];
        let wt = [1.0, -1.0, 2.0, 2.0, 0.0, 1.0];
        let a = FinalWeightStats::from_out_in(&w, 3, 2);
        let b = FinalWeightStats::from_in_out(&wt, 2, 3);
        assert_eq!(a, b);
        assert!((a.l4_squared[0] - 18f32.sqrt()).abs() < 1e-6);
        assert!((a.l4_squared[1] - 17f32.sqrt()).abs() < 1e-6);
        assert!((a.mean_abs[0] - 4.0 / 3.0).abs() < 1e-6);
        assert!((a.mean_abs[1] - 1.0).abs() < 1e-6);
    }
}
