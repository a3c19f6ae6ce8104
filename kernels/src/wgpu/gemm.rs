//! GEMM and the fused gated MLP on the GPU (`shaders/gemm.wgsl`, `shaders/gated_mlp.wgsl`).
//!
//! Where the device was opened with subgroup operations ([`Gpu::subgroups`]) both run their
//! subgroup shader (`shaders/gemm_subgroup.wgsl`, `shaders/gated_mlp_subgroup.wgsl`): the
//! same contract, block and variants, with the x values shared between lanes by subgroup
//! shuffles instead of a workgroup tile. They are correct for any power-of-two subgroup
//! size the device picks at run time (the shaders read it), so no size is required of the
//! adapter.

use std::sync::Arc;

use super::kernel::{groups_for, Access, KernelSpec, Params};
use super::{Gpu, GpuIn, GpuIndices, GpuOut, GpuWeight};
use crate::cpu::gemm::GateActivation;
use crate::error::{check_indices, check_len};
use crate::KernelError;

static GEMM: KernelSpec = KernelSpec {
    name: "gemm",
    source: include_str!("shaders/gemm.wgsl"),
    buffers: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
};

static GEMM_SUBGROUP: KernelSpec = KernelSpec {
    name: "gemm_subgroup",
    source: include_str!("shaders/gemm_subgroup.wgsl"),
    buffers: GEMM.buffers,
};

static GATED_MLP: KernelSpec = KernelSpec {
    name: "gated_mlp",
    source: include_str!("shaders/gated_mlp.wgsl"),
    buffers: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
};

static GATED_MLP_SUBGROUP: KernelSpec = KernelSpec {
    name: "gated_mlp_subgroup",
    source: include_str!("shaders/gated_mlp_subgroup.wgsl"),
    buffers: GATED_MLP.buffers,
};

/// Rows and columns of one workgroup's output block (the shaders' `BM`, `BN`).
const BLOCK: usize = 64;

/// A GEMM weight on the GPU, `rows × cols` as stored, and whether it is stored transposed.
pub(crate) struct GemmWeight<'a> {
    pub(crate) w: &'a GpuWeight,
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) transposed: bool,
}

/// The kept indices of a pruned op: the host copy (checked here) and the device buffer.
pub(crate) struct Kept<'a> {
    pub(crate) host: &'a [u32],
    pub(crate) device: &'a GpuIndices,
}

/// Which shader a GEMM or gated MLP runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Path {
    /// Workgroup-shared x and weight tiles (`gemm.wgsl`, `gated_mlp.wgsl`), on every
    /// device.
    Shared,
    /// x shared through subgroup shuffles (the `_subgroup` shaders), on a device opened
    /// with subgroup operations.
    Subgroup,
    /// The subgroup shader's path for partial subgroups, taken whatever the subgroups
    /// (tests: no adapter at hand runs partial subgroups on demand).
    #[cfg(test)]
    SubgroupPartial,
}

#[cfg(test)]
thread_local! {
    static FORCED: std::cell::Cell<Option<Path>> = const { std::cell::Cell::new(None) };
}

/// Runs `f` with this thread's GEMMs and gated MLPs on `path` (the tests' knob). The
/// subgroup paths need a device opened with subgroup operations
/// (`AdapterEntry::subgroups`), whatever `ECOVLA_WGPU_SUBGROUPS` says.
#[cfg(test)]
pub(crate) fn with_path<R>(path: Path, f: impl FnOnce() -> R) -> R {
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            FORCED.with(|c| c.set(None));
        }
    }
    FORCED.with(|c| c.set(Some(path)));
    let _reset = Reset;
    f()
}

/// The path of a GEMM or gated MLP on `gpu`.
fn path(gpu: &Gpu, op: &'static str) -> Result<Path, KernelError> {
    #[cfg(test)]
    if let Some(path) = FORCED.with(std::cell::Cell::get) {
        if path != Path::Shared && !gpu.entry.subgroups {
            return Err(KernelError::Gpu {
                op,
                detail: format!("{} was opened without subgroup operations", gpu.entry.name),
            });
        }
        return Ok(path);
    }
    let _ = op;
    Ok(if gpu.subgroups {
        Path::Subgroup
    } else {
        Path::Shared
    })
}

/// The shader of `path` (`shared` or `subgroup`) and the variant constant the subgroup
/// shader takes besides the others.
fn shader(
    path: Path,
    shared: &'static KernelSpec,
    subgroup: &'static KernelSpec,
) -> (&'static KernelSpec, String) {
    match path {
        Path::Shared => (shared, String::new()),
        Path::Subgroup => (subgroup, bool_const("FORCE_PARTIAL", false)),
        #[cfg(test)]
        Path::SubgroupPartial => (subgroup, bool_const("FORCE_PARTIAL", true)),
    }
}

