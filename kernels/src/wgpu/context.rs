//! [`Gpu`]: one wgpu device and queue, the kernels' pipelines, and the batch of recorded
//! work.
//!
//! **How work reaches the GPU.** Ops do not submit: each records its dispatch (or copy)
//! into the current batch's command encoder and writes its parameters into the batch's
//! parameter arena (one 256-byte slot per dispatch, bound with a dynamic offset). The batch
//! is submitted when a stage ends ([`crate::Device::install`]), when the host reads a
//! result, or when the arena is full. wgpu orders the dispatches of one encoder and inserts
//! the barriers between a dispatch that writes a buffer and one that reads it, so a stage
//! of ops runs on the GPU with no CPU round trip between them.
//!
//! **Uploads are ordered with the ops.** `Queue::write_buffer` would land before the whole
//! pending batch, so host data goes into staging memory (a reused belt of 4 MiB chunks; a
//! buffer of its own for a larger upload) whose copy is recorded in the encoder, after the
//! ops recorded before it.
//!
//! **Errors.** wgpu reports validation and out-of-memory errors asynchronously; they are
//! caught here and returned as [`KernelError::Gpu`] by the next submission, never a panic.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use super::adapter::{self, AdapterEntry, AdapterRequest};
use super::bind_groups::BindGroupCache;
use super::kernel::{Kernel, KernelSpec, Params, PARAM_SLOT};
use super::pool::{BufferKind, BufferPool, PooledBuffer};
use crate::KernelError;

/// Dispatches per batch before it is submitted.
const PARAM_SLOTS: usize = 1024;

pub(crate) struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    pub(crate) entry: AdapterEntry,
    pub(crate) limits: wgpu::Limits,
    /// Whether the device was opened with subgroup operations (`entry.subgroups`), and
    /// whether kernels may use them (`ECOVLA_WGPU_SUBGROUPS=0` turns them off, to compare).
    pub(crate) subgroups: bool,
    kernels: Mutex<HashMap<(&'static str, String), Arc<Kernel>>>,
    batch: Mutex<Batch>,
    params: wgpu::Buffer,
    pool: Arc<BufferPool>,
    bind_groups: Arc<BindGroupCache>,
    constants: Mutex<Constants>,
    /// A 16-byte buffer bound where a kernel's optional operand is absent.
    pub(crate) dummy: wgpu::Buffer,
    error: Arc<Mutex<Option<String>>>,
    counts: Counters,
}

/// What crossed between the host and the GPU since the device was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TransferCounts {
    /// Compute dispatches recorded.
    pub dispatches: u64,
    /// Batches submitted.
    pub submissions: u64,
    /// Host → GPU copies, and their bytes.
    pub uploads: u64,
    pub upload_bytes: u64,
    /// GPU → host read-backs (each one waits for the GPU), and their bytes.
    pub downloads: u64,
    pub download_bytes: u64,
    /// GPU buffers created (weights at load, pooled buffers until the pool has them all).
    pub buffers_created: u64,
    /// Bind groups created (one per new combination of a kernel and its buffers).
    pub bind_groups_created: u64,
}

#[derive(Default)]
struct Counters {
    dispatches: AtomicU64,
    submissions: AtomicU64,
    uploads: AtomicU64,
    upload_bytes: AtomicU64,
    downloads: AtomicU64,
    download_bytes: AtomicU64,
    dedicated_buffers: AtomicU64,
}

/// Read-only `u32` tables (an attention head map, gather row ids) by content, uploaded once
/// and shared by every op that passes the same table. Emptied past [`CONSTANT_LIMIT`]
/// tables.
#[derive(Default)]
struct Constants {
    map: HashMap<Vec<u32>, wgpu::Buffer>,
}

const CONSTANT_LIMIT: usize = 4096;

struct Batch {
    encoder: Option<wgpu::CommandEncoder>,
    params: Vec<u8>,
    /// Staging memory for uploads of up to [`BELT_CHUNK`] bytes, reused once the GPU has
    /// read it (so a step's observation and small operands allocate nothing).
    belt: wgpu::util::StagingBelt,
}

