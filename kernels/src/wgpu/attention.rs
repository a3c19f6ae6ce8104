//! Attention on the GPU (`shaders/attention.wgsl`, `shaders/attention_received.wgsl`): the
//! CPU kernel's contract (`crate::cpu::attention`) — head layouts, masks, padding, an
//! all-zero row for a query with no admissible key, the EAP energy of the output and
//! FastV's received attention — with the keys of an optional prefix cache ([`GpuKv`]) read
//! in place before the call's own keys.
//!
//! One workgroup serves a block of (query, head) rows of one GQA group — the present query
//! heads that read one kv head, all of them for MQA — so each key/value tile is loaded once
//! for the group; the row layout and the split of a group too wide for one workgroup are
//! stated in the shader, the tile sizes at [`tiles`].
//!
//! Every operand check of the CPU kernel is made here, in the same order and with the same
//! errors, before anything is dispatched.

use std::sync::Arc;

use super::kernel::{Access, Kernel, KernelSpec, Params};
use super::{channel_energy, Gpu, GpuIn, GpuOut, GpuTensor};
use crate::cpu::attention::{AttentionParams, HeadLayout, Mask};
use crate::error::check_len;
use crate::KernelError;

static ATTENTION: KernelSpec = KernelSpec {
    name: "attention",
    source: include_str!("shaders/attention.wgsl"),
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

static RECEIVED: KernelSpec = KernelSpec {
    name: "attention_received",
    source: include_str!("shaders/attention_received.wgsl"),
    buffers: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};

/// Threads of one workgroup of `attention_received.wgsl` (its `WG`).
const RECEIVED_WG: usize = 64;

/// Keys and values of a prefix cache on the GPU: copies of `k` and `v` in their
/// token-major layout (`[sk × (n_kv · d)]`), read in place by every call.
#[derive(Clone)]
pub(crate) struct GpuKv {
    k: GpuTensor,
    v: GpuTensor,
    n_kv: usize,
    d: usize,
    sk: usize,
}

impl std::fmt::Debug for GpuKv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuKv")
            .field("n_kv", &self.n_kv)
            .field("d", &self.d)
            .field("sk", &self.sk)
            .finish()
    }
}

/// A device copy of `len` elements of `x`.
fn copy_of(gpu: &Arc<Gpu>, x: &GpuIn) -> Result<GpuTensor, KernelError> {
    let t = GpuTensor::zeros(gpu, x.len)?;
    if x.len > 0 {
        gpu.record(None, |enc, _, _| {
            enc.copy_buffer_to_buffer(
                &x.buffer,
                4 * x.offset as u64,
                &t.buffer,
                0,
                4 * x.len as u64,
            )
        })?;
    }
    Ok(t)
}

impl GpuKv {
    /// Keeps copies of `sk` keys and values (`[sk × (n_kv_heads · head_dim)]` each), with
    /// the checks of the CPU's `PackedKv::pack`.
    pub(crate) fn pack(
        gpu: &Arc<Gpu>,
        n_kv_heads: usize,
        head_dim: usize,
        k: &GpuIn,
        v: &GpuIn,
        sk: usize,
    ) -> Result<GpuKv, KernelError> {
        const OP: &str = "PackedKv::pack";
        HeadLayout::dense(n_kv_heads, n_kv_heads, head_dim).validate()?;
        let stride = n_kv_heads * head_dim;
        check_len(OP, "k", sk * stride, k.len)?;
        check_len(OP, "v", sk * stride, v.len)?;
        Ok(GpuKv {
            k: copy_of(gpu, k)?,
            v: copy_of(gpu, v)?,
            n_kv: n_kv_heads,
            d: head_dim,
            sk,
        })
    }

    /// Keys held.
    pub(crate) fn tokens(&self) -> usize {
        self.sk
    }

    /// That a call on `gpu` with `layout` can read it.
    fn check(
        &self,
        op: &'static str,
        gpu: &Arc<Gpu>,
        layout: &HeadLayout<'_>,
    ) -> Result<(), KernelError> {
        let detail = if !Arc::ptr_eq(&self.k.gpu, gpu) {
            "keys packed for another GPU device".to_string()
        } else if (self.n_kv, self.d) != (layout.n_kv_present(), layout.head_dim) {
            format!(
                "keys packed with {} kv heads of {}, the call has {} of {}",
                self.n_kv,
                self.d,
                layout.n_kv_present(),
                layout.head_dim
            )
        } else {
            return Ok(());
        };
        Err(KernelError::Shape { op, detail })
    }
}

