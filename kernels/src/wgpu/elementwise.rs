//! Elementwise ops, row moves, the sampler updates and the token cosine on the GPU
//! (`shaders/elementwise.wgsl`, `shaders/gather_rows.wgsl`, `shaders/token_cosine.wgsl`).
//!
//! Each function takes operands already resolved for the GPU, repeats the checks of the
//! CPU kernel it replaces in the same order (so a bad operand is the same
//! [`KernelError`]), records its dispatches and finishes its output. Formulas are written
//! in the CPU kernels' operation order; a GPU compiler may still fuse a multiply and an
//! add, so results agree with the CPU to rounding, not bit for bit.

use super::kernel::{groups_for, Access, KernelSpec, Params};
use super::{Gpu, GpuIn, GpuOut, GpuWeight};
use crate::cpu::activation::Activation;
use crate::error::{check_len, check_rows};
use crate::KernelError;

static ELEMENTWISE: KernelSpec = KernelSpec {
    name: "elementwise",
    source: include_str!("shaders/elementwise.wgsl"),
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
};

static GATHER_ROWS: KernelSpec = KernelSpec {
    name: "gather_rows",
    source: include_str!("shaders/gather_rows.wgsl"),
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
};

static TOKEN_COSINE: KernelSpec = KernelSpec {
    name: "token_cosine",
    source: include_str!("shaders/token_cosine.wgsl"),
    buffers: &[Access::Read, Access::Read, Access::ReadWrite],
};

/// Threads per workgroup of every kernel here.
const WG: usize = 256;

/// A 2-D grid of `groups` workgroups: as wide as the adapter allows, then as many rows of
/// that as needed (the shaders skip the excess of the last row).
fn grid(gpu: &Gpu, groups: usize) -> [u32; 3] {
    if groups == 0 {
        return [0, 1, 1];
    }
    let max = gpu.limits.max_compute_workgroups_per_dimension.max(1) as usize;
    let x = groups.min(max);
    let y = groups.div_ceil(x).min(u32::MAX as usize);
    [x as u32, y as u32, 1]
}

/// What one elementwise pass computes (the shader's `OP`, and its scalars).
#[derive(Clone, Copy)]
enum Map {
    Activate(Activation),
    Scale(f32),
    Fill(f32),
    Add,
    Axpy(f32),
    Copy,
    AddScaled { cols: usize },
    Ddim([f32; 4]),
    Cfg(f32),
    CopyCols { cols: usize, stride: usize },
}

/// Records `o[i] = f(o, a, b)` over the `n` elements of the pass (for `CopyCols`, the `n`
/// elements of `a`).
fn map(
    gpu: &Gpu,
    op: Map,
    n: usize,
    a: Option<&GpuIn>,
    b: Option<&GpuIn>,
    o: (&wgpu::Buffer, usize),
) -> Result<(), KernelError> {
    let (code, act, scalars, cols, stride) = match op {
        Map::Activate(act) => {
            let a = match act {
                Activation::Relu => 0,
                Activation::Silu => 1,
                Activation::GeluErf => 2,
                Activation::GeluTanh => 3,
            };
            (0, a, [0.0; 4], 0, 0)
        }
        Map::Scale(s) => (1, 0, [s, 0.0, 0.0, 0.0], 0, 0),
        Map::Fill(v) => (2, 0, [v, 0.0, 0.0, 0.0], 0, 0),
        Map::Add => (3, 0, [0.0; 4], 0, 0),
        Map::Axpy(alpha) => (4, 0, [alpha, 0.0, 0.0, 0.0], 0, 0),
        Map::Copy => (5, 0, [0.0; 4], 0, 0),
        Map::AddScaled { cols } => (6, 0, [0.0; 4], cols, 0),
        Map::Ddim(c) => (7, 0, c, 0, 0),
        Map::Cfg(s) => (8, 0, [s, 0.0, 0.0, 0.0], 0, 0),
        Map::CopyCols { cols, stride } => (9, 0, [0.0; 4], cols, stride),
    };
    if n == 0 {
        return Ok(());
    }
    let variant = format!("const OP: u32 = {code}u;\nconst ACT: u32 = {act}u;\n");
    let kernel = gpu.kernel(&ELEMENTWISE, &variant)?;
    let params = Params::new()
        .u(n)?
        .u(a.map_or(0, |a| a.offset))?
        .u(b.map_or(0, |b| b.offset))?
        .u(o.1)?
        .u(cols)?
        .u(stride)?
        .u(0)?
        .u(0)?
        .f(scalars[0])
        .f(scalars[1])
        .f(scalars[2])
        .f(scalars[3]);
    let a_buf = a.map_or(&gpu.dummy, |a| &a.buffer);
    let b_buf = b.map_or(&gpu.dummy, |b| &b.buffer);
    gpu.dispatch(
        &kernel,
        &params,
        &[a_buf, b_buf, o.0],
        grid(gpu, groups_for(n, WG) as usize),
    )
}

