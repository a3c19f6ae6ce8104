//! Scaled dot-product attention, tiled with an online (flash-style) softmax: fp32 scores,
//! fp32 softmax statistics, fp32 accumulation. Both products run on the GEMM
//! microkernel, transposed, over panels of query rows (the layouts are stated at `Plan`);
//! keys that many calls read (a prefix K/V cache) can be packed once as a [`PackedKv`]
//! and read with [`attention_with_prefix`].
//!
//! Layouts (row-major, token-major: the natural output of the q/k/v projections):
//! - `q`, `out`: `[Sq × (Hq_present · d)]`, present query head `p` at columns `p·d .. p·d+d`;
//! - `k`, `v`: `[Sk × (Hkv_present · d)]`.
//!
//! Heads ([`HeadLayout`]): MHA, GQA and MQA — original query head `h` reads kv head
//! `h / (Hq / Hkv)`. Structured head pruning keeps a subset of query heads, named by their
//! original indices (ascending). With [`KvHeads::SameAsQuery`] (MHA pruned together) k/v hold
//! exactly the present heads in the same order; with [`KvHeads::All`] k/v hold every kv head
//! and each present query head finds its kv head through its original index.
//!
//! Masks ([`Mask`]) decide which keys a query may attend; an optional per-key validity mask
//! (padding) is combined with any of them. **A query row with no admissible key produces an
//! all-zero output row** (not NaN) and contributes nothing to the energy.
//!
//! Optional energy output: `energy[c] += Σ_i out[i, c]²` over all query rows, for every output
//! channel `c` (present heads × d), the EAP statistic of the o_proj input.
//!
//! Optional received-attention output ([`ReceivedAttention`]): for some query rows `i`, the
//! softmax probabilities `P[i, j]` of every key, averaged over the present heads — FastV's
//! token score, VLA-Cache's text-row maps — computed from the same scaled scores, masks and
//! packed keys on the same microkernel, so the layer that needs it stays on this kernel.

#[cfg(target_arch = "x86_64")]
mod avx2;

use std::ops::Range;

use crate::cpu::activation::{exp1, Simd};
use crate::cpu::disjoint::DisjointOut;
use crate::cpu::gemm::microkernel::MicroKernel;
use crate::cpu::reduce::channel_energy;
use crate::cpu::Cpu;
use crate::error::{check_indices, check_len};
use crate::{Isa, KernelError};

/// Which key/value heads the `k`, `v` buffers hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KvHeads {
    /// Exactly the present query heads, in the same order (MHA with q/k/v pruned together).
    /// Requires `n_kv_heads == n_q_heads`.
    SameAsQuery,
    /// All `n_kv_heads` heads (dense MHA, or GQA/MQA where only query heads are pruned).
    All,
}

/// The head structure of one attention call.
#[derive(Clone, Copy, Debug)]
pub struct HeadLayout<'a> {
    /// Query heads of the unpruned model.
    pub n_q_heads: usize,
    /// Key/value heads of the unpruned model; divides `n_q_heads`.
    pub n_kv_heads: usize,
    pub head_dim: usize,
    /// Original indices of the present query heads, strictly ascending; `None`: all.
    pub q_heads: Option<&'a [u32]>,
    pub kv: KvHeads,
}

impl<'a> HeadLayout<'a> {
    /// All heads present; `n_kv_heads` = `n_q_heads` (MHA), a divisor (GQA) or 1 (MQA).
    pub fn dense(n_q_heads: usize, n_kv_heads: usize, head_dim: usize) -> Self {
        Self {
            n_q_heads,
            n_kv_heads,
            head_dim,
            q_heads: None,
            kv: KvHeads::All,
        }
    }

    /// Present query heads.
    pub fn n_q_present(&self) -> usize {
        self.q_heads.map_or(self.n_q_heads, |h| h.len())
    }

    /// Heads held by the `k`/`v` buffers.
    pub fn n_kv_present(&self) -> usize {
        match self.kv {
            KvHeads::SameAsQuery => self.n_q_present(),
            KvHeads::All => self.n_kv_heads,
        }
    }

    /// Original index of present query head `p`.
    pub(crate) fn q_head(&self, p: usize) -> usize {
        self.q_heads.map_or(p, |h| h[p] as usize)
    }

    /// Position in the k/v buffers of the kv head that present query head `p` reads.
    pub(crate) fn kv_slot(&self, p: usize) -> usize {
        match self.kv {
            KvHeads::SameAsQuery => p,
            KvHeads::All => self.q_head(p) / (self.n_q_heads / self.n_kv_heads),
        }
    }

    pub(crate) fn validate(&self) -> Result<(), KernelError> {
        let shape = |detail: String| KernelError::Shape {
            op: "attention",
            detail,
        };
        if self.n_q_heads == 0 || self.n_kv_heads == 0 || self.head_dim == 0 {
            return Err(shape(format!(
                "heads and head_dim must be positive (q {}, kv {}, d {})",
                self.n_q_heads, self.n_kv_heads, self.head_dim
            )));
        }
        if !self.n_q_heads.is_multiple_of(self.n_kv_heads) {
            return Err(shape(format!(
                "{} query heads are not a multiple of {} kv heads",
                self.n_q_heads, self.n_kv_heads
            )));
        }
        if self.kv == KvHeads::SameAsQuery && self.n_kv_heads != self.n_q_heads {
            return Err(shape(format!(
                "KvHeads::SameAsQuery needs MHA, got {} query and {} kv heads",
                self.n_q_heads, self.n_kv_heads
            )));
        }
        if let Some(h) = self.q_heads {
            check_indices("attention", h, self.n_q_heads)?;
            if h.windows(2).any(|w| w[0] >= w[1]) {
                return Err(shape("q_heads must be strictly ascending".into()));
            }
        }
        Ok(())
    }
}

/// Which keys each query may attend (before the padding mask).
#[derive(Clone, Copy, Debug)]
pub enum Mask<'a> {
    /// Every key (bidirectional: ViTs, OpenVLA-OFT's Llama, a prefix-LM prefix).
    Full,
    /// Query `i` sits at position `offset + i` and attends keys `j ≤ offset + i`
    /// (`offset = Sk − Sq` for queries appended after a KV cache).
    Causal { offset: usize },
    /// Group ids: query `i` attends key `j` iff `k_groups[j] ≤ q_groups[i]`. With groups
    /// `cumsum(ar_mask)` this is π0.5's / PaliGemma's prefix-LM rule.
    Block {
        q_groups: &'a [u32],
        k_groups: &'a [u32],
    },
}

impl<'a> Mask<'a> {
    /// The mask of queries `rows` alone, against the same keys: what rows `rows` of a call
    /// with `self` attend, as a call with only those query rows. `None` when `rows` reach
    /// past a block mask's query groups.
    pub fn for_queries(self, rows: std::ops::Range<usize>) -> Option<Mask<'a>> {
        Some(match self {
            Mask::Full => Mask::Full,
            Mask::Causal { offset } => Mask::Causal {
                offset: offset + rows.start,
            },
            Mask::Block { q_groups, k_groups } => Mask::Block {
                q_groups: q_groups.get(rows)?,
                k_groups,
            },
        })
    }
}

/// Everything but the tensors.
#[derive(Clone, Copy, Debug)]
pub struct AttentionParams<'a> {
    pub layout: HeadLayout<'a>,
    pub mask: Mask<'a>,
    /// Per-key validity (`false`: padding, never attended), `Sk` entries.
    pub key_valid: Option<&'a [bool]>,
    /// Softmax scale; `None`: `1/sqrt(head_dim)`.
    pub scale: Option<f32>,
}

impl<'a> AttentionParams<'a> {
    /// Dense heads, no padding, default scale.
    pub fn new(layout: HeadLayout<'a>, mask: Mask<'a>) -> Self {
        Self {
            layout,
            mask,
            key_valid: None,
            scale: None,
        }
    }
}

/// The head-averaged attention of some query rows (FastV's statistic, VLA-Cache's maps):
/// `out[r·Sk + j] = (1/H) Σ_p softmax_j(scale · q[i,p] · k[j,p] + mask)` with `i = queries[r]`,
/// over the present heads `p`, for every key `j` of the call (prefix keys first). A fully
/// masked row gives zeros.
#[derive(Debug)]
pub struct ReceivedAttention<'a> {
    pub queries: &'a [usize],
    pub out: &'a mut [f32],
}

/// Keys per tile of the online softmax: a multiple of every microkernel's `mr` (4, 6, 12).
const BK: usize = 96;

/// `out = softmax(scale · q kᵀ + mask) v` per present head; see the module docs for layouts.
/// With `energy`, also `energy[c] += Σ_i out[i,c]²` (`Hq_present · d` entries).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    cpu: &Cpu,
    params: &AttentionParams<'_>,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    sq: usize,
    sk: usize,
    out: &mut [f32],
    energy: Option<&mut [f32]>,
    received: Option<ReceivedAttention<'_>>,
) -> Result<(), KernelError> {
    const OP: &str = "attention";
    params.layout.validate()?;
    with_own_kv(|own| {
        own.repack(OP, cpu, &params.layout, k, v, sk)?;
        attend(OP, cpu, params, q, sq, &[own], out, energy, received)
    })
}

/// [`attention`] over the keys of `prefix` (packed once, e.g. a prefix K/V cache that every
/// step of a flow-matching expert reads) followed by the block's own `sk` keys `k`, `v`.
/// Masks, `key_valid` and causal offsets index the `prefix.tokens() + sk` keys in that order.
#[allow(clippy::too_many_arguments)]
pub fn attention_with_prefix(
    cpu: &Cpu,
    params: &AttentionParams<'_>,
    q: &[f32],
    prefix: &PackedKv,
    k: &[f32],
    v: &[f32],
    sq: usize,
    sk: usize,
    out: &mut [f32],
    energy: Option<&mut [f32]>,
    received: Option<ReceivedAttention<'_>>,
) -> Result<(), KernelError> {
    const OP: &str = "attention_with_prefix";
    params.layout.validate()?;
    prefix.check(OP, cpu, &params.layout)?;
    with_own_kv(|own| {
        own.repack(OP, cpu, &params.layout, k, v, sk)?;
        attend(
            OP,
            cpu,
            params,
            q,
            sq,
            &[prefix, own],
            out,
            energy,
            received,
        )
    })
}

