//! [`Indices`]: a kept-index list on a device — the rows or channels a pruned op keeps,
//! built once when a pruning pattern changes and read by every call until the next change.

use crate::device::{Backend, Device};
use crate::wgpu::GpuIndices;
use crate::KernelError;

/// A list of `u32` indices where `device`'s ops read them: in host memory, and for a GPU
/// also in its memory (the host copy is what ops check and reports read).
#[derive(Clone, Default)]
pub struct Indices {
    host: Vec<u32>,
    gpu: Option<GpuIndices>,
}

impl PartialEq for Indices {
    fn eq(&self, other: &Self) -> bool {
        self.host == other.host
    }
}

impl Eq for Indices {}

impl std::fmt::Debug for Indices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Indices")
            .field("host", &self.host)
            .field("on_gpu", &self.gpu.is_some())
            .finish()
    }
}

impl Indices {
    /// `indices` on `device`.
    pub fn new(device: &Device, indices: &[u32]) -> Indices {
        let mut i = Indices::with_capacity(device, indices.len());
        i.set(device, indices);
        i
    }

    /// An empty list that can hold `capacity` indices without reallocating.
    pub fn with_capacity(device: &Device, capacity: usize) -> Indices {
        let _ = device; // a GPU copy is made by the first `set`
        Indices {
            host: Vec::with_capacity(capacity),
            gpu: None,
        }
    }

    /// Replaces the list (reusing its allocations).
    pub fn set(&mut self, device: &Device, indices: &[u32]) {
        self.host.clear();
        self.host.extend_from_slice(indices);
        self.sync(device);
    }

    /// Copies the host list to a GPU device. A failure (the GPU is lost or full) leaves no
    /// GPU copy, which the op reading the list reports.
    fn sync(&mut self, device: &Device) {
        if let Backend::Wgpu(g) = device.backend() {
            if GpuIndices::store(&mut self.gpu, g, &self.host).is_err() {
                self.gpu = None;
            }
        }
    }

    /// The GPU copy, for an op on `device`.
    pub(crate) fn gpu(
        &self,
        gpu: &std::sync::Arc<crate::wgpu::Gpu>,
        op: &'static str,
    ) -> Result<&GpuIndices, KernelError> {
        match &self.gpu {
            Some(g) if std::sync::Arc::ptr_eq(&g.gpu, gpu) => Ok(g),
            _ => Err(KernelError::Operand {
                op,
                operand: "kept",
                detail:
                    "a kept-index list not built for this GPU (Indices::new/set with its device)"
                        .into(),
            }),
        }
    }

    /// Replaces the list by the rows `g·size … g·size + size − 1` of every group `g` (the
    /// channel rows of kept attention heads).
    pub fn set_expanded(&mut self, device: &Device, groups: &[u32], size: usize) {
        self.host.clear();
        let s = size as u32;
        for &g in groups {
            self.host.extend(g * s..(g + 1) * s);
        }
        self.sync(device);
    }

    pub fn len(&self) -> usize {
        self.host.len()
    }

    pub fn is_empty(&self) -> bool {
        self.host.is_empty()
    }

    /// The indices in host memory (a host backend reads them in place).
    pub(crate) fn host(&self) -> &[u32] {
        &self.host
    }

    /// A host copy (reports, tests).
    pub fn to_vec(&self) -> Vec<u32> {
        self.host.clone()
    }
}
