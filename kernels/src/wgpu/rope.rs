//! Rotate-half RoPE on the GPU (`shaders/rope.wgsl`) and the cos/sin table in GPU memory.

use std::sync::Arc;

use super::kernel::{Access, KernelSpec, Params};
use super::norm::flat_grid;
use super::pool::PooledBuffer;
use super::{Gpu, GpuOut};
use crate::cpu::rope::RopeTable;
use crate::error::check_len;
use crate::KernelError;

static ROPE: KernelSpec = KernelSpec {
    name: "rope",
    source: include_str!("shaders/rope.wgsl"),
    buffers: &[Access::ReadWrite, Access::Read],
};

/// A [`RopeTable`] uploaded once: `positions × half` cos values, then as many sin values,
/// in a pooled buffer (a model that builds its table per step allocates nothing).
#[derive(Clone)]
pub(crate) struct GpuRopeTable {
    pub(crate) gpu: Arc<Gpu>,
    buffer: Arc<PooledBuffer>,
    positions: usize,
    half: usize,
}

impl std::fmt::Debug for GpuRopeTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuRopeTable")
            .field("adapter", &self.gpu.entry.name)
            .field("positions", &self.positions)
            .field("half", &self.half)
            .finish()
    }
}

impl GpuRopeTable {
    pub(crate) fn upload(gpu: &Arc<Gpu>, table: &RopeTable) -> Result<GpuRopeTable, KernelError> {
        let (positions, half) = (table.len(), table.head_dim() / 2);
        let mut data = Vec::with_capacity(2 * positions * half);
        for t in 0..positions {
            data.extend_from_slice(table.row(t).0);
        }
        for t in 0..positions {
            data.extend_from_slice(table.row(t).1);
        }
        // Overwritten whole by the upload: no clearing.
        let buffer = gpu.checked_pooled_buffer("ecovla rope table", 4 * data.len() as u64)?;
        gpu.upload(&buffer, 0, bytemuck::cast_slice(&data))?;
        Ok(GpuRopeTable {
            gpu: gpu.clone(),
            buffer: Arc::new(buffer),
            positions,
            half,
        })
    }
}

/// Rotates `x` (`[positions × n_heads · head_dim]`) in place, token `t` by row `t` of the
/// table; finishes `x`.
pub(crate) fn apply_rope(
    gpu: &Arc<Gpu>,
    x: GpuOut<'_>,
    n_heads: usize,
    table: &GpuRopeTable,
) -> Result<(), KernelError> {
    let row = n_heads * 2 * table.half;
    check_len("apply_rope", "x", table.positions * row, x.len)?;
    if row == 0 {
        return Ok(());
    }
    let kernel = gpu.kernel(&ROPE, "")?;
    let pairs = table.positions * n_heads * table.half;
    let params = Params::new()
        .u(pairs)?
        .u(n_heads)?
        .u(table.half)?
        .u(x.offset)?
        .u(0)?
        .u(table.positions * table.half)?
        .u(0)?
        .u(0)?;
    gpu.dispatch(
        &kernel,
        &params,
        &[&x.buffer, &table.buffer],
        flat_grid(gpu, pairs.div_ceil(256)),
    )?;
    x.finish(gpu)
}
