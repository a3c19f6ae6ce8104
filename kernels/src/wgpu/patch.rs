//! The ViT patch embedding on the GPU (`shaders/patch_embed.wgsl`): a GEMM whose left
//! operand is gathered from the image while its tile is loaded, so no im2col copy is made.

use std::sync::Arc;

use super::kernel::{groups_for, Access, KernelSpec, Params};
use super::{Gpu, GpuIn, GpuOut, GpuWeight};
use crate::cpu::patch_embed::PatchGrid;
use crate::error::check_len;
use crate::KernelError;

static PATCH_EMBED: KernelSpec = KernelSpec {
    name: "patch_embed",
    source: include_str!("shaders/patch_embed.wgsl"),
    buffers: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};

/// Rows and columns of one workgroup's output block (the shader's `BM`, `BN`).
const BLOCK: usize = 64;

/// `out[n, d] = Σ W[d, c, ky, kx] · patch_n + b[d]` for one `C × H × W` image; `weight` is
/// `dims = (D, C·p·p)` row-major in its stored dtype. The checks and their errors are the
/// CPU kernel's, in its order; finishes `out`.
pub(crate) fn patch_embed(
    gpu: &Arc<Gpu>,
    image: &GpuIn,
    g: &PatchGrid,
    weight: &GpuWeight,
    dims: (usize, usize),
    bias: Option<&GpuWeight>,
    out: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "patch_embed";
    let (rows, cols) = dims;
    if g.channels == 0 || g.patch == 0 || g.height < g.patch || g.width < g.patch {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!("need channels ≥ 1 and an image of at least one patch, got {g:?}"),
        });
    }
    if cols != g.patch_len() {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!(
                "weight has {} columns, a {}-channel {}×{} patch has {}",
                cols,
                g.channels,
                g.patch,
                g.patch,
                g.patch_len()
            ),
        });
    }
    check_len(OP, "out", g.num_patches() * rows, out.len)?;
    if let Some(b) = bias {
        check_len(OP, "bias", rows, b.len)?;
    }
    // The CPU kernel checks the image while rearranging it into patches, under that name.
    check_len(
        "im2col_patches",
        "image",
        g.channels * g.height * g.width,
        image.len,
    )?;
    let variant = format!(
        "const W_DTYPE: u32 = {}u;\nconst HAS_BIAS: bool = {};\nconst B_DTYPE: u32 = {}u;\n",
        weight.dtype_code(),
        bias.is_some(),
        bias.map_or(0, GpuWeight::dtype_code),
    );
    let kernel = gpu.kernel(&PATCH_EMBED, &variant)?;
    let (m, n) = (g.num_patches(), rows);
    let params = Params::new()
        .u(m)?
        .u(n)?
        .u(cols)?
        .u(image.offset)?
        .u(out.offset)?
        .u(g.grid().1)?
        .u(g.patch)?
        .u(g.height)?
        .u(g.width)?
        .u(0)?
        .u(0)?
        .u(0)?;
    let bias_buf = bias.map_or(&gpu.dummy, |b| &b.buffer);
    gpu.dispatch(
        &kernel,
        &params,
        &[&image.buffer, &weight.buffer, bias_buf, &out.buffer],
        [groups_for(n, BLOCK), groups_for(m, BLOCK), 1],
    )?;
    out.finish(gpu)
}