/// The operands of one call on the GPU (`sq` = rows of `q`, `sk` = the call's own keys).
pub(crate) struct Operands<'a> {
    pub(crate) q: GpuIn,
    pub(crate) k: GpuIn,
    pub(crate) v: GpuIn,
    pub(crate) out: GpuOut<'a>,
    pub(crate) energy: Option<GpuOut<'a>>,
    /// The query rows and the output of the received attention (one row of keys each).
    pub(crate) received: Option<(&'a [usize], GpuOut<'a>)>,
    pub(crate) sq: usize,
    pub(crate) sk: usize,
}

/// Bytes of workgroup memory `attention.wgsl` holds with `rows` (query, head) rows and `bk`
/// keys per tile of `d`-wide heads: the rows' queries, one key/value tile, and three
/// `rows × (bk + 1)` score arrays.
pub(crate) fn workgroup_bytes(d: usize, rows: usize, bk: usize) -> usize {
    4 * ((rows + bk) * (d + 1) + 3 * rows * (bk + 1))
}

/// `(rows, keys)` per workgroup for `d`-wide heads within `limit` bytes of workgroup
/// memory: the largest of [`TILE_CHOICES`] that fits, its rows cut to the `rows` a call has
/// at most in one group (queries × the widest group's heads), so that a short call (a
/// decode step) does not hold dead rows. A workgroup holds one kv head's rows, whatever
/// mix of queries and heads they are, so the memory is that of `rows` rows either way.
pub(crate) fn tiles(d: usize, rows: usize, limit: usize) -> Option<(usize, usize)> {
    #[cfg(test)]
    let forced = KNOBS.with(std::cell::Cell::get).tiles;
    #[cfg(not(test))]
    let forced = None;
    let (r, bk) = forced.or_else(|| {
        TILE_CHOICES
            .into_iter()
            .find(|&(r, bk)| workgroup_bytes(d, r, bk) <= limit)
    })?;
    Some((r.min(rows.max(1)), bk))
}

/// The `(rows, BK)` tiles, largest first. At most 16 rows: 128 threads, within the
/// portable limit of 256 invocations per workgroup the device is opened with.
pub(crate) const TILE_CHOICES: [(usize, usize); 9] = [
    (16, 32),
    (16, 16),
    (8, 16),
    (8, 8),
    (4, 8),
    (4, 4),
    (2, 4),
    (1, 4),
    (1, 1),
];

/// What a test can force on the calls of its thread: the tiles (every choice runs on any
/// adapter whose limit fits the test's head_dim; rows fewer than a group's heads split the
/// group over several workgroups), and fewer workgroups per dispatch (the split of a long
/// grid, without a long grid).
#[cfg(test)]
#[derive(Clone, Copy, Default)]
pub(crate) struct Knobs {
    pub(crate) tiles: Option<(usize, usize)>,
    pub(crate) per_dispatch: Option<usize>,
}

#[cfg(test)]
thread_local! {
    static KNOBS: std::cell::Cell<Knobs> = const {
        std::cell::Cell::new(Knobs { tiles: None, per_dispatch: None })
    };
}

/// Runs `f` with `knobs` in force (tests).
#[cfg(test)]
pub(crate) fn with_knobs<R>(knobs: Knobs, f: impl FnOnce() -> R) -> R {
    KNOBS.with(|k| k.set(knobs));
    let r = f();
    KNOBS.with(|k| k.set(Knobs::default()));
    r
}

/// Workgroups one dispatch may span in x.
fn per_dispatch(gpu: &Gpu) -> usize {
    #[cfg(test)]
    if let Some(n) = KNOBS.with(std::cell::Cell::get).per_dispatch {
        return n;
    }
    gpu.limits.max_compute_workgroups_per_dimension as usize
}

fn mask_code(mask: &Mask<'_>) -> u32 {
    match mask {
        Mask::Full => 0,
        Mask::Causal { .. } => 1,
        Mask::Block { .. } => 2,
    }
}

