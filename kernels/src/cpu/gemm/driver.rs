//! BLIS-style blocking and threading shared by [`gemm`](super::gemm) and the fused gated
//! MLP.
//!
//! Loop nest of one thread's part (rows `R`, B panels `P`):
//! ```text
//! for jc in P step nc/nr            // B block: nc columns, packed once per (jc, pc)
//!   for pc in 0..K step kc          //   and reused for every A block below
//!     pack B[pc.., jc..]  -> L3/L2
//!     for ic in R step mc
//!       pack A[ic.., pc..] -> L2
//!       for jr in panels of the block      // B micro-panel (kc × nr) stays in L1
//!         for ir in micro-panels of A      // A micro-panel streams from L2
//!           microkernel (mr × nr tile)
//! ```
//! Threads split the B panels or the rows, whichever leaves the busiest thread the least
//! work, packing included (see [`split_panels`]): M = 50 (π0.5's expert) and M = 300 or
//! 605 with N ≥ 1024 split the panels, so each thread packs only its own columns of B; a
//! ViT's N = 128 projections split the rows, so each thread packs only its own rows of A.
//! Split by panels, every thread reads all of A: where A is large but cache-sized
//! ([`SHARED_A_MIN`], [`SHARED_A_MAX`]) the threads first pack it together, once, into one
//! buffer that all their parts read ([`SharedA`]), instead of each packing all of it.
//! Products of one A (an attention layer's q, k and v) can share that packing and one
//! split of all their panels ([`execute_shared_input`]).
//! Pack buffers are thread-local and reused across calls; the parts, one per thread, run
//! on [`Cpu::team`] through [`Team::run_balanced`](crate::cpu::team::Team::run_balanced),
//! which gives more units to the thread that has been finishing first.

use std::cell::RefCell;
use std::ops::Range;

use super::epilogue::{gated_tile, GateActivation, MAX_TILE_ROWS};
use super::microkernel::MicroKernel;
use super::pack::Lane;
use crate::cpu::disjoint::DisjointOut;
use crate::cpu::Cpu;
use crate::MatRef;

/// The logical `K × N` operand B of `Y = X · B`, before packing.
#[derive(Clone, Copy)]
pub(crate) enum BSource<'a> {
    /// `B[k, n] = w[sel(n), k]`, `w` row-major `N × K` (nn.Linear layout).
    Rows {
        w: MatRef<'a>,
        kept: Option<&'a [u32]>,
    },
    /// `B[k, n] = wt[sel(k), n]`, `wt` row-major `K × N` (transposed storage).
    KRows {
        wt: MatRef<'a>,
        kept: Option<&'a [u32]>,
    },
    /// Gate and up interleaved per micro-panel: panel `p` holds channels
    /// `[p·h, p·h + h)` (`h = nr/2`), lanes `0..h` from gate rows, lanes `h..nr` from up rows.
    Gated {
        gate: MatRef<'a>,
        up: MatRef<'a>,
        kept: Option<&'a [u32]>,
    },
    /// Already packed for this microkernel (see [`pack_all`]): depth block `pc` (depths
    /// `pc .. pc + kcb`) holds all `panels` micro-panels of `words(kcb) × nr`, one after
    /// another, at offset `words(pc) · panels · nr` (words: see [`MicroKernel::words`]).
    /// `gated`: the panels interleave gate and up as above.
    Packed {
        data: &'a [f32],
        panels: usize,
        gated: bool,
    },
}

#[inline]
fn sel(kept: Option<&[u32]>, i: usize) -> usize {
    kept.map_or(i, |k| k[i] as usize)
}

/// What happens to a finished tile.
#[derive(Clone, Copy)]
pub(crate) enum Epilogue<'a> {
    /// `Y = X·B (+ bias[sel(n)])`.
    Store {
        bias: Option<&'a [f32]>,
        bias_kept: Option<&'a [u32]>,
    },
    /// `H[:, c] = act(gate) ⊙ up`, from a per-thread scratch holding the partial sums.
    Gated { act: GateActivation },
}