/// Bytes of one staging-belt chunk; larger uploads (weights, at load) get a staging buffer
/// of their own, which is freed after its copy.
const BELT_CHUNK: u64 = 4 << 20;

impl Gpu {
    /// Opens the adapter `request` selects.
    pub(crate) fn open(request: &AdapterRequest) -> Result<Gpu, KernelError> {
        let instance = adapter::instance();
        let chosen = adapter::select(adapter::enumerate(&instance), request)?;
        let entry = AdapterEntry::new(&chosen);
        let supported = chosen.limits();
        // The kernels need the adapter's own buffer limits (a 7B layer's weight is ~90 MB);
        // the rest stays at the portable defaults.
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: supported.max_storage_buffer_binding_size,
            max_buffer_size: supported.max_buffer_size,
            max_storage_buffers_per_shader_stage: supported
                .max_storage_buffers_per_shader_stage
                .min(16),
            max_compute_workgroup_storage_size: supported.max_compute_workgroup_storage_size,
            ..wgpu::Limits::default().using_resolution(supported.clone())
        };
        let (device, queue) = pollster::block_on(chosen.request_device(&wgpu::DeviceDescriptor {
            label: Some("ecovla"),
            // Subgroup operations where the adapter has them (the GEMM's subgroup path).
            required_features: chosen.features() & wgpu::Features::SUBGROUP,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| KernelError::Gpu {
            op: "Device::wgpu",
            detail: format!("opening {}: {e}", entry.name),
        })?;
        let error = Arc::new(Mutex::new(None::<String>));
        let sink = error.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut slot = sink.lock().unwrap_or_else(|p| p.into_inner());
            slot.get_or_insert_with(|| e.to_string());
        }));
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ecovla params"),
            size: (PARAM_SLOT * PARAM_SLOTS) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ecovla absent operand"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let belt = wgpu::util::StagingBelt::new(device.clone(), BELT_CHUNK);
        let bind_groups = Arc::new(BindGroupCache::default());
        let pool = Arc::new(BufferPool::new(
            device.clone(),
            limits.max_storage_buffer_binding_size,
            bind_groups.clone(),
        ));
        let subgroups =
            entry.subgroups && std::env::var("ECOVLA_WGPU_SUBGROUPS").map_or(true, |v| v != "0");
        Ok(Gpu {
            device,
            queue,
            entry,
            limits,
            subgroups,
            kernels: Mutex::new(HashMap::new()),
            batch: Mutex::new(Batch {
                encoder: None,
                params: Vec::with_capacity(PARAM_SLOT * PARAM_SLOTS),
                belt,
            }),
            params,
            pool,
            bind_groups,
            constants: Mutex::new(Constants::default()),
            dummy,
            error,
            counts: Counters::default(),
        })
    }

    pub(crate) fn transfer_counts(&self) -> TransferCounts {
        let c = &self.counts;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        TransferCounts {
            dispatches: get(&c.dispatches),
            submissions: get(&c.submissions),
            uploads: get(&c.uploads),
            upload_bytes: get(&c.upload_bytes),
            downloads: get(&c.downloads),
            download_bytes: get(&c.download_bytes),
            buffers_created: get(&c.dedicated_buffers) + self.pool.created(),
            bind_groups_created: self.bind_groups.created(),
        }
    }

    fn lock_batch(&self) -> MutexGuard<'_, Batch> {
        self.batch.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The compiled kernel of `spec` specialized by `variant` (a dtype, a mask), made on
    /// first use.
    pub(crate) fn kernel(
        &self,
        spec: &'static KernelSpec,
        variant: &str,
    ) -> Result<Arc<Kernel>, KernelError> {
        let mut kernels = self.kernels.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(k) = kernels.get(&(spec.name, variant.to_string())) {
            return Ok(k.clone());
        }
        let k = Arc::new(Kernel::compile(&self.device, spec, variant)?);
        kernels.insert((spec.name, variant.to_string()), k.clone());
        Ok(k)
    }

    /// Records into the batch's encoder; `record` gets the encoder and, for dispatches, the
    /// dynamic offset of `params` in the arena. Submits first when the arena is full.
    pub(crate) fn record<R>(
        &self,
        params: Option<&[u8]>,
        record: impl FnOnce(&mut wgpu::CommandEncoder, &wgpu::Buffer, u32) -> R,
    ) -> Result<R, KernelError> {
        let mut batch = self.lock_batch();
        if params.is_some() && batch.params.len() + PARAM_SLOT > PARAM_SLOT * PARAM_SLOTS {
            self.submit_locked(&mut batch);
        }
        let offset = batch.params.len() as u32;
        if let Some(p) = params {
            self.counts.dispatches.fetch_add(1, Ordering::Relaxed);
            debug_assert!(p.len() <= PARAM_SLOT);
            batch.params.extend_from_slice(p);
            batch.params.resize(offset as usize + PARAM_SLOT, 0);
        }
        let encoder = batch.encoder.get_or_insert_with(|| {
            self.device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("ecovla batch"),
                })
        });
        Ok(record(encoder, &self.params, offset))
    }

    /// Submits the recorded batch (nothing when it is empty) and reports any error wgpu
    /// raised since the last submission.
    pub(crate) fn submit(&self) -> Result<(), KernelError> {
        self.flush();
        self.take_error("submit")
    }

    /// Submits the recorded batch; an error it raises stays for the next
    /// [`Gpu::submit`] or [`Gpu::wait`] to report.
    pub(crate) fn flush(&self) {
        let mut batch = self.lock_batch();
        self.submit_locked(&mut batch);
    }

    fn submit_locked(&self, batch: &mut Batch) {
        if let Some(encoder) = batch.encoder.take() {
            if !batch.params.is_empty() {
                self.queue.write_buffer(&self.params, 0, &batch.params);
                batch.params.clear();
            }
            batch.belt.finish();
            self.queue.submit([encoder.finish()]);
            // The chunks come back for reuse when the GPU has copied from them (seen at the
            // next poll of the device).
            batch.belt.recall();
            self.counts.submissions.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Waits until the GPU has run everything submitted.
    pub(crate) fn wait(&self) -> Result<(), KernelError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| KernelError::Gpu {
                op: "wait",
                detail: e.to_string(),
            })?;
        self.take_error("wait")
    }

    pub(crate) fn take_error(&self, op: &'static str) -> Result<(), KernelError> {
        let mut slot = self.error.lock().unwrap_or_else(|p| p.into_inner());
        match slot.take() {
            None => Ok(()),
            Some(detail) => Err(KernelError::Gpu { op, detail }),
        }
    }

    /// The size check every storage buffer passes: kernels bind whole buffers, so none may
    /// exceed the adapter's largest storage binding.
    fn check_binding(&self, label: &str, bytes: u64) -> Result<(), KernelError> {
        let size = bytes.max(16).next_multiple_of(4);
        if size > self.limits.max_storage_buffer_binding_size {
            return Err(KernelError::Gpu {
                op: "allocate",
                detail: format!(
                    "{label}: {size} bytes exceed the adapter's largest storage binding ({} bytes, {})",
                    self.limits.max_storage_buffer_binding_size, self.entry.name
                ),
            });
        }
        Ok(())
    }

    /// A zero-filled storage buffer of at least `bytes` from the pool, usable as an op's
    /// operand, copy source and copy target; handed back to the pool when dropped.
    pub(crate) fn storage_buffer(
        &self,
        label: &str,
        bytes: u64,
    ) -> Result<PooledBuffer, KernelError> {
        self.check_binding(label, bytes)?;
        let (buffer, fresh) = self.pool.take(BufferKind::Storage, label, bytes);
        if !fresh {
            self.record(None, |enc, _, _| enc.clear_buffer(&buffer, 0, None))?;
        }
        Ok(buffer)
    }

    /// A pooled storage buffer of a size accepted before, holding whatever its last user
    /// left (the caller overwrites what it reads).
    pub(crate) fn pooled_buffer(&self, label: &str, bytes: u64) -> PooledBuffer {
        self.pool.take(BufferKind::Storage, label, bytes).0
    }

    /// [`Gpu::pooled_buffer`] with the size check.
    pub(crate) fn checked_pooled_buffer(
        &self,
        label: &str,
        bytes: u64,
    ) -> Result<PooledBuffer, KernelError> {
        self.check_binding(label, bytes)?;
        Ok(self.pooled_buffer(label, bytes))
    }

    /// A zero-filled storage buffer of exactly `bytes` (at least 16), not pooled: for what
    /// lives as long as a model (weights, tables, kept lists). Its owner calls
    /// [`Gpu::retire`] when it drops it.
    pub(crate) fn dedicated_buffer(
        &self,
        label: &str,
        bytes: u64,
    ) -> Result<wgpu::Buffer, KernelError> {
        self.check_binding(label, bytes)?;
        Ok(self.raw_dedicated_buffer(label, bytes))
    }

    /// [`Gpu::dedicated_buffer`] without the size check (a size accepted before).
    pub(crate) fn raw_dedicated_buffer(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.counts
            .dedicated_buffers
            .fetch_add(1, Ordering::Relaxed);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(16).next_multiple_of(4),
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Bind groups in the cache (tests).
    #[cfg(test)]
    pub(crate) fn cached_bind_groups(&self) -> usize {
        self.bind_groups.len()
    }

    /// Says that a dedicated buffer is being dropped, so no cached bind group keeps it.
    pub(crate) fn retire(&self, buffer: &wgpu::Buffer) {
        self.bind_groups.forget(buffer);
    }

    /// The device copy of the read-only table `data`, uploaded on first use (ordered before
    /// the work recorded after this call) and shared by every later call with the same
    /// contents.
    pub(crate) fn constant_table(&self, data: &[u32]) -> Result<wgpu::Buffer, KernelError> {
        let mut constants = self.constants.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(b) = constants.map.get(data) {
            return Ok(b.clone());
        }
        if constants.map.len() >= CONSTANT_LIMIT {
            for buffer in std::mem::take(&mut constants.map).into_values() {
                self.retire(&buffer);
            }
        }
        let buffer = self.dedicated_buffer("ecovla table", 4 * data.len() as u64)?;
        self.upload(&buffer, 0, bytemuck::cast_slice(data))?;
        constants.map.insert(data.to_vec(), buffer.clone());
        Ok(buffer)
    }

    /// Records a copy of `bytes` into `dst` at `offset` (both multiples of 4), ordered after
    /// the work recorded before it.
    pub(crate) fn upload(
        &self,
        dst: &wgpu::Buffer,
        offset: u64,
        bytes: &[u8],
    ) -> Result<(), KernelError> {
        if bytes.is_empty() {
            return Ok(());
        }
        if !offset.is_multiple_of(4) {
            return Err(KernelError::Gpu {
                op: "upload",
                detail: format!("offset {offset} is not a whole 4-byte word"),
            });
        }
        self.counts.uploads.fetch_add(1, Ordering::Relaxed);
        self.counts
            .upload_bytes
            .fetch_add(bytes.len() as u64, Ordering::Relaxed);
        let padded = (bytes.len() as u64).next_multiple_of(4);
        if padded <= BELT_CHUNK {
            let mut batch = self.lock_batch();
            let Batch { encoder, belt, .. } = &mut *batch;
            let encoder = encoder.get_or_insert_with(|| {
                self.device
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                        label: Some("ecovla batch"),
                    })
            });
            let size = wgpu::BufferSize::new(padded).expect("a non-empty upload");
            let mut view = belt.write_buffer(encoder, dst, offset, size);
            view.slice(..bytes.len()).copy_from_slice(bytes);
            // A reused chunk holds old bytes: the padding to a whole word is zeroed.
            let tail = padded as usize - bytes.len();
            view.slice(bytes.len()..).copy_from_slice(&[0u8; 3][..tail]);
            return Ok(());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ecovla upload"),
            size: padded,
            usage: wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::MAP_WRITE,
            mapped_at_creation: true,
        });
        {
            let mut view =
                staging
                    .slice(..)
                    .get_mapped_range_mut()
                    .map_err(|e| KernelError::Gpu {
                        op: "upload",
                        detail: e.to_string(),
                    })?;
            view.slice(..bytes.len()).copy_from_slice(bytes);
        }
        staging.unmap();
        self.record(None, |enc, _, _| {
            enc.copy_buffer_to_buffer(&staging, 0, dst, offset, padded)
        })
    }

    /// Reads `bytes` bytes of `src` from `offset` (multiples of 4) after everything recorded
    /// so far has run.
    pub(crate) fn download(
        &self,
        src: &wgpu::Buffer,
        offset: u64,
        bytes: u64,
    ) -> Result<Vec<u8>, KernelError> {
        if bytes == 0 {
            return Ok(Vec::new());
        }
        self.counts.downloads.fetch_add(1, Ordering::Relaxed);
        self.counts
            .download_bytes
            .fetch_add(bytes, Ordering::Relaxed);
        let (staging, _) = self
            .pool
            .take(BufferKind::ReadBack, "ecovla download", bytes);
        let read = || -> Result<Vec<u8>, KernelError> {
            self.record(None, |enc, _, _| {
                enc.copy_buffer_to_buffer(src, offset, &staging, 0, bytes)
            })?;
            self.submit()?;
            let (tx, rx) = std::sync::mpsc::channel();
            staging.map_async(wgpu::MapMode::Read, .., move |r| {
                let _ = tx.send(r);
            });
            self.wait()?;
            let failed = |detail: String| KernelError::Gpu {
                op: "download",
                detail,
            };
            rx.recv()
                .map_err(|_| failed("the map callback was dropped".into()))?
                .map_err(|e| failed(e.to_string()))?;
            let out = staging
                .slice(..bytes)
                .get_mapped_range()
                .map_err(|e| failed(e.to_string()))?
                .to_vec();
            staging.unmap();
            Ok(out)
        };
        let out = read();
        if out.is_err() {
            // Its mapping may be pending or held: not for reuse.
            staging.discard();
        }
        out
    }
}

