//! [`Indices`]: a kept-index list on a device — the rows or channels a pruned op keeps,
//! built once when a pruning pattern changes and read by every call until the next change.

use crate::device::{Backend, Device};

/// A list of `u32` indices where `device`'s ops read them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Indices {
    host: Vec<u32>,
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
        match device.backend() {
            Backend::Cpu(_) => Indices {
                host: Vec::with_capacity(capacity),
            },
        }
    }

    /// Replaces the list (reusing its allocation).
    pub fn set(&mut self, device: &Device, indices: &[u32]) {
        match device.backend() {
            Backend::Cpu(_) => {
                self.host.clear();
                self.host.extend_from_slice(indices);
            }
        }
    }

    /// Replaces the list by the rows `g·size … g·size + size − 1` of every group `g` (the
    /// channel rows of kept attention heads).
    pub fn set_expanded(&mut self, device: &Device, groups: &[u32], size: usize) {
        match device.backend() {
            Backend::Cpu(_) => {
                self.host.clear();
                let s = size as u32;
                for &g in groups {
                    self.host.extend(g * s..(g + 1) * s);
                }
            }
        }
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
