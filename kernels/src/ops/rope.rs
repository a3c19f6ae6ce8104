//! Rotary position embedding, rotate-half convention (Llama, Gemma): a [`Rope`] table of
//! cos/sin per position, built once per position list, applied to q and k in place.

use crate::cpu::rope::{apply_rope as cpu_apply_rope, RopeTable};
use crate::device::{Backend, Device};
use crate::tensor::ViewMut;
use crate::wgpu::rope::{self as gpu_rope, GpuRopeTable};
use crate::KernelError;

/// cos/sin of `pos · f_i` for a list of positions, where `device`'s ops read them.
#[derive(Clone, Debug)]
pub struct Rope {
    table: RopeTable,
    /// The table in GPU memory, when it was built for a GPU device.
    gpu: Option<GpuRopeTable>,
}

impl Rope {
    /// `table`, uploaded once when `device` is a GPU.
    fn on_device(device: &Device, table: RopeTable) -> Result<Rope, KernelError> {
        let gpu = match device.backend() {
            Backend::Cpu(_) => None,
            Backend::Wgpu(g) => Some(GpuRopeTable::upload(g, &table)?),
        };
        Ok(Rope { table, gpu })
    }

    /// The table for `positions` with head dimension `head_dim` (even) and base `theta`
    /// (`f_i = θ^(−2i/d)`, the angle `pos · f_i` rounded to f32 as HF forms it).
    pub fn new(
        device: &Device,
        positions: &[i64],
        head_dim: usize,
        theta: f32,
    ) -> Result<Rope, KernelError> {
        Self::on_device(device, RopeTable::new(positions, head_dim, theta)?)
    }

    /// The table for explicit frequencies `f_i` (`head_dim = 2 · inv_freq.len()`).
    pub fn with_inv_freq(
        device: &Device,
        positions: &[i64],
        inv_freq: &[f32],
    ) -> Result<Rope, KernelError> {
        Self::on_device(device, RopeTable::with_inv_freq(positions, inv_freq)?)
    }

    /// The table whose row `i` is row `rows[i]` of this one, for `device` (bit for bit
    /// what [`Rope::new`] gives for those rows' positions, without computing them again).
    pub fn rows(&self, device: &Device, rows: &[usize]) -> Result<Rope, KernelError> {
        Self::on_device(device, self.table.rows(rows)?)
    }

    /// Positions (rows).
    pub fn len(&self) -> usize {
        self.table.len()
    }

    pub fn is_empty(&self) -> bool {
        self.table.is_empty()
    }

    pub fn head_dim(&self) -> usize {
        self.table.head_dim()
    }
}

/// Rotates `x` (`[positions × n_heads · head_dim]`) in place: row `t` uses position `t`.
pub fn apply_rope(
    device: &Device,
    x: ViewMut<'_>,
    n_heads: usize,
    rope: &Rope,
) -> Result<(), KernelError> {
    match device.backend() {
        Backend::Wgpu(g) => {
            let xs = x.gpu_f32(g, "apply_rope", "x")?;
            // A table built for another device is uploaded for this call.
            match &rope.gpu {
                Some(t) if std::sync::Arc::ptr_eq(&t.gpu, g) => {
                    gpu_rope::apply_rope(g, xs, n_heads, t)
                }
                _ => {
                    let t = GpuRopeTable::upload(g, &rope.table)?;
                    gpu_rope::apply_rope(g, xs, n_heads, &t)
                }
            }
        }
        Backend::Cpu(c) => {
            let xs = x.host_f32("apply_rope", "x")?;
            cpu_apply_rope(&c.cpu, xs, n_heads, &rope.table)
        }
    }
}