/// One product `out[m × ncols] = epilogue(X[m × k] · B)`; all lengths already validated.
pub(crate) struct Problem<'a> {
    pub x: &'a [f32],
    pub m: usize,
    pub k: usize,
    pub b: BSource<'a>,
    pub ncols: usize,
    pub epi: Epilogue<'a>,
}

impl Problem<'_> {
    fn cols_per_panel(&self, nr: usize) -> usize {
        match self.b {
            BSource::Gated { .. } | BSource::Packed { gated: true, .. } => nr / 2,
            _ => nr,
        }
    }

    fn bias_at(&self, c: usize) -> f32 {
        match self.epi {
            Epilogue::Store {
                bias: Some(b),
                bias_kept,
            } => b[sel(bias_kept, c)],
            _ => 0.0,
        }
    }
}

/// A growable f32 buffer whose slices start 64-byte aligned.
#[derive(Default)]
struct AlignedBuf(Vec<f32>);

impl AlignedBuf {
    fn get(&mut self, len: usize) -> &mut [f32] {
        if self.0.len() < len + 16 {
            self.0.resize(len + 16, 0.0);
        }
        let off = self.0.as_ptr().align_offset(64).min(15);
        &mut self.0[off..off + len]
    }
}

#[derive(Default)]
struct Bufs {
    a: AlignedBuf,
    b: AlignedBuf,
    scratch: AlignedBuf,
}

thread_local! {
    static BUFS: RefCell<Bufs> = RefCell::new(Bufs::default());
    /// The calling thread's [`SharedA`] buffer, apart from `BUFS`: the caller runs a part
    /// too, which borrows `BUFS` while the shared A is held.
    static SHARED_A: RefCell<AlignedBuf> = RefCell::new(AlignedBuf::default());
}

/// All of A packed for one call, read by every part: depth block `pc` holds the `panels`
/// micro-panels of `words(kcb) × mr`, one after another, at offset `words(pc) · panels ·
/// mr`; panel `p` is rows `p·mr ..` (the last zero-padded), exactly what each part's own
/// packing of those rows and depths would hold.
#[derive(Clone, Copy)]
struct SharedA<'a> {
    data: &'a [f32],
    panels: usize,
}

/// A split by panels packs A once for all threads from this many elements of A on
/// (OFT-mini's M = 600 × K = 512 has 307 200); below it (π0.5's expert, M = 50) a part's
/// own packing is cheaper than the extra fork and join.
pub(crate) const SHARED_A_MIN: usize = 1 << 16;
/// ... and up to this many (8 MiB of f32; OFT-mini's largest, 600 × 1376, is 825 600,
/// π0.5-mini's down projection, 816 × 3072, is past it): past it the
/// packed A no longer waits in the last-level cache between its packing and the parts'
/// reads, and the extra pass through memory (Llama-2-7B's down projection at M = 605
/// would write and read 27 MB) can cost what the second packing did. Not yet timed at
/// that size.
pub(crate) const SHARED_A_MAX: usize = 1 << 21;

