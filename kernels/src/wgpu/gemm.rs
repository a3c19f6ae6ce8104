//! GEMM and the fused gated MLP on the GPU (`shaders/gemm.wgsl`, `shaders/gated_mlp.wgsl`).
//! The tile loaders both paths share are one source each, appended to every shader that uses
//! them: `tile_x.wgsl` (the x tile, all four), `tile_w.wgsl` (the GEMM's weight tile),
//! `tile_gate_up.wgsl` (the MLP's gate and up tiles).
//!
//! Where the device was opened with subgroup operations ([`Gpu::subgroups`]) both run their
//! subgroup shader (`shaders/gemm_subgroup.wgsl`, `shaders/gated_mlp_subgroup.wgsl`): the
//! same contract, block and variants, with the x values shared between lanes by subgroup
//! shuffles instead of a workgroup tile. They are correct for any power-of-two subgroup
//! size the device picks at run time (the shaders read it), so no size is required of the
//! adapter.
//!
//! Both shaders read their tiles 4 elements at a time where the alignment allows it
//! ([`VecLoads`]: x as `vec4<f32>` where k and x's offset are multiples of 4, the weight
//! 4 elements of a stored row at once where its rows are), and element by element
//! otherwise.

use std::sync::Arc;

use super::kernel::{groups_for, Access, KernelSpec, Params};
use super::{Gpu, GpuIn, GpuIndices, GpuOut, GpuWeight};
use crate::cpu::gemm::GateActivation;
use crate::error::{check_indices, check_len};
use crate::KernelError;

// x, x as vec4 (x's buffer again where VEC_X, else the dummy), w, w as vectors (likewise
// for VEC_W), kept, bias, y.
static GEMM: KernelSpec = KernelSpec {
    name: "gemm",
    source: concat!(
        include_str!("shaders/gemm.wgsl"),
        include_str!("shaders/tile_x.wgsl"),
        include_str!("shaders/tile_w.wgsl"),
    ),
    buffers: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
};

static GEMM_SUBGROUP: KernelSpec = KernelSpec {
    name: "gemm_subgroup",
    source: concat!(
        include_str!("shaders/gemm_subgroup.wgsl"),
        include_str!("shaders/tile_x.wgsl"),
        include_str!("shaders/tile_w.wgsl"),
    ),
    buffers: GEMM.buffers,
};

// x, x as vec4, gate, gate as vectors, up, up as vectors (the vector bindings as GEMM's),
// kept, h.
static GATED_MLP: KernelSpec = KernelSpec {
    name: "gated_mlp",
    source: concat!(
        include_str!("shaders/gated_mlp.wgsl"),
        include_str!("shaders/tile_x.wgsl"),
        include_str!("shaders/tile_gate_up.wgsl"),
    ),
    buffers: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
};

static GATED_MLP_SUBGROUP: KernelSpec = KernelSpec {
    name: "gated_mlp_subgroup",
    source: concat!(
        include_str!("shaders/gated_mlp_subgroup.wgsl"),
        include_str!("shaders/tile_x.wgsl"),
        include_str!("shaders/tile_gate_up.wgsl"),
    ),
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

/// Which tile loads of a GEMM or gated MLP read 4 elements at once (the shaders' `VEC_X`,
/// `VEC_W`): only where every vector the tile reads is aligned and whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct VecLoads {
    /// x as `vec4<f32>`: rows `k` long from element `x_off`, both multiples of 4, so a
    /// vector starting in bounds at a multiple of 4 along a row ends in it.
    x: bool,
    /// The weight as 4-element vectors along its stored rows (k, or n where transposed):
    /// rows `w_cols` long, a multiple of 4 (the tiles start vectors at multiples of 4).
    w: bool,
}

impl VecLoads {
    /// For `m` rows of x, `k` long from element `x_off`, and a weight of `w_rows` stored
    /// rows `w_cols` long. Empty operands stay scalar: a vector binding needs at least one
    /// whole vector in its buffer.
    fn choose(m: usize, k: usize, x_off: usize, w_rows: usize, w_cols: usize) -> VecLoads {
        VecLoads {
            x: m > 0 && k > 0 && k.is_multiple_of(4) && x_off.is_multiple_of(4),
            w: w_rows > 0 && w_cols > 0 && w_cols.is_multiple_of(4),
        }
    }