impl Gpu {
    /// The bind group of `kernel` over the parameter arena and `buffers`, made once per
    /// combination.
    fn bind_group(&self, kernel: &Kernel, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let address = kernel as *const Kernel as usize;
        self.bind_groups.get_or_make(address, buffers, || {
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &self.params,
                    offset: 0,
                    size: wgpu::BufferSize::new(PARAM_SLOT as u64),
                }),
            }];
            for (i, b) in buffers.iter().enumerate() {
                entries.push(wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: b.as_entire_binding(),
                });
            }
            self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.name),
                layout: &kernel.layout,
                entries: &entries,
            })
        })
    }

    /// Records one dispatch of `kernel` over `groups` workgroups, with `buffers` bound in
    /// the kernel's order.
    pub(crate) fn dispatch(
        &self,
        kernel: &Kernel,
        params: &Params,
        buffers: &[&wgpu::Buffer],
        groups: [u32; 3],
    ) -> Result<(), KernelError> {
        if params.bytes().len() > PARAM_SLOT {
            return Err(KernelError::Gpu {
                op: kernel.name,
                detail: format!("{} parameter bytes exceed a slot", params.bytes().len()),
            });
        }
        let max = self.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(KernelError::Gpu {
                op: kernel.name,
                detail: format!(
                    "a grid of {groups:?} workgroups exceeds the adapter's {max} per dimension"
                ),
            });
        }
        if groups.contains(&0) {
            return Ok(());
        }
        let group = self.bind_group(kernel, buffers);
        self.record(Some(params.bytes()), |encoder, _, offset| {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(kernel.name),
                timestamp_writes: None,
            });
            pass.set_pipeline(&kernel.pipeline);
            pass.set_bind_group(0, &group, &[offset]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        })
    }
}