/// Packs all of A (`m × k`, row-major) into `dst` in [`SharedA`]'s layout, the threads
/// of `cpu` each taking whole micro-panels of every depth block.
fn pack_shared_a(ker: &MicroKernel, cpu: &Cpu, x: &[f32], m: usize, k: usize, dst: &mut [f32]) {
    let (mr, kc) = (ker.mr, ker.blocking().kc);
    let panels = m.div_ceil(mr);
    // Units of `group` panels of one depth block, a few per thread.
    let group = panels.div_ceil(4 * cpu.threads()).max(1);
    let groups = panels.div_ceil(group);
    let blocks = k.div_ceil(kc);
    let base = DisjointOut(dst.as_mut_ptr());
    cpu.team().run(blocks * groups, |u| {
        let (b, g) = (u / groups, u % groups);
        let (pc, kcb) = (b * kc, kc.min(k - b * kc));
        let kw = ker.words(kcb);
        let p0 = g * group;
        let n = group.min(panels - p0);
        let off = ker.words(pc) * panels * mr + p0 * kw * mr;
        // SAFETY: unit (b, g) alone writes panels p0 .. p0 + n of block b, a range of
        // `dst` (sized `words(k) · panels · mr`) that no other unit covers; `run` returns
        // only when every unit has finished.
        let panel_run = unsafe { std::slice::from_raw_parts_mut(base.get().add(off), n * kw * mr) };
        let rows = p0 * mr..((p0 + n) * mr).min(m);
        ker.pack_a(panel_run, x, k, rows, pc..pc + kcb);
    });
}

fn with_bufs<R>(f: impl FnOnce(&mut Bufs) -> R) -> R {
    BUFS.with(|cell| match cell.try_borrow_mut() {
        Ok(mut b) => f(&mut b),
        Err(_) => f(&mut Bufs::default()),
    })
}

/// Below this many multiply-adds the call runs on the calling thread.
const PARALLEL_MIN_MACS: usize = 1 << 18;

/// Runs `prob`, writing `out` (`prob.m × prob.ncols`, row-major).
pub(crate) fn execute(cpu: &Cpu, prob: &Problem<'_>, out: &mut [f32]) {
    execute_with(MicroKernel::for_cpu(cpu), cpu, prob, out);
}

/// [`execute`] with an explicit microkernel (tests run other tile geometries with it).
pub(crate) fn execute_with(
    ker: &'static MicroKernel,
    cpu: &Cpu,
    prob: &Problem<'_>,
    out: &mut [f32],
) {
    debug_assert_eq!(out.len(), prob.m * prob.ncols);
    if prob.m == 0 || prob.ncols == 0 {
        return;
    }
    if prob.k == 0 {
        // An empty reduction: bias only (act(0)·0 = 0 for the gated form).
        for row in out.chunks_exact_mut(prob.ncols) {
            for (c, v) in row.iter_mut().enumerate() {
                *v = prob.bias_at(c);
            }
        }
        return;
    }
    let panels = prob.ncols.div_ceil(prob.cols_per_panel(ker.nr));
    let threads = cpu.threads();
    let ptr = DisjointOut(out.as_mut_ptr());
    if threads == 1 || prob.m * prob.k * prob.ncols < PARALLEL_MIN_MACS {
        with_bufs(|b| run_part(ker, prob, ptr, 0..prob.m, 0..panels, None, b));
        return;
    }
    let row_tiles = prob.m.div_ceil(ker.mr);
    let split_panels = split_panels(row_tiles, panels, threads, ker.mr, ker.nr);
    if split_panels
        && (SHARED_A_MIN..=SHARED_A_MAX).contains(&(prob.m * prob.k))
        && run_on_shared_a(ker, cpu, std::slice::from_ref(prob), &[ptr], &[panels])
    {
        return;
    }
    run_parts(ker, cpu, prob, ptr, panels, row_tiles, split_panels);
}

