//! ViT patch embedding: `Conv2d(C, D, kernel = stride = p)` as im2col + GEMM.

use crate::cpu::patch_embed::{patch_embed as cpu_patch_embed, PatchGrid, PatchWeight};
use crate::device::{Backend, Device};
use crate::tensor::{View, ViewMut};
use crate::weight::Weight;
use crate::KernelError;

/// `out[n, d] = Σ W[d, c, ky, kx] · patch_n + b[d]` for one `C × H × W` image; `weight` is
/// the Conv2d weight as a `[D, C·p·p]` [`Role::Linear`](crate::Role::Linear) weight,
/// `out` is `[num_patches × D]` (patches in row-major grid order).
pub fn patch_embed(
    device: &Device,
    image: View<'_>,
    grid: &PatchGrid,
    weight: &Weight,
    bias: Option<&Weight>,
    out: ViewMut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "patch_embed";
    match device.backend() {
        Backend::Wgpu(g) => {
            let w = weight.gpu_form(g, OP)?;
            let b = bias.map(|b| b.gpu_form(g, OP)).transpose()?;
            let (img, o) = (image.gpu_f32(g, OP, "image")?, out.gpu_f32(g, OP, "out")?);
            crate::wgpu::patch::patch_embed(g, &img, grid, w, weight.dims(), b, o)
        }
        Backend::Cpu(c) => {
            let w = match weight.cpu_packed(&c.cpu) {
                Some(p) => PatchWeight::Packed(p),
                None => PatchWeight::Stored(weight.cpu_mat(OP)?),
            };
            let b = bias.map(|b| b.cpu_view(OP)).transpose()?;
            let (img, o) = (image.host_f32(OP, "image")?, out.host_f32(OP, "out")?);
            cpu_patch_embed(&c.cpu, img, grid, w, b, o)
        }
    }
}
