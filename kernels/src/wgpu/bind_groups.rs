//! [`BindGroupCache`]: bind groups made once per combination of a kernel and its buffers.
//!
//! A step binds the same buffers (weights, pooled activations, kept lists) to the same
//! kernels every time, so after a model's first steps no bind group is made. A cached bind
//! group holds its buffers, so a buffer that goes away (a weight dropped with its model, a
//! buffer the pool releases) is [`BindGroupCache::forget`]-ten: the groups that bind it are
//! dropped with it and no dropped buffer's memory stays alive. Past [`LIMIT`] groups the
//! cache starts over.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

const LIMIT: usize = 8192;

#[derive(PartialEq, Eq, Hash)]
struct Key {
    /// The kernel's address: kernels live as long as their device.
    kernel: usize,
    buffers: Vec<wgpu::Buffer>,
}

#[derive(Default)]
pub(crate) struct BindGroupCache {
    groups: Mutex<HashMap<Key, wgpu::BindGroup>>,
    created: AtomicU64,
}

impl BindGroupCache {
    /// Bind groups made since the cache was.
    pub(crate) fn created(&self) -> u64 {
        self.created.load(Ordering::Relaxed)
    }

    /// The group of `kernel` (identified by its address) over `buffers`, made by `make` on
    /// first use.
    pub(crate) fn get_or_make(
        &self,
        kernel: usize,
        buffers: &[&wgpu::Buffer],
        make: impl FnOnce() -> wgpu::BindGroup,
    ) -> wgpu::BindGroup {
        let key = Key {
            kernel,
            buffers: buffers.iter().map(|&b| b.clone()).collect(),
        };
        let mut groups = self.groups.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(g) = groups.get(&key) {
            return g.clone();
        }
        if groups.len() >= LIMIT {
            groups.clear();
        }
        let group = make();
        self.created.fetch_add(1, Ordering::Relaxed);
        groups.insert(key, group.clone());
        group
    }

    /// Groups held (tests).
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.groups.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Drops every group that binds `buffer`, which is going away.
    pub(crate) fn forget(&self, buffer: &wgpu::Buffer) {
        let mut groups = self.groups.lock().unwrap_or_else(|p| p.into_inner());
        groups.retain(|k, _| !k.buffers.contains(buffer));
    }
}