/// `x = act(x)`.
pub(crate) fn activate(gpu: &Gpu, act: Activation, x: GpuOut<'_>) -> Result<(), KernelError> {
    map(
        gpu,
        Map::Activate(act),
        x.len,
        None,
        None,
        (&x.buffer, x.offset),
    )?;
    x.finish(gpu)
}

/// `x = alpha · x`.
pub(crate) fn scale(gpu: &Gpu, x: GpuOut<'_>, alpha: f32) -> Result<(), KernelError> {
    map(
        gpu,
        Map::Scale(alpha),
        x.len,
        None,
        None,
        (&x.buffer, x.offset),
    )?;
    x.finish(gpu)
}

/// Every element of `x` set to `value`.
pub(crate) fn fill(gpu: &Gpu, x: GpuOut<'_>, value: f32) -> Result<(), KernelError> {
    map(
        gpu,
        Map::Fill(value),
        x.len,
        None,
        None,
        (&x.buffer, x.offset),
    )?;
    x.finish(gpu)
}

/// `x += y` (also `add_values`, whose CPU path is this kernel: its errors name `add`/`y`).
pub(crate) fn add(gpu: &Gpu, x: GpuOut<'_>, y: &GpuIn) -> Result<(), KernelError> {
    check_len("add", "y", x.len, y.len)?;
    map(gpu, Map::Add, x.len, Some(y), None, (&x.buffer, x.offset))?;
    x.finish(gpu)
}

/// `x[r, c] += s[c] · y[r, c]`, `s` one value per column.
pub(crate) fn add_scaled(
    gpu: &Gpu,
    x: GpuOut<'_>,
    y: &GpuIn,
    s: &GpuIn,
) -> Result<(), KernelError> {
    const OP: &str = "add_scaled";
    check_len(OP, "y", x.len, y.len)?;
    let dim = s.len;
    if dim == 0 || !x.len.is_multiple_of(dim) {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!("{} elements are not rows of the {dim} scales", x.len),
        });
    }
    map(
        gpu,
        Map::AddScaled { cols: dim },
        x.len,
        Some(y),
        Some(s),
        (&x.buffer, x.offset),
    )?;
    x.finish(gpu)
}

/// `y += alpha · x`.
pub(crate) fn axpy(gpu: &Gpu, alpha: f32, x: &GpuIn, y: GpuOut<'_>) -> Result<(), KernelError> {
    check_len("axpy", "x", y.len, x.len)?;
    map(
        gpu,
        Map::Axpy(alpha),
        y.len,
        Some(x),
        None,
        (&y.buffer, y.offset),
    )?;
    y.finish(gpu)
}

/// `dst = src` (also `copy_values`, whose CPU path is this kernel).
pub(crate) fn copy(gpu: &Gpu, src: &GpuIn, dst: GpuOut<'_>) -> Result<(), KernelError> {
    check_len("copy", "src", dst.len, src.len)?;
    map(
        gpu,
        Map::Copy,
        dst.len,
        Some(src),
        None,
        (&dst.buffer, dst.offset),
    )?;
    dst.finish(gpu)
}