fn bool_const(name: &str, v: bool) -> String {
    format!("const {name}: bool = {v};\n")
}

/// `y[m × n] = x[m × k] · Wᵀ (+ bias)`, the CPU `gemm`'s contract (see `ops::linear`).
pub(crate) fn linear(
    gpu: &Arc<Gpu>,
    x: &GpuIn,
    m: usize,
    w: GemmWeight<'_>,
    bias: Option<&GpuWeight>,
    kept: Option<Kept<'_>>,
    y: GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "linear";
    let (k, n, full_n) = match (w.transposed, &kept) {
        (false, None) => (w.cols, w.rows, w.rows),
        (false, Some(kept)) => {
            check_indices(OP, kept.host, w.rows)?;
            (w.cols, kept.host.len(), w.rows)
        }
        (true, None) => (w.rows, w.cols, w.cols),
        (true, Some(kept)) => {
            check_indices(OP, kept.host, w.rows)?;
            (kept.host.len(), w.cols, w.cols)
        }
    };
    check_len(OP, "x", m * k, x.len)?;
    check_len(OP, "y", m * n, y.len)?;
    if let Some(b) = bias {
        check_len(OP, "bias", full_n, b.len)?;
    }
    let (spec, path_const) = shader(path(gpu, OP)?, &GEMM, &GEMM_SUBGROUP);
    let variant = format!(
        "const W_DTYPE: u32 = {}u;\n{}{}{}{path_const}",
        w.w.dtype_code(),
        bool_const("TRANSPOSED", w.transposed),
        bool_const("HAS_KEPT", kept.is_some()),
        bool_const("HAS_BIAS", bias.is_some()),
    );
    let kernel = gpu.kernel(spec, &variant)?;
    let params = Params::new()
        .u(m)?
        .u(n)?
        .u(k)?
        .u(x.offset)?
        .u(y.offset)?
        .u(w.cols)?
        .u(0)?
        .u(0)?;
    let kept_buf = kept.as_ref().map_or(&gpu.dummy, |k| &k.device.buffer);
    let bias_buf = bias.map_or(&gpu.dummy, |b| &b.buffer);
    gpu.dispatch(
        &kernel,
        &params,
        &[&x.buffer, &w.w.buffer, kept_buf, bias_buf, &y.buffer],
        [groups_for(n, BLOCK), groups_for(m, BLOCK), 1],
    )?;
    y.finish(gpu)
}

/// `h[m × c'] = act(x · gateᵀ) ⊙ (x · upᵀ)` over the kept channels, overwriting `h`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gated_mlp(
    gpu: &Arc<Gpu>,
    x: &GpuIn,
    m: usize,
    gate: &GpuWeight,
    up: &GpuWeight,
    (channels, k): (usize, usize),
    kept: Option<Kept<'_>>,
    act: GateActivation,
    h: &GpuOut<'_>,
) -> Result<(), KernelError> {
    const OP: &str = "gated_mlp";
    let n = match &kept {
        Some(kept) => {
            check_indices(OP, kept.host, channels)?;
            kept.host.len()
        }
        None => channels,
    };
    check_len(OP, "x", m * k, x.len)?;
    check_len(OP, "h", m * n, h.len)?;
    if gate.dtype != up.dtype {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!(
                "gate is {} but up is {} (one dtype for both)",
                gate.dtype.name(),
                up.dtype.name()
            ),
        });
    }
    let (spec, path_const) = shader(path(gpu, OP)?, &GATED_MLP, &GATED_MLP_SUBGROUP);
    let variant = format!(
        "const W_DTYPE: u32 = {}u;\n{}const ACT: u32 = {}u;\n{path_const}",
        gate.dtype_code(),
        bool_const("HAS_KEPT", kept.is_some()),
        match act {
            GateActivation::Silu => 0,
            GateActivation::GeluTanh => 1,
        }
    );
    let kernel = gpu.kernel(spec, &variant)?;
    let params = Params::new()
        .u(m)?
        .u(n)?
        .u(k)?
        .u(x.offset)?
        .u(h.offset)?
        .u(0)?
        .u(0)?
        .u(0)?;
    let kept_buf = kept.as_ref().map_or(&gpu.dummy, |k| &k.device.buffer);
    gpu.dispatch(
        &kernel,
        &params,
        &[&x.buffer, &gate.buffer, &up.buffer, kept_buf, &h.buffer],
        [groups_for(n, BLOCK), groups_for(m, BLOCK), 1],
    )
}