/// Runs `f` on the calling thread's buffers for the keys and values a call packs for
/// itself. They are kept across calls, so a step's attention allocates nothing once they
/// have grown to its largest layer. Allocated per call, they could cost a fresh mapping,
/// its zero pages and its unmapping's TLB shootdown every call: in `bench kernels`, which
/// calls one shape back to back, a 128-wide ViT's attention took 1.5 × the time it takes
/// with them kept (inside a model's step, where the heap stays warm, the two were within
/// noise). The price is the largest K/V packed on each calling thread, held until the
/// thread exits.
fn with_own_kv<R>(f: impl FnOnce(&mut PackedKv) -> R) -> R {
    thread_local! {
        static OWN: std::cell::RefCell<PackedKv> = std::cell::RefCell::new(PackedKv::empty());
    }
    OWN.with(|cell| match cell.try_borrow_mut() {
        Ok(mut own) => f(&mut own),
        Err(_) => f(&mut PackedKv::empty()),
    })
}

/// Keys and values packed for the attention microkernel of one ISA (the layouts of
/// [`Plan`]), reusable by every call that attends the same keys.
#[derive(Clone, Debug)]
pub struct PackedKv {
    isa: Isa,
    n_kv: usize,
    d: usize,
    sk: usize,
    n_tiles: usize,
    /// Keys a tile holds ([`tile_keys`]).
    bk: usize,
    kp: Vec<f32>,
    vp: Vec<f32>,
}

/// Keys per tile for `sk` keys: `BK`, or all of them (rounded up to whole `mr` key
/// panels) when they are fewer — so a short sequence (a DiT's 17 tokens) packs, zeroes
/// and multiplies 18 keys, not 96.
fn tile_keys(sk: usize, mr: usize) -> usize {
    BK.min(sk.next_multiple_of(mr)).max(mr)
}

/// `dst[cr·stride + cc] = src[cr·mr + cc]`: one token row cut into panels of `mr`
/// channels that lie `stride` floats apart (the last may be shorter). The microkernels'
/// `mr` get a copy of constant length, which compiles to a few moves instead of a call.
fn scatter_panels(dst: &mut [f32], stride: usize, mr: usize, src: &[f32]) {
    fn fixed<const MR: usize>(dst: &mut [f32], stride: usize, src: &[f32]) {
        let mut chunks = src.chunks_exact(MR);
        for (cr, c) in (&mut chunks).enumerate() {
            dst[cr * stride..][..MR].copy_from_slice(c);
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            dst[src.len() / MR * stride..][..rest.len()].copy_from_slice(rest);
        }
    }
    match mr {
        4 => fixed::<4>(dst, stride, src),
        6 => fixed::<6>(dst, stride, src),
        12 => fixed::<12>(dst, stride, src),
        _ => {
            for (cr, c) in src.chunks(mr).enumerate() {
                dst[cr * stride..][..c.len()].copy_from_slice(c);
            }
        }
    }
}

impl PackedKv {
    /// Packs `sk` keys and values (`[sk × (n_kv_heads · head_dim)]` each, token-major) for
    /// `cpu`'s ISA.
    pub fn pack(
        cpu: &Cpu,
        n_kv_heads: usize,
        head_dim: usize,
        k: &[f32],
        v: &[f32],
        sk: usize,
    ) -> Result<Self, KernelError> {
        let layout = HeadLayout::dense(n_kv_heads, n_kv_heads, head_dim);
        layout.validate()?;
        let mut packed = Self::empty();
        packed.repack("PackedKv::pack", cpu, &layout, k, v, sk)?;
        Ok(packed)
    }

    /// Keys held.
    pub fn tokens(&self) -> usize {
        self.sk
    }

    /// No keys, no buffers.
    fn empty() -> Self {
        Self {
            isa: Isa::Portable,
            n_kv: 0,
            d: 0,
            sk: 0,
            n_tiles: 0,
            bk: 0,
            kp: Vec::new(),
            vp: Vec::new(),
        }
    }

    /// Packs `sk` keys and values for `layout` on `cpu`'s ISA into `self`, reusing its
    /// buffers (every float is rewritten, the padding with zeros, as a fresh pack has it).
    fn repack(
        &mut self,
        op: &'static str,
        cpu: &Cpu,
        layout: &HeadLayout<'_>,
        k: &[f32],
        v: &[f32],
        sk: usize,
    ) -> Result<(), KernelError> {
        let d = layout.head_dim;
        let n_kv = layout.n_kv_present();
        let kv_stride = n_kv * d;
        check_len(op, "k", sk * kv_stride, k.len())?;
        check_len(op, "v", sk * kv_stride, v.len())?;
        let mr = MicroKernel::for_isa(cpu.isa()).mr;
        debug_assert!(BK.is_multiple_of(mr));
        let dpad = d.next_multiple_of(mr);
        let bk = tile_keys(sk, mr);
        let n_tiles = sk.div_ceil(bk);
        let (mut kp, mut vp) = (std::mem::take(&mut self.kp), std::mem::take(&mut self.vp));
        // Stale floats of an earlier call stay until overwritten: each tile zeroes its own
        // padding below.
        kp.resize(n_kv * n_tiles * bk * d, 0.0);
        vp.resize(n_kv * n_tiles * bk * dpad, 0.0);
        let simd = SoftmaxLanes::for_isa(cpu.isa()).avx2_moves() && matches!(mr, 6 | 12);
        // One key tile of one slot: its K panels and its V panels.
        let pack = |(idx, (kdst, vdst)): (usize, (&mut [f32], &mut [f32]))| {
            let (slot, j0) = (idx / n_tiles, (idx % n_tiles) * bk);
            let keys = (sk - j0).min(bk);
            let at = |jj: usize| (j0 + jj) * kv_stride + slot * d;
            // The padding is zero: a partial tile's keys past `keys` (in every K and V
            // panel), and the channels past `d` of the last V channel panel.
            if keys < bk {
                kdst.fill(0.0);
                vdst.fill(0.0);
            } else if dpad > d {
                vdst[(dpad / mr - 1) * bk * mr..].fill(0.0);
            }
            if simd {
                #[cfg(target_arch = "x86_64")]
                for kr in 0..keys.div_ceil(mr) {
                    let n = (keys - kr * mr).min(mr);
                    let rows = &k[at(kr * mr)..at(kr * mr + n - 1) + d];
                    // SAFETY: AVX2 (`avx2_moves`), `mr` 6 or 12; key j of the panel is `d`
                    // floats at `j·kv_stride` inside `rows`; the panel's `d × mr` floats lie
                    // in `kdst`.
                    unsafe {
                        avx2::pack_key_panel(&mut kdst[kr * d * mr..], mr, n, d, |j| {
                            rows[j * kv_stride..][..d].as_ptr()
                        })
                    };
                }
                #[cfg(not(target_arch = "x86_64"))]
                unreachable!("the AVX2 moves are never chosen off x86-64");
            } else {
                for jj in 0..keys {
                    let kpanel = &mut kdst[(jj / mr) * d * mr + jj % mr..];
                    for (c, &x) in k[at(jj)..at(jj) + d].iter().enumerate() {
                        kpanel[c * mr] = x;
                    }
                }
            }
            for jj in 0..keys {
                let src = &v[at(jj)..at(jj) + d];
                scatter_panels(&mut vdst[jj * mr..], bk * mr, mr, src);
            }
        };
        let kchunks = kp.chunks_mut(bk * d);
        let vchunks = vp.chunks_mut(bk * dpad);
        if cpu.threads() > 1 && n_kv * n_tiles > 1 && k.len() >= 16_384 {
            let mut tiles: Vec<_> = kchunks.zip(vchunks).collect();
            cpu.team()
                .for_each_mut(&mut tiles, |idx, (kdst, vdst)| pack((idx, (kdst, vdst))));
        } else {
            kchunks.zip(vchunks).enumerate().for_each(pack);
        }
        *self = Self {
            isa: cpu.isa(),
            n_kv,
            d,
            sk,
            n_tiles,
            bk,
            kp,
            vp,
        };
        Ok(())
    }