/// Records the gather of `ids.len()` rows of `cols` from `src` (`src_dtype`, from element
/// `src_off`) into `out`, times `scale` when given; with `scatter` the reverse, row `i` of
/// `src` into row `ids[i]` of `out`. The ids are in range.
#[allow(clippy::too_many_arguments)]
fn gather(
    gpu: &Gpu,
    src: &wgpu::Buffer,
    src_off: usize,
    src_dtype: u32,
    cols: usize,
    ids: &[u32],
    scale: Option<f32>,
    scatter: bool,
    out: &GpuOut<'_>,
) -> Result<(), KernelError> {
    let total = ids.len() * cols;
    if total == 0 {
        return Ok(());
    }
    // Row ids change per step (token ids, kept tokens): uploaded per call, pooled.
    let ids_buf = gpu.checked_pooled_buffer("ecovla row ids", 4 * ids.len() as u64)?;
    gpu.upload(&ids_buf, 0, bytemuck::cast_slice(ids))?;
    let variant = format!(
        "const SRC_DTYPE: u32 = {src_dtype}u;\nconst HAS_SCALE: bool = {};\nconst SCATTER: bool = {scatter};\n",
        scale.is_some()
    );
    let kernel = gpu.kernel(&GATHER_ROWS, &variant)?;
    let params = Params::new()
        .u(ids.len())?
        .u(cols)?
        .u(src_off)?
        .u(out.offset)?
        .f(scale.unwrap_or(1.0))
        .u(0)?
        .u(0)?
        .u(0)?;
    // The shader indexes with 32-bit integers: the last output element must fit.
    Params::new().u(total)?;
    gpu.dispatch(
        &kernel,
        &params,
        &[src, &ids_buf, &out.buffer],
        grid(gpu, groups_for(total, WG) as usize),
    )
}

/// Row `i` of `out` is row `rows[i]` of `src` (both `cols` wide).
pub(crate) fn select_rows(
    gpu: &Gpu,
    src: &GpuIn,
    cols: usize,
    rows: &[usize],
    out: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "select_rows";
    check_len(OP, "out", rows.len() * cols, out.len)?;
    check_rows(OP, rows, src.len, cols, "source")?;
    // Every row is below n, which counts elements of a buffer: it fits 32 bits whenever
    // the buffer's element offsets do (Params checks those).
    let ids: Vec<u32> = rows.iter().map(|&r| r as u32).collect();
    gather(
        gpu,
        &src.buffer,
        src.offset,
        0,
        cols,
        &ids,
        None,
        false,
        &out,
    )?;
    out.finish(gpu)
}

/// Row `rows[i]` of `out` becomes row `i` of `src` (both `cols` wide); other rows keep
/// their values.
pub(crate) fn scatter_rows(
    gpu: &Gpu,
    src: &GpuIn,
    cols: usize,
    rows: &[usize],
    out: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "scatter_rows";
    check_len(OP, "src", rows.len() * cols, src.len)?;
    check_rows(OP, rows, out.len, cols, "output")?;
    // As in select_rows: every row is below n, which counts elements of a buffer.
    let ids: Vec<u32> = rows.iter().map(|&r| r as u32).collect();
    gather(
        gpu,
        &src.buffer,
        src.offset,
        0,
        cols,
        &ids,
        None,
        true,
        &out,
    )?;
    out.finish(gpu)
}

/// Row `r` of `out` is row `r` of every part side by side; `parts` are `(data, cols)`.
pub(crate) fn concat_cols(
    gpu: &Gpu,
    parts: &[(GpuIn, usize)],
    out: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "concat_cols";
    let width: usize = parts.iter().map(|p| p.1).sum();
    if width == 0 {
        return Err(KernelError::Shape {
            op: OP,
            detail: "no columns to concatenate".into(),
        });
    }
    let rows = out.len / width;
    check_len(OP, "out", rows * width, out.len)?;
    for (data, cols) in parts {
        check_len(OP, "part", rows * cols, data.len)?;
    }
    let mut c0 = 0;
    for (data, cols) in parts {
        if *cols > 0 {
            map(
                gpu,
                Map::CopyCols {
                    cols: *cols,
                    stride: width,
                },
                rows * cols,
                Some(data),
                None,
                (&out.buffer, out.offset + c0),
            )?;
        }
        c0 += cols;
    }
    out.finish(gpu)
}