    /// The variant constants, and the weight's vector type with its decoding (4 elements:
    /// f32 in a `vec4<u32>`, bf16 and f16 in a `vec2<u32>`, the even element in the low
    /// half of a word as `stored.wgsl` has it).
    fn variant(self, dtype_code: u32) -> String {
        let wvec = match dtype_code {
            0 => {
                "alias WVec = vec4<u32>;\n\
                 fn decode4(v: WVec) -> vec4<f32> { return bitcast<vec4<f32>>(v); }\n"
            }
            1 => {
                "alias WVec = vec2<u32>;\n\
                 fn decode4(v: WVec) -> vec4<f32> {\n\
                 return bitcast<vec4<f32>>(vec4<u32>(v.x << 16u, v.x & 0xffff0000u, \
                 v.y << 16u, v.y & 0xffff0000u));\n}\n"
            }
            _ => {
                "alias WVec = vec2<u32>;\n\
                 fn decode4(v: WVec) -> vec4<f32> {\n\
                 return vec4<f32>(unpack2x16float(v.x), unpack2x16float(v.y));\n}\n"
            }
        };
        format!(
            "{}{}{wvec}",
            bool_const("VEC_X", self.x),
            bool_const("VEC_W", self.w)
        )
    }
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
    let vec = VecLoads::choose(m, k, x.offset, w.rows, w.cols);
    let variant = format!(
        "const W_DTYPE: u32 = {}u;\n{}{}{}{path_const}{}",
        w.w.dtype_code(),
        bool_const("TRANSPOSED", w.transposed),
        bool_const("HAS_KEPT", kept.is_some()),
        bool_const("HAS_BIAS", bias.is_some()),
        vec.variant(w.w.dtype_code()),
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
        &[
            &x.buffer,
            if vec.x { &x.buffer } else { &gpu.dummy },
            &w.w.buffer,
            if vec.w { &w.w.buffer } else { &gpu.dummy },
            kept_buf,
            bias_buf,
            &y.buffer,
        ],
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
    let vec = VecLoads::choose(m, k, x.offset, channels, k);
    let variant = format!(
        "const W_DTYPE: u32 = {}u;\n{}const ACT: u32 = {}u;\n{path_const}{}",
        gate.dtype_code(),
        bool_const("HAS_KEPT", kept.is_some()),
        match act {
            GateActivation::Silu => 0,
            GateActivation::GeluTanh => 1,
        },
        vec.variant(gate.dtype_code()),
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
        &[
            &x.buffer,
            if vec.x { &x.buffer } else { &gpu.dummy },
            &gate.buffer,
            if vec.w { &gate.buffer } else { &gpu.dummy },
            &up.buffer,
            if vec.w { &up.buffer } else { &gpu.dummy },
            kept_buf,
            &h.buffer,
        ],
        [groups_for(n, BLOCK), groups_for(m, BLOCK), 1],
    )
}

#[cfg(test)]
mod tests {
    use super::VecLoads;

    fn choose(m: usize, k: usize, x_off: usize, w_rows: usize, w_cols: usize) -> (bool, bool) {
        let v = VecLoads::choose(m, k, x_off, w_rows, w_cols);
        (v.x, v.w)
    }

    #[test]
    fn vector_loads_are_chosen_only_where_aligned_and_whole() {
        // k, x_off and the stored rows all multiples of 4.
        assert_eq!(choose(5, 64, 0, 68, 64), (true, true));
        assert_eq!(choose(5, 64, 128, 68, 64), (true, true));
        // x from an odd element (a row offset of an odd-width tensor): x scalar, w vector.
        assert_eq!(choose(5, 64, 3, 68, 64), (false, true));
        assert_eq!(choose(5, 64, 66, 68, 64), (false, true));
        // k off a multiple of 4: neither x nor a weight whose rows are k long.
        assert_eq!(choose(5, 66, 0, 68, 66), (false, false));
        // A transposed weight's rows are n long: w follows n, x follows k.
        assert_eq!(choose(65, 132, 0, 132, 36), (true, true));
        assert_eq!(choose(65, 132, 0, 132, 37), (true, false));
        assert_eq!(choose(65, 130, 0, 130, 36), (false, true));
        // Empty operands stay scalar.
        assert_eq!(choose(0, 64, 0, 68, 64), (false, true));
        assert_eq!(choose(5, 0, 0, 68, 0), (false, false));
        assert_eq!(choose(5, 64, 0, 0, 64), (true, false));
    }

    #[test]
    fn every_dtype_has_a_vector_type_and_decoder() {
        for (code, ty) in [(0, "vec4<u32>"), (1, "vec2<u32>"), (2, "vec2<u32>")] {
            let v = VecLoads { x: true, w: false }.variant(code);
            assert!(v.contains("const VEC_X: bool = true;"), "{v}");
            assert!(v.contains("const VEC_W: bool = false;"), "{v}");
            assert!(v.contains(&format!("alias WVec = {ty};")), "{v}");
            assert!(v.contains("fn decode4(v: WVec) -> vec4<f32>"), "{v}");
        }
    }
}
