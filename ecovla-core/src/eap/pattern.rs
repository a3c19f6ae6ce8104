//! The sparsity pattern a sparse pass runs with, and the energies a dense pass leaves.
//!
//! Both are indexed by prunable block, in the order the backbone lists its blocks. Their
//! buffers are sized once from the block structures; updating them never allocates, so
//! they can travel between the inference stream and the pruning stream by move.

use ecovla_kernels::{Device, Tensor, TensorError, ViewMut};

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
///
/// The pruning stream reads them on the CPU. A set made [`EnergySet::on`] a GPU has the
/// pass accumulate in device memory instead — every block's channels end to end in one
/// tensor — and [`EnergySet::read_back`] brings them all up in one read after the pass,
/// rather than a read per block.
#[derive(Debug, Clone)]
pub struct EnergySet {
    energies: Vec<Vec<f32>>,
    device: Option<Box<DeviceEnergies>>,
}

/// The device accumulator, `[channels of every block × 1]`: block `b` is rows
/// `offsets[b]..offsets[b + 1]`; `pending`
/// says a pass may have written it since the last read-back.
#[derive(Debug, Clone)]
struct DeviceEnergies {
    device: Device,
    sums: Tensor,
    offsets: Vec<usize>,
    pending: bool,
}

impl PartialEq for EnergySet {
    /// The energies (wherever they were accumulated).
    fn eq(&self, other: &Self) -> bool {
        self.energies == other.energies
    }
}

impl EnergySet {
    pub fn new(structures: &[GroupStructure]) -> Self {
        Self {
            energies: structures.iter().map(|s| vec![0.0; s.channels()]).collect(),
            device: None,
        }
    }

    /// A set that a pass on `device` accumulates into where it runs: host memory for the
    /// CPU, device memory (read back by [`EnergySet::read_back`]) for a GPU.
    pub fn on(device: &Device, structures: &[GroupStructure]) -> Result<Self, TensorError> {
        let mut set = Self::new(structures);
        if device.gpu_adapter().is_some() {
            let mut offsets = vec![0];
            for e in &set.energies {
                offsets.push(offsets.last().copied().unwrap_or(0) + e.len());
            }
            let total = offsets.last().copied().unwrap_or(0);
            set.device = Some(Box::new(DeviceEnergies {
                device: device.clone(),
                sums: Tensor::zeros(device, &[total, 1])?,
                offsets,
                pending: false,
            }));
        }
        Ok(set)
    }

    /// Brings what a pass accumulated on the device into the host energies (one read; none
    /// for a host set or when no pass ran since the last read-back).
    pub fn read_back(&mut self) -> Result<(), TensorError> {
        let Some(d) = &mut self.device else {
            return Ok(());
        };
        if !d.pending {
            return Ok(());
        }
        let all = d.sums.to_f32_vec()?;
        for (b, e) in self.energies.iter_mut().enumerate() {
            e.copy_from_slice(&all[d.offsets[b]..d.offsets[b + 1]]);
        }
        d.pending = false;
        Ok(())
    }

    pub fn blocks(&self) -> usize {
        self.energies.len()
    }

    pub fn block(&self, b: usize) -> &[f32] {
        debug_assert!(
            !self.device.as_ref().is_some_and(|d| d.pending),
            "energies read before EnergySet::read_back"
        );
        &self.energies[b]
    }

    /// The buffer a dense pass accumulates block `b`'s energies into.
    pub fn block_mut(&mut self, b: usize) -> &mut [f32] {
        &mut self.energies[b]
    }

    /// [`EnergySet::block_mut`] as the output an op accumulates into: one row of the
    /// block's channels, in host memory, or for a set made on a GPU its range of the
    /// device accumulator.
    pub fn view_mut(&mut self, b: usize) -> ViewMut<'_> {
        if let Some(d) = &mut self.device {
            d.pending = true;
            let range = d.offsets[b]..d.offsets[b + 1];
            return d
                .sums
                .rows_mut(range)
                .expect("the block's range of the accumulator");
        }
        let e = &mut self.energies[b];
        let cols = e.len().max(1);
        ViewMut::host(e, cols).expect("one row of the block's channels")
    }

    /// Zeroes every block (before a dense pass accumulates); on a GPU the accumulator is
    /// cleared on the device.
    pub fn clear(&mut self) -> Result<(), TensorError> {
        for e in &mut self.energies {
            e.fill(0.0);
        }
        if let Some(d) = &mut self.device {
            let total = d.offsets.last().copied().unwrap_or(0);
            d.sums.resize(&d.device, &[0, 1])?;
            d.sums.resize(&d.device, &[total, 1])?;
            d.pending = false;
        }
        Ok(())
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
        e.clear().unwrap();
        assert_eq!(e.block(1)[3], 0.0);
    }
}