/// Runs products that read the same `x` (`m × k`), writing `outs[i]` for `probs[i]`.
/// Where one call over all their panels would split them by panels over a shared A
/// (`SHARED_A_MIN ..= SHARED_A_MAX`), they run as that one call ([`run_on_shared_a`]):
/// one packing, one fork and join and one boundary instead of one each. Otherwise each
/// runs as [`execute`]. Each output element is computed as `execute` computes it, so the
/// bits do not change.
pub(crate) fn execute_shared_input(cpu: &Cpu, probs: &[Problem<'_>], mut outs: Vec<&mut [f32]>) {
    let ker = MicroKernel::for_cpu(cpu);
    let Some(first) = probs.first() else { return };
    let (x, m, k) = (first.x, first.m, first.k);
    debug_assert!(probs.iter().all(|p| p.m == m && std::ptr::eq(p.x, x)));
    debug_assert!(probs
        .iter()
        .zip(&outs)
        .all(|(p, o)| o.len() == p.m * p.ncols));
    let panels: Vec<usize> = probs
        .iter()
        .map(|p| p.ncols.div_ceil(p.cols_per_panel(ker.nr)))
        .collect();
    let macs: usize = probs.iter().map(|p| m * p.k * p.ncols).sum();
    let one_call = cpu.threads() > 1
        && macs >= PARALLEL_MIN_MACS
        && probs.iter().all(|p| p.k == k && p.ncols > 0)
        && k > 0
        && split_panels(
            m.div_ceil(ker.mr),
            panels.iter().sum(),
            cpu.threads(),
            ker.mr,
            ker.nr,
        )
        && (SHARED_A_MIN..=SHARED_A_MAX).contains(&(m * k));
    let ptrs: Vec<DisjointOut> = outs
        .iter_mut()
        .map(|o| DisjointOut(o.as_mut_ptr()))
        .collect();
    if !(one_call && run_on_shared_a(ker, cpu, probs, &ptrs, &panels)) {
        for (prob, out) in probs.iter().zip(outs) {
            execute_with(ker, cpu, prob, out);
        }
    }
}

/// Packs the A that `probs` share once, into the calling thread's [`SHARED_A`], then runs
/// one balanced split over the panels of all of them, product after product (`panels[i]`
/// of product `i`, written through `outs[i]`). Returns false, having run nothing, when
/// that buffer is held: only a GEMM called from inside another's part finds it so.
fn run_on_shared_a(
    ker: &MicroKernel,
    cpu: &Cpu,
    probs: &[Problem<'_>],
    outs: &[DisjointOut],
    panels: &[usize],
) -> bool {
    let (x, m, k) = (probs[0].x, probs[0].m, probs[0].k);
    let row_tiles = m.div_ceil(ker.mr);
    SHARED_A.with(|cell| {
        let Ok(mut buf) = cell.try_borrow_mut() else {
            return false;
        };
        let a = buf.get(ker.words(k) * row_tiles * ker.mr);
        pack_shared_a(ker, cpu, x, m, k, a);
        let shared = SharedA {
            data: a,
            panels: row_tiles,
        };
        // Product `i` holds the panels `first .. first + panels[i]` of the call.
        cpu.team().run_balanced(panels.iter().sum(), |r| {
            let mut first = 0;
            for ((prob, &n), &out) in probs.iter().zip(panels).zip(outs) {
                let pans = r.start.max(first) - first..r.end.min(first + n).max(first) - first;
                if !pans.is_empty() {
                    // Disjoint ranges of the call's panels: disjoint columns of each
                    // product's output.
                    with_bufs(|b| run_part(ker, prob, out, 0..m, pans, Some(shared), b));
                }
                first += n;
            }
        });
        true
    })
}

/// The threaded call: one part per thread, of panels or of whole row tiles; the thread
/// that has been finishing first gets more of them (`Team::run_balanced`); each part
/// packs its own A.
fn run_parts(
    ker: &MicroKernel,
    cpu: &Cpu,
    prob: &Problem<'_>,
    ptr: DisjointOut,
    panels: usize,
    row_tiles: usize,
    split_panels: bool,
) {
    let units = if split_panels { panels } else { row_tiles };
    cpu.team().run_balanced(units, |r| {
        let (rows, pans) = if split_panels {
            (0..prob.m, r)
        } else {
            (
                (r.start * ker.mr).min(prob.m)..(r.end * ker.mr).min(prob.m),
                0..panels,
            )
        };
        if rows.is_empty() || pans.is_empty() {
            return;
        }
        // The ranges are disjoint, so each part covers a distinct set of rows or of panels
        // (hence output columns), and the parts write disjoint regions of `out`.
        with_bufs(|b| run_part(ker, prob, ptr, rows, pans, None, b))
    });
}

/// Whether `threads` threads split a product of `row_tiles` rows of `mr`-row tiles and
/// `panels` B panels (`nr` wide) by panels (else by rows): the split whose busiest thread
/// has the least work. Split by panels, a thread computes `⌈panels/threads⌉` panels of
/// every row tile, packs those B panels and packs all of A; split by rows, it computes
/// `⌈row_tiles/threads⌉` tile rows of every panel, packs all of B and packs only its A
/// micro-panels. Work is counted in tiles: packing one B panel (`nr` floats per depth)
/// as one tile, packing one A micro-panel (`mr` floats per depth) as ¾ · `mr/nr` tile.
/// The ¾ is measured (Zen 5, AVX-512 and AVX2, alternating both rules call by call): the
/// A-pack term turns the few-panel ViT projections (N = 128 or 192, 2–3 panels a thread)
/// to the rows, 7–15 % faster, and leaves the LLM's N = 512 projections (8 panels a
/// thread) on the panels, which counting an A float like a B float would not. Ties go to
/// the panels.
pub(crate) fn split_panels(
    row_tiles: usize,
    panels: usize,
    threads: usize,
    mr: usize,
    nr: usize,
) -> bool {
    let (row_part, panel_part) = (row_tiles.div_ceil(threads), panels.div_ceil(threads));
    // In units of 1/(4·nr) tile: a tile is 4·nr of them, an A micro-panel 3·mr.
    let by_panels = 4 * nr * panel_part * (row_tiles + 1) + 3 * mr * row_tiles;
    let by_rows = 4 * nr * (row_part * panels + panels) + 3 * mr * row_part;
    by_panels <= by_rows
}

/// Packs panels `[p0, p0 + jn)` of B for depths `[k0, k0 + kc)` into `dst` (panel stride
/// `words(kc) · nr`).
#[allow(clippy::too_many_arguments)]
fn pack_b_block(
    ker: &MicroKernel,
    b: BSource<'_>,
    ncols: usize,
    dst: &mut [f32],
    p0: usize,
    jn: usize,
    k0: usize,
    kc: usize,
) {
    let nr = ker.nr;
    if let BSource::KRows { wt, kept } = b {
        // Depth `k0 + kk` of the block is stored row `sel(k0 + kk)` of Wᵀ, from column
        // `p0 · nr` on: contiguous, so it is read as a run and dealt out to the panels.
        let cols = (jn * nr).min(ncols - p0 * nr);
        let row_start = |kk: usize| sel(kept, k0 + kk) * wt.cols + p0 * nr;
        ker.pack_krows(dst, kc, jn, wt.data, row_start, cols);
        return;
    }
    let mut lanes: [Option<Lane<'_>>; 32] = [None; 32];
    for (jp, panel) in dst
        .chunks_exact_mut(ker.words(kc) * nr)
        .take(jn)
        .enumerate()
    {
        let p = p0 + jp;
        match b {
            BSource::Rows { w, kept } => {
                for (j, lane) in lanes[..nr].iter_mut().enumerate() {
                    let col = p * nr + j;
                    *lane = (col < ncols).then(|| Lane {
                        view: w.data,
                        start: sel(kept, col) * w.cols + k0,
                    });
                }
                ker.pack_lanes(panel, kc, &lanes[..nr]);
            }
            BSource::Gated { gate, up, kept } => {
                let h = nr / 2;
                for (j, lane) in lanes[..nr].iter_mut().enumerate() {
                    let (mat, ch) = if j < h {
                        (gate, p * h + j)
                    } else {
                        (up, p * h + j - h)
                    };
                    *lane = (ch < ncols).then(|| Lane {
                        view: mat.data,
                        start: sel(kept, ch) * mat.cols + k0,
                    });
                }
                ker.pack_lanes(panel, kc, &lanes[..nr]);
            }
            BSource::KRows { .. } => unreachable!("packed above"),
            BSource::Packed { .. } => {
                unreachable!("a packed operand is read in place (run_part), never repacked")
            }
        }
    }
}

/// Packs all of `b` (`k` depths, `ncols` output columns) for `ker`, in the layout of
/// [`BSource::Packed`]; returns the data and the number of panels.
pub(crate) fn pack_all(
    ker: &MicroKernel,
    b: BSource<'_>,
    k: usize,
    ncols: usize,
    gated: bool,
) -> (Vec<f32>, usize) {
    let cpp = if gated { ker.nr / 2 } else { ker.nr };
    let panels = ncols.div_ceil(cpp);
    let kc = ker.blocking().kc;
    let words = |depths: usize| ker.words(depths) * panels * ker.nr;
    let mut data = vec![0.0f32; words(k)];
    for pc in (0..k).step_by(kc) {
        let kcb = kc.min(k - pc);
        // `pc` is a multiple of kc, so of the depths a word holds.
        let dst = &mut data[words(pc)..][..words(kcb)];
        pack_b_block(ker, b, ncols, dst, 0, panels, pc, kcb);
    }
    (data, panels)
}

/// One thread's part: output rows `rows`, B panels `pans`; A from `shared_a` (which
/// then holds all rows, and `rows` starts at 0) or packed here.
fn run_part(
    ker: &MicroKernel,
    prob: &Problem<'_>,
    out: DisjointOut,
    rows: Range<usize>,
    pans: Range<usize>,
    shared_a: Option<SharedA<'_>>,
    bufs: &mut Bufs,
) {
    let (mr, nr) = (ker.mr, ker.nr);
    let cpp = prob.cols_per_panel(nr);
    let ldo = prob.ncols;
    let blk = ker.blocking();
    let nc_panels = blk.nc / nr;
    let gated = match prob.epi {
        Epilogue::Gated { act } => Some(act),
        Epilogue::Store { .. } => None,
    };
    let has_bias = matches!(prob.epi, Epilogue::Store { bias: Some(_), .. });
    let lanes = ker.epilogue_lanes();

    if has_bias {
        let cols = pans.start * cpp..(pans.end * cpp).min(ldo);
        for r in rows.clone() {
            for c in cols.clone() {
                // SAFETY: (r, c) is inside this part's region of `out` (m × ncols).
                unsafe { *out.0.add(r * ldo + c) = prob.bias_at(c) };
            }
        }
    }

    // Panel depths in words: `kw` of a block of `kcb` depths (the same for f32 panels).
    let kw_max = ker.words(blk.kc.min(prob.k));
    let jn_max = nc_panels.min(pans.len());
    let packed = matches!(prob.b, BSource::Packed { .. });
    let bbuf = bufs.b.get(if packed { 0 } else { kw_max * nr * jn_max });
    let abuf = bufs.a.get(if shared_a.is_some() {
        0
    } else {
        kw_max * blk.mc.min(rows.len().next_multiple_of(mr))
    });
    // Gated: partial sums of this part's current B block, `rows_pad × lds`, full tiles only.
    let lds = jn_max * nr;
    let scratch = if gated.is_some() {
        bufs.scratch.get(rows.len().next_multiple_of(mr) * lds)
    } else {
        bufs.scratch.get(0)
    };
    let mut tile = [0.0f32; 32 * 32];

    for jc in pans.clone().step_by(nc_panels) {
        let jn = nc_panels.min(pans.end - jc);
        for pc in (0..prob.k).step_by(blk.kc) {
            let kcb = blk.kc.min(prob.k - pc);
            let kw = ker.words(kcb);
            let last_k = pc + kcb == prob.k;
            let bblock: &[f32] = match prob.b {
                BSource::Packed { data, panels, .. } => {
                    &data[ker.words(pc) * panels * nr + jc * kw * nr..][..jn * kw * nr]
                }
                b => {
                    pack_b_block(ker, b, prob.ncols, bbuf, jc, jn, pc, kcb);
                    bbuf
                }
            };
            for ic in rows.clone().step_by(blk.mc) {
                let mcb = blk.mc.min(rows.end - ic);
                let apanels = mcb.div_ceil(mr);
                let abuf: &[f32] = match shared_a {
                    Some(sa) => {
                        // `ic` is a multiple of `mc`, so of `mr`: its first panel.
                        let block = &sa.data[ker.words(pc) * sa.panels * mr..];
                        &block[(ic / mr) * kw * mr..][..apanels * mr * kw]
                    }
                    None => {
                        let abuf = &mut abuf[..apanels * mr * kw];
                        ker.pack_a(abuf, prob.x, prob.k, ic..ic + mcb, pc..pc + kcb);
                        abuf
                    }
                };
                for jr in 0..jn {
                    let bp = bblock[jr * kw * nr..].as_ptr();
                    let col0 = (jc + jr) * cpp;
                    let ncv = cpp.min(ldo - col0);
                    for ir in 0..apanels {
                        let ap = abuf[ir * mr * kw..].as_ptr();
                        let row0 = ic + ir * mr;
                        let mrv = mr.min(rows.end - row0);
                        if let Some(act) = gated {
                            let srow = row0 - rows.start;
                            let st = &mut scratch[srow * lds + jr * nr..];
                            // Only the panel's mrv rows are computed (and read below).
                            let run = ker.rows_kernel(mrv);
                            // SAFETY: `ap`/`bp` are full packed panels `kw` words deep; the
                            // scratch has `rows_pad` rows of `lds ≥ (jr+1)·nr` floats, so the
                            // full tile at (srow, jr·nr) is inside it.
                            unsafe { run(kw, ap, bp, st.as_mut_ptr(), lds, pc > 0) };
                            if last_k {
                                let mut outs: [&mut [f32]; MAX_TILE_ROWS] = Default::default();
                                for (i, o) in outs.iter_mut().enumerate().take(mrv) {
                                    // SAFETY: row row0+i < m, columns col0..col0+ncv < ncols:
                                    // inside this part's region, which no other part writes.
                                    *o = unsafe {
                                        std::slice::from_raw_parts_mut(
                                            out.0.add((row0 + i) * ldo + col0),
                                            ncv,
                                        )
                                    };
                                }
                                gated_tile(act, st, lds, cpp, &mut outs[..mrv], lanes);
                            }
                            continue;
                        }
                        let accumulate = pc > 0 || has_bias;
                        if ncv == nr && (mrv == mr || ker.edge.is_some()) {
                            // Straight into `out`: the full kernel, or an edge kernel that
                            // writes only the panel's mrv rows.
                            // SAFETY: full packed panels as above; rows 0..mrv of the tile at
                            // (row0, col0) lie inside `out` and inside this part's region.
                            unsafe {
                                (ker.rows_kernel(mrv))(
                                    kw,
                                    ap,
                                    bp,
                                    out.0.add(row0 * ldo + col0),
                                    ldo,
                                    accumulate,
                                )
                            };
                        } else {
                            let run = ker.rows_kernel(mrv);
                            // SAFETY: full panels; `tile` holds mr × nr ≤ 32 × 32 floats, and
                            // the kernel writes at most mr rows of it.
                            unsafe { run(kw, ap, bp, tile.as_mut_ptr(), nr, false) };
                            for i in 0..mrv {
                                for j in 0..ncv {
                                    // SAFETY: row0+i < m and col0+j < ncols, in this part.
                                    unsafe {
                                        let o = out.0.add((row0 + i) * ldo + col0 + j);
                                        let t = tile[i * nr + j];
                                        *o = if accumulate { *o + t } else { t };
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