    /// That a call on `cpu` with `layout` can read it.
    fn check(
        &self,
        op: &'static str,
        cpu: &Cpu,
        layout: &HeadLayout<'_>,
    ) -> Result<(), KernelError> {
        let detail = if self.isa != cpu.isa() {
            format!(
                "keys packed for {}, but the context runs {}",
                self.isa.name(),
                cpu.isa().name()
            )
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

/// The common part of [`attention`] and [`attention_with_prefix`]: `segments` hold the keys
/// in order, all packed for `cpu` and `params.layout` (checked by the callers).
#[allow(clippy::too_many_arguments)]
fn attend(
    op: &'static str,
    cpu: &Cpu,
    params: &AttentionParams<'_>,
    q: &[f32],
    sq: usize,
    segments: &[&PackedKv],
    out: &mut [f32],
    energy: Option<&mut [f32]>,
    received: Option<ReceivedAttention<'_>>,
) -> Result<(), KernelError> {
    let layout = &params.layout;
    let d = layout.head_dim;
    let sk: usize = segments.iter().map(|s| s.sk).sum();
    let q_stride = layout.n_q_present() * d;
    check_len(op, "q", sq * q_stride, q.len())?;
    check_len(op, "out", sq * q_stride, out.len())?;
    if let Mask::Block { q_groups, k_groups } = params.mask {
        check_len(op, "q_groups", sq, q_groups.len())?;
        check_len(op, "k_groups", sk, k_groups.len())?;
    }
    if let Some(kv) = params.key_valid {
        check_len(op, "key_valid", sk, kv.len())?;
    }
    if let Some(e) = &energy {
        check_len(op, "energy", q_stride, e.len())?;
    }
    if let Some(r) = &received {
        check_len(op, "received", r.queries.len() * sk, r.out.len())?;
        if let Some(&i) = r.queries.iter().find(|&&i| i >= sq) {
            return Err(KernelError::Shape {
                op,
                detail: format!("received attention of query {i} of {sq}"),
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
    if sk == 0 {
        // No keys at all: every row is fully masked.
        out.fill(0.0);
        return Ok(());
    }

    let ker = MicroKernel::for_isa(cpu.isa());
    let mut offset = 0;
    let segments = segments
        .iter()
        .map(|&seg| {
            offset += seg.sk;
            (seg, offset - seg.sk)
        })
        .collect();
    let plan = Plan {
        ker,
        q,
        segments,
        sk,
        d,
        dpad: d.next_multiple_of(ker.mr),
        q_stride,
        mask: params.mask,
        monotone_blocks: match params.mask {
            Mask::Block { q_groups, k_groups } => {
                let ascending = |g: &[u32]| g.windows(2).all(|w| w[0] <= w[1]);
                ascending(q_groups) && ascending(k_groups)
            }
            _ => false,
        },
        key_valid: params.key_valid,
        scale,
        lanes: SoftmaxLanes::for_isa(cpu.isa()),
    };
    // Rows of one kv slot: (query i, present head p) for every present head reading it,
    // query-major, so under MQA/GQA the heads sharing K/V are the columns of one product.
    let mut slot_heads = vec![Vec::new(); layout.n_kv_present()];
    for p in 0..layout.n_q_present() {
        slot_heads[layout.kv_slot(p)].push(p);
    }
    let panels: Vec<RowPanel<'_>> = slot_heads
        .iter()
        .enumerate()
        .flat_map(|(slot, heads)| {
            let rows = sq * heads.len();
            (0..rows).step_by(ker.nr).map(move |r0| RowPanel {
                slot,
                heads,
                rows: r0..(r0 + ker.nr).min(rows),
            })
        })
        .collect();
    let dst = DisjointOut(out.as_mut_ptr());
    let run = |st: &mut PanelState, b: &RowPanel<'_>| {
        // SAFETY: `out` holds sq × q_stride floats (checked above); the panels' rows are
        // distinct (query, head) pairs, so no two panels write the same output row.
        unsafe { plan.panel(b, st, dst) }
    };
    let macs = 2 * sq * sk * q_stride;
    if cpu.threads() > 1 && panels.len() > 1 && macs >= PARALLEL_MIN_MACS {
        let mut panels = panels;
        cpu.team().for_each_init(
            &mut panels,
            || PanelState::new(ker.nr, plan.dpad),
            |st, b| run(st, b),
        );
    } else {
        let mut st = PanelState::new(ker.nr, plan.dpad);
        panels.iter().for_each(|b| run(&mut st, b));
    }
    if let Some(e) = energy {
        channel_energy(cpu, out, e)?;
    }
    if let Some(r) = received {
        plan.received(cpu, layout, &slot_heads, r.queries, r.out);
    }
    Ok(())
}

/// Below this many multiply-adds (both products) a call runs on the calling thread: waking
/// a worker costs more than a DiT's 17-token attention.
const PARALLEL_MIN_MACS: usize = 1 << 17;

/// At most `nr` rows of kv slot `slot`; row `r` is query `r / heads.len()` of present
/// head `heads[r % heads.len()]`.
struct RowPanel<'a> {
    slot: usize,
    heads: &'a [usize],
    rows: Range<usize>,
}

impl RowPanel<'_> {
    /// `(query, present head)` of slot row `r`.
    fn row(&self, r: usize) -> (usize, usize) {
        (r / self.heads.len(), self.heads[r % self.heads.len()])
    }
}

/// Validated operands of one call, the keys as [`PackedKv`] segments (GEMM A micro-panels).
///
/// Everything runs transposed, on the GEMM microkernel (`mr × nr` tiles), one panel of
/// `nr` query rows at a time (the columns below):
/// - `Sᵀ = K · (scale·Q)ᵀ` for one tile of `BK` keys (depth `d`): `BK × nr`, key-major;
/// - the online softmax down each column (a query row), `nr` lanes at a time, turns `Sᵀ`
///   into `Pᵀ` in place: `Pᵀ` is then already a packed B panel of depth `nk` keys;
/// - `accᵀ += Vᵀ · Pᵀ`: `d × nr` (channels padded to whole `mr` panels).
///
/// Layouts of a [`PackedKv`], decided here, per slot and key tile `t` (keys `t·BK ..` of the
/// segment, past its end zero):
/// `kp[slot][t][kr][c][kk]` is channel `c` of the tile's key `kr·mr + kk` (`BK / mr`
/// panels of `d × mr`); `vp[slot][t][cr][jj][cc]` is channel `cr·mr + cc` of the tile's
/// key `jj` (`dpad / mr` panels of `BK × mr`, channels past `d` zero).
struct Plan<'a> {
    ker: &'static MicroKernel,
    q: &'a [f32],
    /// The keys in order, each segment with the index of its first key.
    segments: Vec<(&'a PackedKv, usize)>,
    /// Keys in all segments.
    sk: usize,
    d: usize,
    /// `d` rounded up to whole `mr` panels: the rows of `accᵀ`.
    dpad: usize,
    q_stride: usize,
    mask: Mask<'a>,
    /// A block mask whose query and key groups both never decrease (π0.5's prefix-LM rule,
    /// a causal mask over kept positions): tiles past a panel's last admissible key are
    /// skipped, and tiles wholly admissible skip the per-element mask, as under `Causal`.
    monotone_blocks: bool,
    key_valid: Option<&'a [bool]>,
    scale: f32,
    lanes: SoftmaxLanes,
}

impl Plan<'_> {
    /// [`ReceivedAttention`] of `queries` into `out` (`queries.len() × sk`). The probe rows'
    /// (query, present head) pairs of each kv slot are the columns of B panels, as in
    /// [`Plan::panel`]: `Sᵀ = K · (scale·Q)ᵀ` over every key on the microkernel, one softmax
    /// per column over the whole of `Sᵀ`, and each column's probabilities, divided by the
    /// present heads, go to its pair's row of a scratch; each query's rows are then summed
    /// over its heads in head order.
    fn received(
        &self,
        cpu: &Cpu,
        layout: &HeadLayout<'_>,
        slot_heads: &[Vec<usize>],
        queries: &[usize],
        out: &mut [f32],
    ) {
        let (d, sk, mr, nr) = (self.d, self.sk, self.ker.mr, self.ker.nr);
        // Pair `g` of a slot is query `queries[g / heads]` of head `heads[g % heads]`.
        let panels: Vec<RowPanel<'_>> = slot_heads
            .iter()
            .enumerate()
            .flat_map(|(slot, heads)| {
                let pairs = queries.len() * heads.len();
                (0..pairs).step_by(nr).map(move |r0| RowPanel {
                    slot,
                    heads,
                    rows: r0..(r0 + nr).min(pairs),
                })
            })
            .collect();
        // `probs[panel][n]`: the probabilities of the panel's column `n`, `sk` each.
        let mut probs = vec![0.0f32; panels.len() * nr * sk];
        let weight = 1.0 / layout.n_q_present() as f32;
        let masked = self.key_valid.is_some() || !matches!(self.mask, Mask::Full);
        let run = |st: &mut ReceivedState, (b, dst): (&RowPanel<'_>, &mut [f32])| {
            st.qb.fill(0.0);
            st.pairs.clear();
            st.pairs.extend(b.rows.clone().map(|n| {
                let (r, p) = b.row(n);
                (queries[r], p)
            }));
            self.put_queries(&mut st.qb, &st.pairs);
            // Key panel `g` of a segment is keys `g·mr ..` at `g·mr·d` of its slot's keys;
            // a last panel's zero keys past the segment land in the next segment's rows
            // (written after) or in the padding rows past `sk`.
            for &(seg, first) in &self.segments {
                let kp = &seg.kp[b.slot * seg.n_tiles * seg.bk * d..];
                for g in 0..seg.sk.div_ceil(mr) {
                    // SAFETY: key panel g holds d × mr floats inside the slot's tiles; `qb`
                    // is a full B panel of depth d; rows first + g·mr .. + mr of `s`
                    // ((sk + mr) × nr) lie inside it.
                    unsafe {
                        (self.ker.run)(
                            d,
                            kp[g * mr * d..].as_ptr(),
                            st.qb.as_ptr(),
                            st.s.as_mut_ptr().add((first + g * mr) * nr),
                            nr,
                            false,
                        )
                    };
                }
            }
            let s = &mut st.s[..sk * nr];
            if masked {
                self.mask_scores(s, 0, &st.pairs);
            }
            st.softmax.reset();
            st.softmax.update(self.lanes, s, &mut []);
            for (n, col) in dst.chunks_exact_mut(sk).enumerate().take(b.rows.len()) {
                let l = st.softmax.l[n];
                if l > 0.0 {
                    let w = weight / l;
                    for (o, e) in col.iter_mut().zip(s[n..].iter().step_by(nr)) {
                        *o = e * w;
                    }
                } // Otherwise no admissible key: the column stays zero.
            }
        };
        let new_state = || ReceivedState {
            pairs: Vec::with_capacity(nr),
            qb: vec![0.0; d * nr],
            s: vec![0.0; (sk + mr) * nr],
            softmax: ColumnSoftmax::new(nr),
        };
        let mut work: Vec<_> = panels.iter().zip(probs.chunks_exact_mut(nr * sk)).collect();
        if cpu.threads() > 1 && work.len() > 1 {
            cpu.team()
                .for_each_init(&mut work, new_state, |st, (b, dst)| run(st, (b, dst)));
        } else {
            let mut st = new_state();
            work.into_iter().for_each(|w| run(&mut st, w));
        }
        // Each query's heads, slot by slot: pair (r, h) of a slot is its pair r·heads + h,
        // and a slot's pairs start at a whole panel.
        out.fill(0.0);
        let mut base = 0;
        for heads in slot_heads {
            for r in 0..queries.len() {
                let row = &mut out[r * sk..][..sk];
                for h in 0..heads.len() {
                    let col = &probs[(base + r * heads.len() + h) * sk..][..sk];
                    for (o, &pv) in row.iter_mut().zip(col) {
                        *o += pv;
                    }
                }
            }
            base += (queries.len() * heads.len()).next_multiple_of(nr);
        }
    }

    /// Column `n` of a B panel of queries (`qb`: depth d, `nr` wide) becomes query
    /// `pairs[n].0`'s present head `pairs[n].1`, times the scale (`pairs.len() ≤ nr`).
    fn put_queries(&self, qb: &mut [f32], pairs: &[(usize, usize)]) {
        let (d, nr) = (self.d, self.ker.nr);
        let row = |&(i, p): &(usize, usize)| &self.q[i * self.q_stride + p * d..][..d];
        if self.lanes.avx2_moves() {
            #[cfg(target_arch = "x86_64")]
            {
                let src = |n: usize| row(&pairs[n]).as_ptr();
                // SAFETY: AVX2 (`avx2_moves`), `nr` 16 or 32; each row holds `d` floats,
                // and `qb` a depth-d panel of `nr` columns.
                unsafe { avx2::put_columns(qb, nr, pairs.len(), d, self.scale, src) };
            }
            #[cfg(not(target_arch = "x86_64"))]
            unreachable!("the AVX2 moves are never chosen off x86-64");
            return;
        }
        for (n, pair) in pairs.iter().enumerate() {
            for (c, &x) in row(pair).iter().enumerate() {
                qb[c * nr + n] = x * self.scale;
            }
        }
    }

    /// Scores `s` (row `jj` is key `j0 + jj`, column `n` query `pairs[n].0`, `nr` wide)
    /// become `−inf` where the query may not attend the key.
    fn mask_scores(&self, s: &mut [f32], j0: usize, pairs: &[(usize, usize)]) {
        for (jj, srow) in s.chunks_exact_mut(self.ker.nr).enumerate() {
            for (sv, &(i, _)) in srow.iter_mut().zip(pairs) {
                if !self.allowed(i, j0 + jj) {
                    *sv = f32::NEG_INFINITY;
                }
            }
        }
    }

    /// Whether query `i` may attend key `j < sk`.
    #[inline(always)]
    fn allowed(&self, i: usize, j: usize) -> bool {
        let by_mask = match self.mask {
            Mask::Full => true,
            Mask::Causal { offset } => j <= offset + i,
            Mask::Block { q_groups, k_groups } => k_groups[j] <= q_groups[i],
        };
        by_mask && self.key_valid.is_none_or(|kv| kv[j])
    }

    /// Keys `j ≥` the returned bound are masked for every query `< i1`.
    fn key_end(&self, i1: usize) -> usize {
        match self.mask {
            Mask::Causal { offset } => (offset + i1).min(self.sk),
            // Query i1 − 1 has the largest group; keys past its last admissible one are
            // masked for every query before it.
            Mask::Block { q_groups, k_groups } if self.monotone_blocks && i1 > 0 => {
                let g = q_groups[i1 - 1];
                k_groups.partition_point(|&k| k <= g).min(self.sk)
            }
            _ => self.sk,
        }
    }

    /// Whether keys `j0 .. j0 + nk` are all admissible for every query `≥ i`.
    #[inline(always)]
    fn tile_unmasked(&self, i: usize, j0: usize, nk: usize) -> bool {
        self.key_valid.is_none()
            && match self.mask {
                Mask::Full => true,
                Mask::Causal { offset } => j0 + nk <= offset + i + 1,
                // Query i has the smallest group, key j0 + nk − 1 the largest.
                Mask::Block { q_groups, k_groups } => {
                    self.monotone_blocks && nk > 0 && k_groups[j0 + nk - 1] <= q_groups[i]
                }
            }
    }

    /// Computes one panel and writes its normalized rows into `out`.
    ///
    /// # Safety
    /// `out` points to `sq × q_stride` writable floats, and no other panel of this call
    /// runs with the same rows.
    unsafe fn panel(&self, b: &RowPanel<'_>, ps: &mut PanelState, out: DisjointOut) {
        let (d, nr) = (self.d, self.ker.nr);
        let rows = b.rows.len();
        ps.reset();
        // (scale·Q)ᵀ as a B micro-panel of depth d (columns past the panel's rows are zero).
        ps.pairs.extend(b.rows.clone().map(|r| b.row(r)));
        self.put_queries(&mut ps.qb, &ps.pairs);
        let kend = self.key_end(ps.pairs[rows - 1].0 + 1);
        for &(seg, first) in &self.segments {
            let bk = seg.bk;
            let kp = &seg.kp[b.slot * seg.n_tiles * bk * d..];
            let vp = &seg.vp[b.slot * seg.n_tiles * bk * self.dpad..];
            let seg_end = kend.saturating_sub(first).min(seg.sk);
            for t0 in (0..seg_end).step_by(bk) {
                let nk = (seg_end - t0).min(bk);
                let kt = &kp[t0 * d..][..bk * d];
                let vt = &vp[t0 * self.dpad..][..bk * self.dpad];
                self.tile(ps, first + t0, nk, kt, vt);
            }
        }
        // Row (i, p) of `out`, which belongs to this panel only (caller contract).
        let dst = |n: usize| {
            let (i, p) = ps.pairs[n];
            // SAFETY: row (i, p) lies inside `out` (caller contract).
            unsafe { out.0.add(i * self.q_stride + p * d) }
        };
        for (inv, &l) in ps.inv.iter_mut().zip(&ps.st.l) {
            *inv = if l > 0.0 { 1.0 / l } else { 0.0 };
        }
        if self.lanes.avx2_moves() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX2 (`avx2_moves`), `nr` 16 or 32; `acc` is `dpad × nr`, and each
            // row `dst(n)` holds `d` floats of this panel's own.
            unsafe {
                avx2::take_columns(&ps.acc, nr, rows, d, &ps.inv, dst)
            };
            #[cfg(not(target_arch = "x86_64"))]
            unreachable!("the AVX2 moves are never chosen off x86-64");
        } else {
            for n in 0..rows {
                // SAFETY: as above.
                let o = unsafe { std::slice::from_raw_parts_mut(dst(n), d) };
                for (c, o) in o.iter_mut().enumerate() {
                    *o = ps.acc[c * nr + n] * ps.inv[n];
                }
            }
        }
        for n in 0..rows {
            if ps.st.l[n] == 0.0 {
                // No admissible key: zeros, whatever `acc` holds.
                // SAFETY: as above.
                unsafe { std::slice::from_raw_parts_mut(dst(n), d) }.fill(0.0);
            }
        }
    }

    /// One tile of `nk` keys starting at key `j0`, packed as `kt` and `vt` (one tile of
    /// [`PackedKv`]'s layouts, whose tile size `bk ≥ nk` is `vt.len() / dpad`): `Sᵀ`, the
    /// softmax update, `accᵀ += Vᵀ · Pᵀ`.
    fn tile(&self, ps: &mut PanelState, j0: usize, nk: usize, kt: &[f32], vt: &[f32]) {
        let (ker, d, dpad) = (self.ker, self.d, self.dpad);
        let bk = vt.len() / dpad;
        let (mr, nr) = (ker.mr, ker.nr);
        for kr in 0..nk.div_ceil(mr) {
            // SAFETY: key panel `kr` of the tile holds d × mr floats; `qb` is a full B
            // panel of depth d; the mr × nr tile at row kr·mr of `s` (BK × nr, BK a
            // multiple of mr) lies inside it.
            unsafe {
                (ker.rows_kernel(nk - kr * mr))(
                    d,
                    kt[kr * d * mr..].as_ptr(),
                    ps.qb.as_ptr(),
                    ps.s.as_mut_ptr().add(kr * mr * nr),
                    nr,
                    false,
                )
            };
        }
        let s = &mut ps.s[..nk * nr];
        if !self.tile_unmasked(ps.pairs[0].0, j0, nk) {
            self.mask_scores(s, j0, &ps.pairs);
        }
        ps.st.update(self.lanes, s, &mut ps.acc);
        for cr in 0..dpad / mr {
            // SAFETY: channel panel `cr` of the tile holds bk ≥ nk rows of mr floats; `s`
            // is a full B panel of depth nk; the mr × nr tile at row cr·mr of `acc`
            // (dpad × nr) lies inside it.
            unsafe {
                (ker.rows_kernel(d - cr * mr))(
                    nk,
                    vt[cr * bk * mr..].as_ptr(),
                    s.as_ptr(),
                    ps.acc.as_mut_ptr().add(cr * mr * nr),
                    nr,
                    true,
                )
            };
        }
    }
}

/// One worker's scratch for [`Plan::received`]: the B panel, `Sᵀ` over every key (and
/// `mr` padding rows), the softmax of its columns.
struct ReceivedState {
    /// The (query, present head) of each of the panel's columns.
    pairs: Vec<(usize, usize)>,
    qb: Vec<f32>,
    s: Vec<f32>,
    softmax: ColumnSoftmax,
}

/// What one row panel carries across key tiles; allocated once per worker and reset per
/// panel.
struct PanelState {
    /// The (query, present head) of each of the panel's rows.
    pairs: Vec<(usize, usize)>,
    /// `1 / l` of each column (0 where no key was admissible).
    inv: Vec<f32>,
    /// `(scale·Q)ᵀ`: a B micro-panel of depth d (`dpad × nr` allocated).
    qb: Vec<f32>,
    st: ColumnSoftmax,
    /// `accᵀ`: `dpad × nr`.
    acc: Vec<f32>,
    /// One tile of scores `Sᵀ` (then `Pᵀ`): `BK × nr`.
    s: Vec<f32>,
}

impl PanelState {
    fn new(nr: usize, dpad: usize) -> Self {
        Self {
            pairs: Vec::with_capacity(nr),
            inv: vec![0.0; nr],
            qb: vec![0.0; dpad * nr],
            st: ColumnSoftmax::new(nr),
            acc: vec![0.0; dpad * nr],
            s: vec![0.0; BK * nr],
        }
    }

    /// The state before a panel's first key tile (`s` needs no reset: each tile writes
    /// the rows it reads).
    fn reset(&mut self) {
        self.pairs.clear();
        self.qb.fill(0.0);
        self.acc.fill(0.0);
        self.st.reset();
    }
}

/// The vector width of the online softmax, chosen once per call from the context's ISA.
#[derive(Clone, Copy, Debug)]
enum SoftmaxLanes {
    Scalar,
    Avx2,
    Avx512,
}

impl SoftmaxLanes {
    /// Whether the panels are filled and emptied by the AVX2 transposes (`avx2.rs`): on the
    /// AVX2 context (`mr` 6, `nr` 16), and on the AVX-512 one (`mr` 12, `nr` 32) where the
    /// CPU has AVX2, as every AVX-512 CPU does.
    fn avx2_moves(self) -> bool {
        match self {
            Self::Avx2 => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => std::arch::is_x86_feature_detected!("avx2"),
            _ => false,
        }
    }

    fn for_isa(isa: Isa) -> Self {
        if isa == Isa::Avx512F {
            return Self::Avx512;
        }
        match Simd::for_isa(isa) {
            Simd::Scalar => Self::Scalar,
            Simd::Avx2 => Self::Avx2,
        }
    }
}

/// Online-softmax state of `nr` columns (query rows): running max `m`, normaliser `l`.
struct ColumnSoftmax {
    m: Vec<f32>,
    l: Vec<f32>,
    corr: Vec<f32>,
}

impl ColumnSoftmax {
    fn new(nr: usize) -> Self {
        Self {
            m: vec![f32::NEG_INFINITY; nr],
            l: vec![0.0; nr],
            corr: vec![0.0; nr],
        }
    }

    fn reset(&mut self) {
        self.m.fill(f32::NEG_INFINITY);
        self.l.fill(0.0);
        self.corr.fill(0.0);
    }

    /// One key tile: `s` holds `nk` rows of scores for the `nr` columns (`−inf`: masked).
    /// Per column, `m' = max(m, max_j s)`, `s ← exp(s − m')` (0 where masked, and for a
    /// column with nothing admissible yet), `l ← l·e^{m−m'} + Σ_j s`, and the column of
    /// `acc` (`rows × nr`) is rescaled by `e^{m−m'}`.
    fn update(&mut self, lanes: SoftmaxLanes, s: &mut [f32], acc: &mut [f32]) {
        match lanes {
            SoftmaxLanes::Scalar => self.update_scalar(s, acc),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx2` is only chosen after detecting AVX2 and FMA.
            SoftmaxLanes::Avx2 => unsafe { self.update_avx2(s, acc) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx512` is only chosen for a context whose ISA is AVX-512F, which
            // the context checked against the CPU when it was built.
            SoftmaxLanes::Avx512 => unsafe { self.update_avx512(s, acc) },
            #[cfg(not(target_arch = "x86_64"))]
            SoftmaxLanes::Avx2 | SoftmaxLanes::Avx512 => {
                unreachable!("SIMD lanes are never chosen off x86-64")
            }
        }
    }

    fn update_scalar(&mut self, s: &mut [f32], acc: &mut [f32]) {
        let nr = self.m.len();
        for n in 0..nr {
            let tmax = s[n..]
                .iter()
                .step_by(nr)
                .fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let m_new = self.m[n].max(tmax);
            // A column with nothing admissible so far keeps m = −inf and adds exp(−inf) = 0.
            let shift = if m_new == f32::NEG_INFINITY {
                0.0
            } else {
                m_new
            };
            let corr = exp1(self.m[n] - shift);
            let mut sum = 0.0f32;
            for v in s[n..].iter_mut().step_by(nr) {
                *v = exp1(*v - shift);
                sum += *v;
            }
            self.l[n] = self.l[n] * corr + sum;
            self.m[n] = m_new;
            self.corr[n] = corr;
        }
        if self.corr.iter().any(|&c| c != 1.0) {
            for row in acc.chunks_exact_mut(nr) {
                row.iter_mut().zip(&self.corr).for_each(|(a, &c)| *a *= c);
            }
        }
    }

    /// [`Self::update_scalar`] 16 columns at a time (AVX-512's `nr` = 32): the steps of
    /// [`Self::update_avx2`], with its softmax exp on 16 lanes (`exp16_nonpositive`, equal
    /// lane for lane to `exp8_nonpositive`).
    ///
    /// # Safety
    /// AVX-512F is available.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn update_avx512(&mut self, s: &mut [f32], acc: &mut [f32]) {
        use crate::cpu::activation::avx512::exp16_nonpositive;
        use std::arch::x86_64::*;
        let nr = self.m.len();
        debug_assert!(nr.is_multiple_of(16));
        let nk = s.len() / nr;
        let neg_inf = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut all_one = true;
        for g in (0..nr).step_by(16) {
            // SAFETY (all loads/stores below): `g + 16 ≤ nr`, `s` holds nk rows of nr
            // floats, `m`, `l`, `corr` hold nr floats.
            unsafe {
                let mut tmax = neg_inf;
                for jj in 0..nk {
                    tmax = _mm512_max_ps(tmax, _mm512_loadu_ps(s.as_ptr().add(jj * nr + g)));
                }
                let m_old = _mm512_loadu_ps(self.m.as_ptr().add(g));
                let m_new = _mm512_max_ps(m_old, tmax);
                let none = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(m_new, neg_inf);
                let shift = _mm512_mask_blend_ps(none, m_new, _mm512_setzero_ps());
                let corr = exp16_nonpositive(_mm512_sub_ps(m_old, shift));
                let mut sum = _mm512_setzero_ps();
                for jj in 0..nk {
                    let p = s.as_mut_ptr().add(jj * nr + g);
                    let e = exp16_nonpositive(_mm512_sub_ps(_mm512_loadu_ps(p), shift));
                    _mm512_storeu_ps(p, e);
                    sum = _mm512_add_ps(sum, e);
                }
                let l = _mm512_loadu_ps(self.l.as_ptr().add(g));
                _mm512_storeu_ps(self.l.as_mut_ptr().add(g), _mm512_fmadd_ps(l, corr, sum));
                _mm512_storeu_ps(self.m.as_mut_ptr().add(g), m_new);
                _mm512_storeu_ps(self.corr.as_mut_ptr().add(g), corr);
                all_one &= _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(corr, _mm512_set1_ps(1.0)) == 0xffff;
            }
        }
        if !all_one {
            for row in acc.chunks_exact_mut(nr) {
                for g in (0..nr).step_by(16) {
                    // SAFETY: `g + 16 ≤ nr = row.len()`.
                    unsafe {
                        let p = row.as_mut_ptr().add(g);
                        let c = _mm512_loadu_ps(self.corr.as_ptr().add(g));
                        _mm512_storeu_ps(p, _mm512_mul_ps(_mm512_loadu_ps(p), c));
                    }
                }
            }
        }
    }

    /// [`Self::update_scalar`] 8 columns at a time (`nr` is a multiple of 8 on this path).
    /// Every exponent's argument is a score minus its column's new maximum (or `−inf`), so
    /// it takes the softmax exp `exp8_nonpositive`: about 2 ulp, where `exp8` is about 1.
    /// On Zen 2 that made the attention call 5–9 % faster.
    ///
    /// # Safety
    /// AVX2 and FMA are available.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn update_avx2(&mut self, s: &mut [f32], acc: &mut [f32]) {
        use crate::cpu::activation::avx2::exp8_nonpositive;
        use std::arch::x86_64::*;
        let nr = self.m.len();
        debug_assert!(nr.is_multiple_of(8));
        let nk = s.len() / nr;
        let neg_inf = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut all_one = true;
        for g in (0..nr).step_by(8) {
            // SAFETY (all loads/stores below): `g + 8 ≤ nr`, `s` holds nk rows of nr floats,
            // `m`, `l`, `corr` hold nr floats.
            unsafe {
                let mut tmax = neg_inf;
                for jj in 0..nk {
                    tmax = _mm256_max_ps(tmax, _mm256_loadu_ps(s.as_ptr().add(jj * nr + g)));
                }
                let m_old = _mm256_loadu_ps(self.m.as_ptr().add(g));
                let m_new = _mm256_max_ps(m_old, tmax);
                let none = _mm256_cmp_ps::<_CMP_EQ_OQ>(m_new, neg_inf);
                let shift = _mm256_blendv_ps(m_new, _mm256_setzero_ps(), none);
                let corr = exp8_nonpositive(_mm256_sub_ps(m_old, shift));
                let mut sum = _mm256_setzero_ps();
                for jj in 0..nk {
                    let p = s.as_mut_ptr().add(jj * nr + g);
                    let e = exp8_nonpositive(_mm256_sub_ps(_mm256_loadu_ps(p), shift));
                    _mm256_storeu_ps(p, e);
                    sum = _mm256_add_ps(sum, e);
                }
                let l = _mm256_loadu_ps(self.l.as_ptr().add(g));
                _mm256_storeu_ps(self.l.as_mut_ptr().add(g), _mm256_fmadd_ps(l, corr, sum));
                _mm256_storeu_ps(self.m.as_mut_ptr().add(g), m_new);
                _mm256_storeu_ps(self.corr.as_mut_ptr().add(g), corr);
                let ones = _mm256_cmp_ps::<_CMP_EQ_OQ>(corr, _mm256_set1_ps(1.0));
                all_one &= _mm256_movemask_ps(ones) == 0xff;
            }
        }
        if !all_one {
            for row in acc.chunks_exact_mut(nr) {
                for g in (0..nr).step_by(8) {
                    // SAFETY: `g + 8 ≤ nr = row.len()`.
                    unsafe {
                        let p = row.as_mut_ptr().add(g);
                        let c = _mm256_loadu_ps(self.corr.as_ptr().add(g));
                        _mm256_storeu_ps(p, _mm256_mul_ps(_mm256_loadu_ps(p), c));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;

    fn data(n: usize, seed: u64, amp: f32) -> Vec<f32> {
        let mut s = seed ^ 0xD1B5_4A32_D192_ED03;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                amp * (((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0)
            })
            .collect()
    }

    fn cpus() -> Vec<Cpu> {
        Isa::available()
            .into_iter()
            .flat_map(|isa| [1, 2].map(move |t| Cpu::with_isa(isa, Some(t)).unwrap()))
            .collect()
    }

    /// Softmax probabilities of query `i`, present head `hp`, over the `sk` keys, in f64
    /// straight from the definitions (all zero when every key is masked).
    fn reference_probs(
        p: &AttentionParams<'_>,
        q: &[f32],
        k: &[f32],
        sk: usize,
        hp: usize,
        i: usize,
    ) -> Vec<f64> {
        let lay = &p.layout;
        let d = lay.head_dim;
        let (qs, kvs) = (lay.n_q_present() * d, lay.n_kv_present() * d);
        let scale = p.scale.map_or(1.0 / (d as f64).sqrt(), |s| s as f64);
        let h = lay.q_heads.map_or(hp, |x| x[hp] as usize);
        let slot = match lay.kv {
            KvHeads::SameAsQuery => hp,
            KvHeads::All => h / (lay.n_q_heads / lay.n_kv_heads),
        };
        let ok = |j: usize| {
            let m = match p.mask {
                Mask::Full => true,
                Mask::Causal { offset } => j <= offset + i,
                Mask::Block { q_groups, k_groups } => k_groups[j] <= q_groups[i],
            };
            m && p.key_valid.is_none_or(|kv| kv[j])
        };
        let sc: Vec<Option<f64>> = (0..sk)
            .map(|j| {
                ok(j).then(|| {
                    (0..d)
                        .map(|c| q[i * qs + hp * d + c] as f64 * k[j * kvs + slot * d + c] as f64)
                        .sum::<f64>()
                        * scale
                })
            })
            .collect();
        let mx = sc
            .iter()
            .flatten()
            .fold(f64::NEG_INFINITY, |a, &b| a.max(b));
        if mx == f64::NEG_INFINITY {
            return vec![0.0; sk];
        }
        let w: Vec<f64> = sc
            .iter()
            .map(|s| s.map_or(0.0, |s| (s - mx).exp()))
            .collect();
        let z: f64 = w.iter().sum();
        w.iter().map(|x| x / z).collect()
    }

    /// Naive attention in f64, straight from the definitions.
    fn reference(
        p: &AttentionParams<'_>,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        sq: usize,
        sk: usize,
    ) -> Vec<f64> {
        let lay = &p.layout;
        let d = lay.head_dim;
        let (qs, kvs) = (lay.n_q_present() * d, lay.n_kv_present() * d);
        let mut out = vec![0.0f64; sq * qs];
        for hp in 0..lay.n_q_present() {
            let h = lay.q_heads.map_or(hp, |x| x[hp] as usize);
            let slot = match lay.kv {
                KvHeads::SameAsQuery => hp,
                KvHeads::All => h / (lay.n_q_heads / lay.n_kv_heads),
            };
            for i in 0..sq {
                let w = reference_probs(p, q, k, sk, hp, i);
                for c in 0..d {
                    out[i * qs + hp * d + c] = (0..sk)
                        .map(|j| w[j] * v[j * kvs + slot * d + c] as f64)
                        .sum::<f64>();
                }
            }
        }
        out
    }

    /// FastV's statistic in f64: the probabilities of query `i`, averaged over present heads.
    fn reference_received(
        p: &AttentionParams<'_>,
        q: &[f32],
        k: &[f32],
        sk: usize,
        i: usize,
    ) -> Vec<f64> {
        let n = p.layout.n_q_present();
        let mut acc = vec![0.0f64; sk];
        for hp in 0..n {
            for (a, w) in acc.iter_mut().zip(reference_probs(p, q, k, sk, hp, i)) {
                *a += w / n as f64;
            }
        }
        acc
    }

    /// Tolerance: inputs are O(1) (|q| ≤ 2, |k|, |v| ≤ 1), outputs are convex combinations
    /// of v. f32 scores over d ≤ 256 terms and f32 softmax/accumulation over ≤ 257 keys give
    /// errors of ≤ 3e-7 (measured); 2e-6 absolute leaves margin for other shapes.
    const TOL: f64 = 2e-6;

    struct Case<'a> {
        name: &'a str,
        sq: usize,
        sk: usize,
        layout: HeadLayout<'a>,
        mask: Mask<'a>,
        key_valid: Option<&'a [bool]>,
        scale: Option<f32>,
    }

    fn check(case: &Case<'_>) -> f64 {
        let p = AttentionParams {
            layout: case.layout,
            mask: case.mask,
            key_valid: case.key_valid,
            scale: case.scale,
        };
        let d = case.layout.head_dim;
        let qs = case.layout.n_q_present() * d;
        let kvs = case.layout.n_kv_present() * d;
        let seed = (case.sq * 1000 + case.sk * 10 + d) as u64;
        let q = data(case.sq * qs, seed, 2.0);
        let k = data(case.sk * kvs, seed + 1, 1.0);
        let v = data(case.sk * kvs, seed + 2, 1.0);
        let want = reference(&p, &q, &k, &v, case.sq, case.sk);
        let want_energy: Vec<f64> = (0..qs)
            .map(|c| (0..case.sq).map(|i| want[i * qs + c].powi(2)).sum())
            .collect();
        let mut worst = 0.0f64;
        // FastV's row: the last query (the one FastV reads), and the first (under a causal
        // mask it sees one key only, or none with an offset-free padding mask); then up to 7
        // more (VLA-Cache's text rows), so that a kv slot's (query, head) pairs fill more
        // than one B panel with several heads per slot.
        let mut probe_rows = vec![case.sq - 1, 0];
        let more = (1..case.sq.saturating_sub(1)).step_by((case.sq / 7).max(1));
        probe_rows.extend(more.take(7));
        probe_rows.dedup();
        let want_received: Vec<Vec<f64>> = probe_rows
            .iter()
            .map(|&i| reference_received(&p, &q, &k, case.sk, i))
            .collect();
        for cpu in cpus() {
            let call = |out: &mut [f32],
                        energy: Option<&mut [f32]>,
                        received: Option<ReceivedAttention<'_>>| {
                attention(
                    &cpu, &p, &q, &k, &v, case.sq, case.sk, out, energy, received,
                )
            };
            let mut out = vec![f32::NAN; case.sq * qs];
            let mut energy = vec![0.5f32; qs];
            call(&mut out, Some(&mut energy), None).unwrap();
            for (&i, want_r) in probe_rows.iter().zip(&want_received).take(2) {
                let mut again = vec![f32::NAN; case.sq * qs];
                let mut received = vec![f32::NAN; case.sk];
                let probe = ReceivedAttention {
                    queries: &[i],
                    out: &mut received,
                };
                call(&mut again, None, Some(probe)).unwrap();
                assert_eq!(
                    again.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    out.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    "{} {cpu:?}: the received output changed the attention output",
                    case.name
                );
                for (j, (&g, &w)) in received.iter().zip(want_r).enumerate() {
                    assert!(
                        (g as f64 - w).abs() <= TOL,
                        "{} {cpu:?}: received[{j}] of query {i} = {g}, want {w}",
                        case.name
                    );
                }
            }
            // All probe rows in one call: row r of the output is query probe_rows[r].
            let mut rows = vec![f32::NAN; probe_rows.len() * case.sk];
            let mut again = vec![f32::NAN; case.sq * qs];
            let probe = ReceivedAttention {
                queries: &probe_rows,
                out: &mut rows,
            };
            call(&mut again, None, Some(probe)).unwrap();
            for (r, want_r) in want_received.iter().enumerate() {
                for (j, &w) in want_r.iter().enumerate() {
                    let g = rows[r * case.sk + j];
                    assert!(
                        (g as f64 - w).abs() <= TOL,
                        "{} {cpu:?}: rows[{r}][{j}] = {g}, want {w}",
                        case.name
                    );
                }
            }
            for (idx, (&g, &w)) in out.iter().zip(&want).enumerate() {
                let err = (g as f64 - w).abs();
                worst = worst.max(err);
                assert!(
                    err <= TOL,
                    "{} {cpu:?}: out[{}, {}] = {g}, want {w}",
                    case.name,
                    idx / qs,
                    idx % qs
                );
            }
            // Energy accumulates the brute-force sum of the output's squares onto 0.5.
            for (c, &e) in energy.iter().enumerate() {
                let from_out: f64 = 0.5
                    + (0..case.sq)
                        .map(|i| (out[i * qs + c] as f64).powi(2))
                        .sum::<f64>();
                assert!(
                    (e as f64 - from_out).abs() <= 1e-6 * from_out,
                    "{} energy[{c}]",
                    case.name
                );
                let tol = 2.0 * TOL * (0..case.sq).map(|i| want[i * qs + c].abs()).sum::<f64>()
                    + 1e-6 * from_out;
                assert!(
                    (e as f64 - 0.5 - want_energy[c]).abs() <= tol,
                    "{} energy",
                    case.name
                );
            }
        }
        worst
    }

    #[test]
    fn all_masks_shapes_and_head_layouts_match_f64() {
        let shapes = [
            (1usize, 1usize),
            (7, 7),
            (63, 65),
            (65, 63),
            (1, 257),
            (7, 130),
        ];
        let layouts = [
            ("mha", HeadLayout::dense(3, 3, 24)),
            ("gqa", HeadLayout::dense(4, 2, 8)),
            ("mqa", HeadLayout::dense(4, 1, 64)),
            // Head dims off the 8-wide transposes: a tail after one block, and no block.
            ("mha-d13", HeadLayout::dense(2, 2, 13)),
            ("gqa-d5", HeadLayout::dense(4, 2, 5)),
        ];
        for &(sq, sk) in &shapes {
            // A KV cache: queries are the last sq positions when sq ≤ sk.
            let offset = sk.saturating_sub(sq);
            let q_groups: Vec<u32> = (0..sq).map(|i| ((i + offset) / 5).min(3) as u32).collect();
            let k_groups: Vec<u32> = (0..sk).map(|j| (j / 5).min(3) as u32).collect();
            let valid: Vec<bool> = (0..sk).map(|j| j % 7 != 3).collect();
            // Causal over some positions of a whole sequence (VLA-Cache): query i sits at
            // position ⌊i·sk/sq⌋ and attends keys j ≤ it — ascending groups, whose tiles
            // past the panel's last position are skipped; and the same groups out of order.
            let at: Vec<u32> = (0..sq).map(|i| (i * sk / sq) as u32).collect();
            let keys: Vec<u32> = (0..sk as u32).collect();
            let shuffled: Vec<u32> = at.iter().rev().copied().collect();
            let masks = [
                ("full", Mask::Full),
                ("causal", Mask::Causal { offset }),
                ("causal0", Mask::Causal { offset: 0 }),
                (
                    "block",
                    Mask::Block {
                        q_groups: &q_groups,
                        k_groups: &k_groups,
                    },
                ),
                (
                    "positions",
                    Mask::Block {
                        q_groups: &at,
                        k_groups: &keys,
                    },
                ),
                (
                    "unordered",
                    Mask::Block {
                        q_groups: &shuffled,
                        k_groups: &keys,
                    },
                ),
            ];
            for (lname, layout) in layouts {
                for (mname, mask) in masks {
                    for pad in [None, Some(&valid[..])] {
                        let name = format!("{lname} {mname} pad={} {sq}x{sk}", pad.is_some());
                        let w = check(&Case {
                            name: &name,
                            sq,
                            sk,
                            layout,
                            mask,
                            key_valid: pad,
                            scale: None,
                        });
                        assert!(w <= TOL);
                    }
                }
            }
        }
    }

    #[test]
    fn large_head_dims_and_long_sequences() {
        // Llama-like (d 128), Gemma-like MQA (d 256, 8:1), SigLIP-like odd d 72, and 257 tokens.
        let valid: Vec<bool> = (0..257).map(|j| j < 200).collect();
        let cases = [
            (
                "mha d128 causal",
                257,
                257,
                HeadLayout::dense(2, 2, 128),
                Mask::Causal { offset: 0 },
                None,
            ),
            (
                "mqa d256 full pad",
                50,
                257,
                HeadLayout::dense(8, 1, 256),
                Mask::Full,
                Some(&valid[..]),
            ),
            (
                "mha d72 full",
                257,
                257,
                HeadLayout::dense(2, 2, 72),
                Mask::Full,
                None,
            ),
            (
                "gqa d64 kvcache",
                65,
                257,
                HeadLayout::dense(4, 2, 64),
                Mask::Causal { offset: 192 },
                None,
            ),
        ];
        for (name, sq, sk, layout, mask, key_valid) in cases {
            let w = check(&Case {
                name,
                sq,
                sk,
                layout,
                mask,
                key_valid,
                scale: None,
            });
            eprintln!("{name}: worst abs error {w:.2e}");
        }
        // A custom scale (Gemma's query_pre_attn_scalar-style) changes the result as specified.
        check(&Case {
            name: "scale",
            sq: 7,
            sk: 65,
            layout: HeadLayout::dense(2, 1, 64),
            mask: Mask::Full,
            key_valid: None,
            scale: Some(0.37),
        });
    }

    /// π0.5: prefix [3 image/text tokens valid, 2 padding], suffix of 4 action tokens;
    /// ar_mask prefix 0…, suffix [1, 0, 0, 0] → groups cumsum: prefix 0, suffix 1.
    #[test]
    fn pi05_prefix_suffix_kv_cache_mask() {
        let q_groups = [1u32; 4];
        let k_groups = [0u32, 0, 0, 0, 0, 1, 1, 1, 1];
        let valid = [true, true, true, false, false, true, true, true, true];
        let name = "pi05 suffix";
        check(&Case {
            name,
            sq: 4,
            sk: 9,
            layout: HeadLayout::dense(8, 1, 256),
            mask: Mask::Block {
                q_groups: &q_groups,
                k_groups: &k_groups,
            },
            key_valid: Some(&valid),
            scale: None,
        });
        // And the prefix pass itself: bidirectional among valid prefix tokens.
        let g = [0u32; 5];
        check(&Case {
            name: "pi05 prefix",
            sq: 5,
            sk: 5,
            layout: HeadLayout::dense(8, 1, 256),
            mask: Mask::Block {
                q_groups: &g,
                k_groups: &g,
            },
            key_valid: Some(&valid[..5]),
            scale: None,
        });
    }

    /// Keys split into a packed prefix and the call's own keys give the attention over
    /// all of them, for every mask, padding and head layout, on every ISA.
    #[test]
    fn packed_prefix_plus_own_keys_match_f64() {
        let layouts = [
            ("mha", HeadLayout::dense(3, 3, 24)),
            ("gqa", HeadLayout::dense(4, 2, 8)),
            ("mqa", HeadLayout::dense(8, 1, 48)),
        ];
        for (lname, layout) in layouts {
            let d = layout.head_dim;
            let kvs = layout.n_kv_present() * d;
            let qs = layout.n_q_present() * d;
            for &(np, sq) in &[(0usize, 3usize), (1, 5), (95, 50), (97, 7), (200, 50)] {
                let sk = np + sq;
                let seed = (np * 100 + sq + d) as u64;
                let q = data(sq * qs, seed, 2.0);
                let k = data(sk * kvs, seed + 1, 1.0);
                let v = data(sk * kvs, seed + 2, 1.0);
                let valid: Vec<bool> = (0..sk).map(|j| j % 11 != 4).collect();
                let q_groups = vec![1u32; sq];
                let k_groups: Vec<u32> = (0..sk).map(|j| u32::from(j >= np)).collect();
                let masks = [
                    ("full", Mask::Full, None),
                    ("full pad", Mask::Full, Some(&valid[..])),
                    ("causal", Mask::Causal { offset: np }, None),
                    (
                        "block pad",
                        Mask::Block {
                            q_groups: &q_groups,
                            k_groups: &k_groups,
                        },
                        Some(&valid[..]),
                    ),
                ];
                for (mname, mask, key_valid) in masks {
                    let p = AttentionParams {
                        layout,
                        mask,
                        key_valid,
                        scale: None,
                    };
                    let want = reference(&p, &q, &k, &v, sq, sk);
                    for cpu in cpus() {
                        let (pk, own_k) = k.split_at(np * kvs);
                        let (pv, own_v) = v.split_at(np * kvs);
                        let n_kv = layout.n_kv_present();
                        let prefix = PackedKv::pack(&cpu, n_kv, d, pk, pv, np).unwrap();
                        assert_eq!(prefix.tokens(), np);
                        let mut out = vec![f32::NAN; sq * qs];
                        let mut received = vec![f32::NAN; sk];
                        let probe = ReceivedAttention {
                            queries: &[sq - 1],
                            out: &mut received,
                        };
                        attention_with_prefix(
                            &cpu,
                            &p,
                            &q,
                            &prefix,
                            own_k,
                            own_v,
                            sq,
                            sq,
                            &mut out,
                            None,
                            Some(probe),
                        )
                        .unwrap();
                        let want_r = reference_received(&p, &q, &k, sk, sq - 1);
                        for (j, (&g, &w)) in received.iter().zip(&want_r).enumerate() {
                            assert!(
                                (g as f64 - w).abs() <= TOL,
                                "{lname} {mname} prefix {np}: received[{j}] {g} vs {w}"
                            );
                        }
                        for (idx, (&g, &w)) in out.iter().zip(&want).enumerate() {
                            assert!(
                                (g as f64 - w).abs() <= TOL,
                                "{lname} {mname} prefix {np} + {sq} {cpu:?}: out[{idx}] {g} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_packed_prefix_from_another_isa_or_head_layout_is_refused() {
        let portable = Cpu::with_isa(Isa::Portable, Some(1)).unwrap();
        let (k, v) = (data(10 * 16, 1, 1.0), data(10 * 16, 2, 1.0));
        let prefix = PackedKv::pack(&portable, 1, 16, &k, &v, 10).unwrap();
        let q = data(2 * 4 * 16, 3, 1.0);
        let mut out = vec![0.0f32; 2 * 4 * 16];
        let own = (&k[..2 * 16], &v[..2 * 16]);
        let p = AttentionParams::new(HeadLayout::dense(4, 1, 16), Mask::Full);
        for isa in Isa::available().into_iter().filter(|&i| i != Isa::Portable) {
            let cpu = Cpu::with_isa(isa, Some(1)).unwrap();
            let err = attention_with_prefix(
                &cpu, &p, &q, &prefix, own.0, own.1, 2, 2, &mut out, None, None,
            )
            .unwrap_err();
            assert!(err.to_string().contains("packed for portable"), "{err}");
        }
        let p2 = AttentionParams::new(HeadLayout::dense(4, 2, 8), Mask::Full);
        let err = attention_with_prefix(
            &portable,
            &p2,
            &q[..2 * 4 * 8],
            &prefix,
            own.0,
            own.1,
            2,
            2,
            &mut out[..64],
            None,
            None,
        )
        .unwrap_err();
        assert!(err.to_string().contains("1 kv heads of 16"), "{err}");
        assert!(matches!(
            PackedKv::pack(&portable, 1, 16, &k[..150], &v, 10),
            Err(KernelError::Length { operand: "k", .. })
        ));
    }

    #[test]
    fn fully_masked_rows_are_zero() {
        let cpu_list = cpus();
        let layout = HeadLayout::dense(2, 2, 8);
        let (sq, sk) = (3, 70);
        let q = data(sq * 16, 1, 1.0);
        let k = data(sk * 16, 2, 1.0);
        let v = data(sk * 16, 3, 1.0);
        // Causal from offset 0 with key 0 invalid: query 0 has no admissible key.
        let mut valid = vec![true; sk];
        valid[0] = false;
        // Block: query group 0 below every key group.
        let qg = [0u32, 1, 2];
        let kg = vec![1u32; sk];
        let none = vec![false; sk];
        let cases: [(AttentionParams<'_>, &[usize]); 3] = [
            (
                AttentionParams {
                    key_valid: Some(&valid),
                    ..AttentionParams::new(layout, Mask::Causal { offset: 0 })
                },
                &[0],
            ),
            (
                AttentionParams::new(
                    layout,
                    Mask::Block {
                        q_groups: &qg,
                        k_groups: &kg,
                    },
                ),
                &[0],
            ),
            (
                AttentionParams {
                    key_valid: Some(&none),
                    ..AttentionParams::new(layout, Mask::Full)
                },
                &[0, 1, 2],
            ),
        ];
        for cpu in &cpu_list {
            for (p, dead) in &cases {
                let mut out = vec![f32::NAN; sq * 16];
                let mut energy = vec![0.0; 16];
                attention(
                    cpu,
                    p,
                    &q,
                    &k,
                    &v,
                    sq,
                    sk,
                    &mut out,
                    Some(&mut energy),
                    None,
                )
                .unwrap();
                assert!(out.iter().all(|x| x.is_finite()));
                for &r in *dead {
                    assert!(out[r * 16..(r + 1) * 16].iter().all(|&x| x == 0.0));
                }
                for r in (0..sq).filter(|r| !dead.contains(r)) {
                    assert!(out[r * 16..(r + 1) * 16].iter().any(|&x| x != 0.0));
                }
                if dead.len() == sq {
                    assert!(energy.iter().all(|&e| e == 0.0));
                }
            }
            // No keys at all.
            let mut out = vec![f32::NAN; 16];
            let p = AttentionParams::new(layout, Mask::Full);
            attention(cpu, &p, &q[..16], &[], &[], 1, 0, &mut out, None, None).unwrap();
            assert!(out.iter().all(|&x| x == 0.0));
        }
    }

    /// Pruned heads give exactly the dense result restricted to those heads (same arithmetic
    /// per head), for MHA pruned together and for GQA/MQA with all kv heads.
    #[test]
    fn pruned_heads_equal_dense_restricted() {
        let (sq, sk, d) = (65, 70, 24);
        for (nq, nkv, kept) in [
            (6usize, 6usize, vec![0u32, 2, 5]),
            (8, 2, vec![1, 2, 3, 6]),
            (8, 1, vec![0, 7]),
            (4, 4, vec![3]),
        ] {
            let q = data(sq * nq * d, 10, 2.0);
            let k = data(sk * nkv * d, 11, 1.0);
            let v = data(sk * nkv * d, 12, 1.0);
            let valid: Vec<bool> = (0..sk).map(|j| j % 5 != 1).collect();
            let gather = |x: &[f32], heads: usize, keep: &[u32]| -> Vec<f32> {
                x.chunks_exact(heads * d)
                    .flat_map(|row| {
                        keep.iter().flat_map(move |&h| {
                            row[h as usize * d..(h as usize + 1) * d].iter().copied()
                        })
                    })
                    .collect()
            };
            let qk = gather(&q, nq, &kept);
            for cpu in cpus() {
                for mask in [Mask::Full, Mask::Causal { offset: 5 }] {
                    let dense = AttentionParams {
                        key_valid: Some(&valid),
                        ..AttentionParams::new(HeadLayout::dense(nq, nkv, d), mask)
                    };
                    let mut full = vec![0.0; sq * nq * d];
                    let mut e_full = vec![0.0; nq * d];
                    attention(
                        &cpu,
                        &dense,
                        &q,
                        &k,
                        &v,
                        sq,
                        sk,
                        &mut full,
                        Some(&mut e_full),
                        None,
                    )
                    .unwrap();
                    let want = gather(&full, nq, &kept);
                    let want_e: Vec<f32> = gather(&e_full, nq, &kept);
                    let mut kvs = vec![KvHeads::All];
                    if nq == nkv {
                        kvs.push(KvHeads::SameAsQuery);
                    }
                    for kvh in kvs {
                        let layout = HeadLayout {
                            q_heads: Some(&kept),
                            kv: kvh,
                            ..HeadLayout::dense(nq, nkv, d)
                        };
                        let (kk, vv) = match kvh {
                            KvHeads::SameAsQuery => {
                                (gather(&k, nkv, &kept), gather(&v, nkv, &kept))
                            }
                            KvHeads::All => (k.clone(), v.clone()),
                        };
                        let p = AttentionParams { layout, ..dense };
                        let mut out = vec![0.0; sq * kept.len() * d];
                        let mut e = vec![0.0; kept.len() * d];
                        attention(
                            &cpu,
                            &p,
                            &qk,
                            &kk,
                            &vv,
                            sq,
                            sk,
                            &mut out,
                            Some(&mut e),
                            None,
                        )
                        .unwrap();
                        assert_eq!(out, want, "{cpu:?} {nq}/{nkv} {kept:?} {kvh:?}");
                        assert_eq!(e, want_e, "{cpu:?} energy {nq}/{nkv} {kvh:?}");
                    }
                }
            }
        }
    }

    /// A call with only some query rows (and [`Mask::for_queries`]) gives exactly those rows
    /// of the call with all of them: what a layer relies on when it computes only the rows
    /// anything reads.
    #[test]
    fn query_rows_alone_equal_those_rows_of_the_whole_call() {
        let (sq, sk, nq, nkv, d) = (70, 70, 4, 2, 24);
        let q = data(sq * nq * d, 20, 2.0);
        let k = data(sk * nkv * d, 21, 1.0);
        let v = data(sk * nkv * d, 22, 1.0);
        let valid: Vec<bool> = (0..sk).map(|j| j % 7 != 3).collect();
        let groups: Vec<u32> = (0..sq as u32).map(|i| i / 9).collect();
        for cpu in cpus() {
            for mask in [
                Mask::Full,
                Mask::Causal { offset: 0 },
                Mask::Block {
                    q_groups: &groups,
                    k_groups: &groups,
                },
            ] {
                let all = AttentionParams {
                    key_valid: Some(&valid),
                    ..AttentionParams::new(HeadLayout::dense(nq, nkv, d), mask)
                };
                let mut full = vec![0.0; sq * nq * d];
                attention(&cpu, &all, &q, &k, &v, sq, sk, &mut full, None, None).unwrap();
                for rows in [0..70, 14..70, 69..70, 3..9, 0..1] {
                    let n = rows.len();
                    let p = AttentionParams {
                        mask: mask.for_queries(rows.clone()).unwrap(),
                        ..all
                    };
                    let qr = &q[rows.start * nq * d..rows.end * nq * d];
                    let mut out = vec![0.0; n * nq * d];
                    attention(&cpu, &p, qr, &k, &v, n, sk, &mut out, None, None).unwrap();
                    let want = &full[rows.start * nq * d..rows.end * nq * d];
                    assert_eq!(out, want, "{cpu:?} {mask:?} rows {rows:?}");
                }
            }
        }
        let block = Mask::Block {
            q_groups: &groups[..3],
            k_groups: &groups,
        };
        assert!(block.for_queries(2..4).is_none(), "past the query groups");
    }

    /// The keys a call packs for itself go into buffers the calling thread keeps: a call
    /// after a larger one (stale floats where its padding lies: a partial key tile,
    /// channels past `d`) computes the bits a fresh thread does.
    #[test]
    fn reused_pack_buffers_leave_no_stale_padding() {
        let run = |cpu: &Cpu, (sq, sk, nkv, d): (usize, usize, usize, usize), amp: f32| {
            let p = AttentionParams::new(HeadLayout::dense(nkv, nkv, d), Mask::Full);
            let q = data(sq * nkv * d, 30 + d as u64, amp);
            let k = data(sk * nkv * d, 31 + sk as u64, amp);
            let v = data(sk * nkv * d, 32 + sk as u64, amp);
            let mut out = vec![0.0; sq * nkv * d];
            attention(cpu, &p, &q, &k, &v, sq, sk, &mut out, None, None).unwrap();
            out
        };
        let big = (40, 300, 4, 64);
        // A partial last tile and 20 channels (padded to 24 for mr 6 and 12); whole
        // tiles of 96 keys with the channel padding only.
        for small in [(9, 37, 2, 20), (5, 192, 3, 20)] {
            for cpu in cpus() {
                let fresh =
                    std::thread::scope(|s| s.spawn(|| run(&cpu, small, 1.0)).join()).unwrap();
                run(&cpu, big, 1e3);
                assert_eq!(run(&cpu, small, 1.0), fresh, "{cpu:?} {small:?}");
            }
        }
    }

    #[test]
    fn shape_errors_are_reported_not_panics() {
        let cpu = Cpu::new(Some(1));
        let (sq, sk, d) = (2, 3, 8);
        let q = vec![0.0; sq * 2 * d];
        let k = vec![0.0; sk * 2 * d];
        let mut out = vec![0.0; sq * 2 * d];
        let ok = AttentionParams::new(HeadLayout::dense(2, 2, d), Mask::Full);
        assert!(attention(&cpu, &ok, &q, &k, &k, sq, sk, &mut out, None, None).is_ok());
        let run = |p: AttentionParams<'_>,
                   q: &[f32],
                   k: &[f32],
                   out: &mut [f32],
                   e: Option<&mut [f32]>| {
            attention(&cpu, &p, q, k, k, sq, sk, out, e, None)
        };
        let bad_layouts = [
            HeadLayout::dense(3, 2, d),
            HeadLayout::dense(0, 1, d),
            HeadLayout::dense(2, 2, 0),
            HeadLayout {
                kv: KvHeads::SameAsQuery,
                ..HeadLayout::dense(4, 2, d)
            },
            HeadLayout {
                q_heads: Some(&[1, 0]),
                ..HeadLayout::dense(2, 2, d)
            },
            HeadLayout {
                q_heads: Some(&[0, 2]),
                ..HeadLayout::dense(2, 2, d)
            },
        ];
        for layout in bad_layouts {
            let p = AttentionParams { layout, ..ok };
            assert!(run(p, &q, &k, &mut out, None).is_err(), "{layout:?}");
        }
        assert!(run(ok, &q[1..], &k, &mut out, None).is_err());
        assert!(run(ok, &q, &k[1..], &mut out, None).is_err());
        assert!(run(ok, &q, &k, &mut out[1..], None).is_err());
        assert!(run(ok, &q, &k, &mut out, Some(&mut [0.0; 3])).is_err());
        for (queries, len) in [(&[0][..], sk - 1), (&[sq][..], sk), (&[0, 1][..], sk)] {
            let mut r = vec![0.0; len];
            let probe = ReceivedAttention {
                queries,
                out: &mut r,
            };
            let e = attention(&cpu, &ok, &q, &k, &k, sq, sk, &mut out, None, Some(probe));
            assert!(e.unwrap_err().to_string().contains("received"));
        }
        let g = [0u32; 2];
        let p = AttentionParams::new(
            HeadLayout::dense(2, 2, d),
            Mask::Block {
                q_groups: &g,
                k_groups: &g,
            },
        );
        assert!(run(p, &q, &k, &mut out, None).is_err());
        let p = AttentionParams {
            key_valid: Some(&[true; 2]),
            ..ok
        };
        assert!(run(p, &q, &k, &mut out, None).is_err());
        let p = AttentionParams {
            scale: Some(f32::INFINITY),
            ..ok
        };
        assert!(run(p, &q, &k, &mut out, None).is_err());
    }
}