/// Row `i` of `out` is row `ids[i]` of `table` (`cols` wide, its stored dtype) as f32,
/// times `scale` when given; an id outside the table is an error.
pub(crate) fn embedding(
    gpu: &Gpu,
    table: &GpuWeight,
    cols: usize,
    ids: &[i64],
    scale: Option<f32>,
    out: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "embedding";
    if cols == 0 {
        return Err(KernelError::Shape {
            op: OP,
            detail: "the table has no columns".into(),
        });
    }
    let rows = table.len / cols;
    check_len(OP, "out", ids.len() * cols, out.len)?;
    let mut rows32 = Vec::with_capacity(ids.len());
    for &id in ids {
        if id < 0 || id as usize >= rows {
            return Err(KernelError::IndexOutOfRange {
                op: OP,
                index: id.clamp(0, u32::MAX as i64) as u32,
                dim: rows,
            });
        }
        rows32.push(u32::try_from(id).map_err(|_| KernelError::Gpu {
            op: OP,
            detail: format!("row {id} does not fit the kernels' 32-bit indices"),
        })?);
    }
    gather(
        gpu,
        &table.buffer,
        0,
        table.dtype_code(),
        cols,
        &rows32,
        scale,
        false,
        &out,
    )?;
    out.finish(gpu)
}

/// One DDIM step (η = 0) in place; `c` = `[sqrt(1/ᾱ_t), sqrt(1/ᾱ_t − 1), sqrt(ᾱ_prev),
/// sqrt(1 − ᾱ_prev)]`.
pub(crate) fn ddim_step(
    gpu: &Gpu,
    c: [f32; 4],
    eps: &GpuIn,
    x: GpuOut<'_>,
) -> Result<(), KernelError> {
    check_len("ddim_step", "eps", x.len, eps.len)?;
    map(
        gpu,
        Map::Ddim(c),
        x.len,
        Some(eps),
        None,
        (&x.buffer, x.offset),
    )?;
    x.finish(gpu)
}

/// `out = uncond + scale · (cond − uncond)`.
pub(crate) fn cfg_combine(
    gpu: &Gpu,
    scale: f32,
    cond: &GpuIn,
    uncond: &GpuIn,
    out: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "cfg_combine";
    check_len(OP, "cond", out.len, cond.len)?;
    check_len(OP, "uncond", out.len, uncond.len)?;
    map(
        gpu,
        Map::Cfg(scale),
        out.len,
        Some(cond),
        Some(uncond),
        (&out.buffer, out.offset),
    )?;
    out.finish(gpu)
}

/// The cosine of every token (row) of `a` with the same token of `b` (`dim` columns) into
/// `out` (one value per token), and their mean.
///
/// The per-token values are computed on the GPU and read back (4 bytes a token; one
/// transfer either way), so the mean is formed on the host in f64 exactly as the CPU
/// kernel forms it from its values.
pub(crate) fn token_cosine(
    gpu: &Gpu,
    a: &GpuIn,
    b: &GpuIn,
    dim: usize,
    out: GpuOut<'_>,
) -> Result<f32, KernelError> {
    const OP: &str = "token_cosine";
    let n = out.len;
    if n == 0 || dim == 0 {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!("need at least one token and dim > 0, got {n} tokens of dim {dim}"),
        });
    }
    check_len(OP, "a", n * dim, a.len)?;
    check_len(OP, "b", n * dim, b.len)?;
    let kernel = gpu.kernel(&TOKEN_COSINE, "")?;
    let params = Params::new()
        .u(n)?
        .u(dim)?
        .u(a.offset)?
        .u(b.offset)?
        .u(out.offset)?
        .u(0)?
        .u(0)?
        .u(0)?;
    // The shader's row starts (t · dim) are 32-bit.
    Params::new().u(n * dim)?;
    gpu.dispatch(
        &kernel,
        &params,
        &[&a.buffer, &b.buffer, &out.buffer],
        grid(gpu, n),
    )?;
    let bytes = gpu.download(&out.buffer, 4 * out.offset as u64, 4 * n as u64)?;
    let values: Vec<f32> = bytemuck::pod_collect_to_vec(&bytes);
    let mean = (values.iter().map(|&v| v as f64).sum::<f64>() / n as f64) as f32;
    out.finish(gpu)?;
    Ok(mean)
}
