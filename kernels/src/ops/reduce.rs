//! The reductions EAP reads back: channel energies and the trigger's token cosine.

use crate::cpu::reduce::{channel_energy as cpu_channel_energy, token_cosine as cpu_token_cosine};
use crate::device::{Backend, Device};
use crate::tensor::{Tensor, View, ViewMut};
use crate::KernelError;

/// `out[k] += Σ_j x[j, k]²` over the rows of `x` (`out` has `x`'s column count).
pub fn channel_energy(device: &Device, x: View<'_>, out: ViewMut<'_>) -> Result<(), KernelError> {
    const OP: &str = "channel_energy";
    match device.backend() {
        Backend::Wgpu(g) => {
            let rows = x.row_count();
            let (xs, os) = (x.gpu_f32(g, OP, "x")?, out.gpu_f32(g, OP, "out")?);
            crate::wgpu::channel_energy(g, &xs, rows, &os)?;
            os.finish(g)
        }
        Backend::Cpu(c) => {
            let (xs, os) = (x.host_f32(OP, "x")?, out.host_f32(OP, "out")?);
            cpu_channel_energy(&c.cpu, xs, os)
        }
    }
}

/// The mean over tokens (rows) of the cosine similarity between `a` and `b` (both
/// `N × dim`); `scratch` holds the `N` per-token values afterwards. Zero vectors: both
/// zero → 1, one zero → 0. `N = 0` is an error.
pub fn token_cosine(
    device: &Device,
    a: View<'_>,
    b: View<'_>,
    scratch: &mut Tensor,
) -> Result<f32, KernelError> {
    const OP: &str = "token_cosine";
    let (n, dim) = a.shape();
    scratch.resize(device, &[n])?;
    match device.backend() {
        Backend::Wgpu(g) => {
            let (asl, bsl) = (a.gpu_f32(g, OP, "a")?, b.gpu_f32(g, OP, "b")?);
            let out = scratch.view_mut().gpu_f32(g, OP, "scratch")?;
            crate::wgpu::elementwise::token_cosine(g, &asl, &bsl, dim, out)
        }
        Backend::Cpu(c) => {
            let (asl, bsl) = (a.host_f32(OP, "a")?, b.host_f32(OP, "b")?);
            let out = scratch.view_mut().host_f32(OP, "scratch")?;
            cpu_token_cosine(&c.cpu, asl, bsl, dim, out)
        }
    }
}