/// `out = softmax(scale · q kᵀ + mask) v` per present head over the keys of `prefix`
/// (when given) followed by the call's own; the CPU kernel's contract and checks (`op`
/// names the caller in the errors). Finishes every output.
pub(crate) fn attention(
    gpu: &Arc<Gpu>,
    op: &'static str,
    params: &AttentionParams<'_>,
    prefix: Option<&GpuKv>,
    o: Operands<'_>,
) -> Result<(), KernelError> {
    let layout = &params.layout;
    layout.validate()?;
    if let Some(pre) = prefix {
        pre.check(op, gpu, layout)?;
    }
    let d = layout.head_dim;
    let n_q = layout.n_q_present();
    let kv_stride = layout.n_kv_present() * d;
    let (sq, own) = (o.sq, o.sk);
    check_len(op, "k", own * kv_stride, o.k.len)?;
    check_len(op, "v", own * kv_stride, o.v.len)?;
    let sp = prefix.map_or(0, GpuKv::tokens);
    let sk = sp + own;
    let q_stride = n_q * d;
    check_len(op, "q", sq * q_stride, o.q.len)?;
    check_len(op, "out", sq * q_stride, o.out.len)?;
    if let Mask::Block { q_groups, k_groups } = params.mask {
        check_len(op, "q_groups", sq, q_groups.len())?;
        check_len(op, "k_groups", sk, k_groups.len())?;
    }
    if let Some(kv) = params.key_valid {
        check_len(op, "key_valid", sk, kv.len())?;
    }
    if let Some(e) = &o.energy {
        check_len(op, "energy", q_stride, e.len)?;
    }
    if let Some((queries, r)) = &o.received {
        check_len(op, "received", queries.len() * sk, r.len)?;
        if let Some(&query) = queries.iter().find(|&&i| i >= sq) {
            return Err(KernelError::Shape {
                op,
                detail: format!("received attention of query {query} of {sq}"),
            });
        }
    }
    let scale = params.scale.unwrap_or(1.0 / (d as f32).sqrt());
    if !scale.is_finite() {
        return Err(KernelError::Shape {
            op,
            detail: format!("scale must be finite, got {scale}"),
        });
    }
    if q_stride == 0 || sq == 0 {
        return Ok(());
    }
    // The grid's head groups: each run of present heads that read one kv slot, as
    // (first, count). The slots ascend with the present heads (their original indices
    // ascend), so a kv head's query heads are one run; pruning may leave runs of different
    // lengths, and none for a kv head whose query heads are all gone.
    let slots: Vec<u32> = (0..n_q).map(|p| layout.kv_slot(p) as u32).collect();
    let mut groups: Vec<[u32; 2]> = Vec::new();
    for (p, &slot) in slots.iter().enumerate() {
        match groups.last_mut() {
            Some(g) if slots[g[0] as usize] == slot => g[1] += 1,
            _ => groups.push([p as u32, 1]),
        }
    }
    let widest = groups.iter().map(|g| g[1] as usize).max().unwrap_or(0);
    let limit = gpu.limits.max_compute_workgroup_storage_size as usize;
    let Some((rows, bk)) = tiles(d, sq * widest, limit) else {
        return Err(KernelError::Gpu {
            op,
            detail: format!(
                "head_dim {d} needs more workgroup memory than the adapter's {limit} bytes"
            ),
        });
    };
    // The shader numbers a group's (query, head) rows in u32, past the last by a block.
    if u32::try_from(sq * widest + rows).is_err() {
        return Err(KernelError::Gpu {
            op,
            detail: format!("{sq} queries × {widest} heads exceed the kernel's 32-bit rows"),
        });
    }

    // The host side of the masks and the grid: kv slots of the present heads, key
    // validity, query and key groups, head groups.
    let mut info = slots;
    let valid_off = info.len();
    if let Some(kv) = params.key_valid {
        info.extend(kv.iter().map(|&b| u32::from(b)));
    }
    let qg_off = info.len();
    let mut kg_off = qg_off;
    if let Mask::Block { q_groups, k_groups } = params.mask {
        info.extend_from_slice(q_groups);
        kg_off = info.len();
        info.extend_from_slice(k_groups);
    }
    let group_off = info.len();
    info.extend(groups.iter().flatten());
    // The same for every step of a pattern: uploaded once, then shared.
    let info = GpuIn::region(&gpu.constant_table(&info)?, 0, info.len());
    // Keys `j ≤ offset + i` with `j < sk`: an offset past `sk` admits every key.
    let causal = match params.mask {
        Mask::Causal { offset } => offset.min(sk),
        _ => 0,
    };
    let flags = format!(
        "const D: u32 = {d}u;\nconst MASK: u32 = {}u;\nconst HAS_VALID: bool = {};\n",
        mask_code(&params.mask),
        params.key_valid.is_some()
    );
    let (pk, pv) = prefix.map_or((&gpu.dummy, &gpu.dummy), |p| (&p.k.buffer, &p.v.buffer));

    let kernel = gpu.kernel(
        &ATTENTION,
        &format!("{flags}const ROWS: u32 = {rows}u;\nconst BK: u32 = {bk}u;\n"),
    )?;
    // x: blocks of `rows` rows of the widest group (a narrower group's blocks run out sooner);
    // y: the head groups.
    let blocks = (sq * widest).div_ceil(rows);
    let per_dispatch = per_dispatch(gpu);
    let heads = u32::try_from(n_q).unwrap_or(u32::MAX);
    for block0 in (0..blocks).step_by(per_dispatch) {
        let n = (blocks - block0).min(per_dispatch);
        let params = Params::new()
            .u(sq)?
            .u(sk)?
            .u(sp)?
            .u(q_stride)?
            .u(kv_stride)?
            .u(o.q.offset)?
            .u(o.k.offset)?
            .u(o.v.offset)?
            .u(o.out.offset)?
            .u(block0)?
            .u(causal)?
            .u(valid_off)?
            .u(qg_off)?
            .u(kg_off)?
            .f(scale)
            .u(group_off)?;
        gpu.dispatch(
            &kernel,
            &params,
            &[
                &o.q.buffer,
                pk,
                pv,
                &o.k.buffer,
                &o.v.buffer,
                &info.buffer,
                &o.out.buffer,
            ],
            [n as u32, groups.len() as u32, 1],
        )?;
    }
    if sk == 0 {
        // No keys at all: every row is zero, and nothing else is written.
        return o.out.finish(gpu);
    }
    if let Some(e) = o.energy {
        channel_energy(gpu, &o.out.as_input(), sq, &e)?;
        e.finish(gpu)?;
    }
    if let Some((queries, r)) = o.received {
        let stats = gpu.storage_buffer("ecovla attention stats", 8 * n_q as u64)?;
        let base =
            |phase: u32| gpu.kernel(&RECEIVED, &format!("{flags}const PHASE: u32 = {phase}u;\n"));
        let run = |kernel: &Kernel, query: usize, out_off: usize, first: usize, groups: u32| {
            let params = Params::new()
                .u(sk)?
                .u(sp)?
                .u(q_stride)?
                .u(kv_stride)?
                .u(o.q.offset)?
                .u(o.k.offset)?
                .u(out_off)?
                .u(query)?
                .u(causal)?
                .u(valid_off)?
                .u(qg_off)?
                .u(kg_off)?
                .u(n_q)?
                .u(first)?
                .f(scale)
                .u(0)?;
            gpu.dispatch(
                kernel,
                &params,
                &[
                    &o.q.buffer,
                    pk,
                    &o.k.buffer,
                    &info.buffer,
                    &stats,
                    &r.buffer,
                ],
                [groups, 1, 1],
            )
        };
        let (stats_kernel, probs) = (base(0)?, base(1)?);
        let key_groups = sk.div_ceil(RECEIVED_WG);
        // One query row after the other: each reuses `stats`, in recording order.
        for (row, &query) in queries.iter().enumerate() {
            let out_off = r.offset + row * sk;
            run(&stats_kernel, query, out_off, 0, heads)?;
            for first in (0..key_groups).step_by(per_dispatch) {
                let n = (key_groups - first).min(per_dispatch);
                run(&probs, query, out_off, first, n as u32)?;
            }
        }
        r.finish(gpu)?;
    }
    o.out.finish(gpu)
}
