//! Reductions EAP reads: the channel energies (`shaders/channel_energy.wgsl`).

use super::kernel::{groups_for, Access, KernelSpec, Params};
use super::{Gpu, GpuIn, GpuOut};
use crate::error::check_len;
use crate::KernelError;

static CHANNEL_ENERGY: KernelSpec = KernelSpec {
    name: "channel_energy",
    source: include_str!("shaders/channel_energy.wgsl"),
    buffers: &[Access::Read, Access::ReadWrite],
};

/// `out[c] += Σ_j x[j, c]²` over the `rows` rows of `x` (`cols` columns); the caller
/// finishes `out`.
pub(crate) fn channel_energy(
    gpu: &Gpu,
    x: &GpuIn,
    rows: usize,
    out: &GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "channel_energy";
    let cols = out.len;
    check_len(OP, "x", rows * cols, x.len)?;
    let kernel = gpu.kernel(&CHANNEL_ENERGY, "")?;
    let params = Params::new().u(rows)?.u(cols)?.u(x.offset)?.u(out.offset)?;
    gpu.dispatch(
        &kernel,
        &params,
        &[&x.buffer, &out.buffer],
        [groups_for(cols, 64), 1, 1],
    )
}
