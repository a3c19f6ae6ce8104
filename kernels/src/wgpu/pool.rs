//! Buffers reused across steps, and the record of buffers going away.
//!
//! A control step allocates the same tensors every time (activations, host operands, the
//! read-back staging), so a buffer freed by one step is kept by [`BufferPool`] and handed
//! to the next request of its size class: once a model has run a step, the steps after it
//! create no buffer. A size class rounds a request up to a quarter power of two (≤ 25%
//! slack, at least 256 bytes), never past the adapter's largest storage binding (kernels
//! bind whole buffers). Freed bytes beyond [`POOL_LIMIT`] are released to wgpu instead.
//!
//! **Reuse is ordered with the work.** A buffer handed back while recorded work still reads
//! it can be reused at once: everything reaches the GPU through one queue in recording
//! order, and wgpu puts a barrier between a pass that reads a buffer and a later one that
//! writes it.
//!
//! A buffer the pool releases is forgotten by the bind-group cache, which would otherwise
//! keep it alive.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use super::bind_groups::BindGroupCache;

/// Freed bytes the pool keeps for reuse (more is released to wgpu).
const POOL_LIMIT: u64 = 1 << 30;

/// What a pooled buffer is for; buffers of different usages are never exchanged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum BufferKind {
    /// An op's operand, copy source and copy target.
    Storage,
    /// The host side of a read-back (`COPY_DST | MAP_READ`).
    ReadBack,
}

impl BufferKind {
    fn usage(self) -> wgpu::BufferUsages {
        match self {
            BufferKind::Storage => {
                wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST
            }
            BufferKind::ReadBack => wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        }
    }
}

pub(crate) struct BufferPool {
    device: wgpu::Device,
    /// The adapter's largest storage binding; no size class is larger.
    max_binding: u64,
    free: Mutex<Free>,
    bind_groups: Arc<BindGroupCache>,
    created: AtomicU64,
}

#[derive(Default)]
struct Free {
    lists: HashMap<(BufferKind, u64), Vec<wgpu::Buffer>>,
    bytes: u64,
}

/// A buffer on loan from the pool, handed back when dropped.
pub(crate) struct PooledBuffer {
    buffer: wgpu::Buffer,
    kind: BufferKind,
    pool: Arc<BufferPool>,
    /// False for a buffer left in an unknown state (a failed read-back's mapping): it is
    /// released, not handed back.
    reusable: bool,
}

impl PooledBuffer {
    /// Releases the buffer instead of handing it back.
    pub(crate) fn discard(mut self) {
        self.reusable = false;
    }
}

impl std::ops::Deref for PooledBuffer {
    type Target = wgpu::Buffer;
    fn deref(&self) -> &wgpu::Buffer {
        &self.buffer
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if self.reusable {
            self.pool.give_back(self.kind, self.buffer.clone());
        } else {
            self.pool.bind_groups.forget(&self.buffer);
        }
    }
}

/// The size class of a request of `bytes`: the next of 1, 1.25, 1.5, 1.75 × a power of
/// two (at least 256), capped at `max` (a request over `max` is the caller's error).
pub(crate) fn size_class(bytes: u64, max: u64) -> u64 {
    let bytes = bytes.max(256);
    let pow = bytes.next_power_of_two();
    let quarter = pow / 8; // a quarter of the power of two below `pow`
    let class = (1..=4)
        .map(|q| pow / 2 + q * quarter)
        .find(|&c| c >= bytes)
        .unwrap_or(pow);
    class.min(max / 4 * 4).max(bytes.next_multiple_of(4))
}

impl BufferPool {
    pub(crate) fn new(
        device: wgpu::Device,
        max_binding: u64,
        bind_groups: Arc<BindGroupCache>,
    ) -> Self {
        BufferPool {
            device,
            max_binding,
            free: Mutex::new(Free::default()),
            bind_groups,
            created: AtomicU64::new(0),
        }
    }

    /// Buffers created since the pool was made.
    pub(crate) fn created(&self) -> u64 {
        self.created.load(Ordering::Relaxed)
    }

    /// A buffer of at least `bytes` (its size is its class); `fresh` says it was just
    /// created, hence zero-filled, rather than reused with old contents.
    pub(crate) fn take(
        self: &Arc<Self>,
        kind: BufferKind,
        label: &str,
        bytes: u64,
    ) -> (PooledBuffer, bool) {
        let class = size_class(bytes, self.max_binding);
        let reused = {
            let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
            let b = free.lists.get_mut(&(kind, class)).and_then(Vec::pop);
            if b.is_some() {
                free.bytes -= class;
            }
            b
        };
        let fresh = reused.is_none();
        let buffer = reused.unwrap_or_else(|| {
            self.created.fetch_add(1, Ordering::Relaxed);
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: class,
                usage: kind.usage(),
                mapped_at_creation: false,
            })
        });
        let pooled = PooledBuffer {
            buffer,
            kind,
            pool: self.clone(),
            reusable: true,
        };
        (pooled, fresh)
    }

    fn give_back(&self, kind: BufferKind, buffer: wgpu::Buffer) {
        let size = buffer.size();
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        if free.bytes + size > POOL_LIMIT {
            drop(free);
            self.bind_groups.forget(&buffer);
            return;
        }
        free.bytes += size;
        free.lists.entry((kind, size)).or_default().push(buffer);
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;

    #[test]
    fn size_classes_round_up_by_at_most_a_quarter() {
        let max = 1 << 27;
        assert_eq!(size_class(1, max), 256);
        assert_eq!(size_class(256, max), 256);
        assert_eq!(size_class(257, max), 320);
        assert_eq!(size_class(1000, max), 1024);
        assert_eq!(size_class(1025, max), 1280);
        for bytes in (1..200_000u64).step_by(37) {
            let c = size_class(bytes, max);
            assert!(c >= bytes && c.is_multiple_of(4), "{bytes} → {c}");
            assert!(c <= (bytes.max(256) * 5).div_ceil(4) + 4, "{bytes} → {c}");
        }
        // Never past the largest binding, never below the request.
        assert_eq!(size_class(100 << 20, 101 << 20), 101 << 20);
        assert_eq!(size_class(101 << 20, 101 << 20), 101 << 20);
    }
}
