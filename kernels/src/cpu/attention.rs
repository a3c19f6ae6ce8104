//! Scaled dot-product attention, tiled with an online (flash-style) softmax: fp32 scores,
//! fp32 softmax statistics, fp32 accumulation.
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

use rayon::prelude::*;

use crate::cpu::activation::{exp1, Simd};
use crate::cpu::norm::fmadd;
use crate::cpu::reduce::channel_energy;
use crate::cpu::softmax::{exp_shift_sum, row_max};
use crate::cpu::Cpu;
use crate::error::{check_indices, check_len};
use crate::KernelError;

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
    fn q_head(&self, p: usize) -> usize {
        self.q_heads.map_or(p, |h| h[p] as usize)
    }

    /// Position in the k/v buffers of the kv head that present query head `p` reads.
    fn kv_slot(&self, p: usize) -> usize {
        match self.kv {
            KvHeads::SameAsQuery => p,
            KvHeads::All => self.q_head(p) / (self.n_q_heads / self.n_kv_heads),
        }
    }

    fn validate(&self) -> Result<(), KernelError> {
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

/// Key tile width of the online softmax.
const BK: usize = 64;
/// Largest query tile.
const BQ_MAX: usize = 32;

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
) -> Result<(), KernelError> {
    const OP: &str = "attention";
    let layout = &params.layout;
    layout.validate()?;
    let d = layout.head_dim;
    let q_stride = layout.n_q_present() * d;
    let kv_stride = layout.n_kv_present() * d;
    check_len(OP, "q", sq * q_stride, q.len())?;
    check_len(OP, "k", sk * kv_stride, k.len())?;
    check_len(OP, "v", sk * kv_stride, v.len())?;
    check_len(OP, "out", sq * q_stride, out.len())?;
    if let Mask::Block { q_groups, k_groups } = params.mask {
        check_len(OP, "q_groups", sq, q_groups.len())?;
        check_len(OP, "k_groups", sk, k_groups.len())?;
    }
    if let Some(kv) = params.key_valid {
        check_len(OP, "key_valid", sk, kv.len())?;
    }
    if let Some(e) = &energy {
        check_len(OP, "energy", q_stride, e.len())?;
    }
    let scale = params.scale.unwrap_or(1.0 / (d as f32).sqrt());
    if !scale.is_finite() {
        return Err(KernelError::Shape {
            op: OP,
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

    // Kᵀ per kv head in contiguous key tiles, zero-padded: kt[slot][tile][c][jj] with key
    // j = tile·BK + jj, so one tile's scores read one d × BK block.
    let n_tiles = sk.div_ceil(BK);
    let n_kv = layout.n_kv_present();
    let mut kt = vec![0.0f32; n_kv * n_tiles * d * BK];
    let transpose = |(slot, dst): (usize, &mut [f32])| {
        for (j, row) in k.chunks_exact(kv_stride).enumerate() {
            let block = &mut dst[(j / BK) * d * BK..];
            for (c, &x) in row[slot * d..(slot + 1) * d].iter().enumerate() {
                block[c * BK + j % BK] = x;
            }
        }
    };
    if cpu.threads() > 1 && n_kv > 1 && k.len() >= 65_536 {
        cpu.pool().install(|| {
            kt.par_chunks_mut(n_tiles * d * BK)
                .enumerate()
                .for_each(transpose)
        });
    } else {
        kt.chunks_mut(n_tiles * d * BK)
            .enumerate()
            .for_each(transpose);
    }

    let plan = Plan {
        layout,
        q,
        v,
        kt: &kt,
        sq,
        sk,
        n_tiles,
        d,
        q_stride,
        kv_stride,
        mask: params.mask,
        key_valid: params.key_valid,
        scale,
        simd: Simd::for_isa(cpu.isa()),
    };
    // Query tiles small enough that every thread gets a few.
    let bq = sq.div_ceil(4 * cpu.threads()).clamp(1, BQ_MAX);
    let run = |(t, tile): (usize, &mut [f32])| plan.tile(t * bq, tile);
    if cpu.threads() > 1 && sq > bq {
        cpu.pool()
            .install(|| out.par_chunks_mut(bq * q_stride).enumerate().for_each(run));
    } else {
        out.chunks_mut(bq * q_stride).enumerate().for_each(run);
    }
    if let Some(e) = energy {
        channel_energy(cpu, out, e)?;
    }
    Ok(())
}

/// Validated operands of one call.
struct Plan<'a> {
    layout: &'a HeadLayout<'a>,
    q: &'a [f32],
    v: &'a [f32],
    kt: &'a [f32],
    sq: usize,
    sk: usize,
    n_tiles: usize,
    d: usize,
    q_stride: usize,
    kv_stride: usize,
    mask: Mask<'a>,
    key_valid: Option<&'a [bool]>,
    scale: f32,
    simd: Simd,
}

impl Plan<'_> {
    /// Output rows `i0 .. i0 + tile.len() / q_stride`, all present heads.
    fn tile(&self, i0: usize, tile: &mut [f32]) {
        match self.simd {
            Simd::Scalar => self.tile_g::<false>(i0, tile),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx2` is only constructed after detecting AVX2 and FMA.
            Simd::Avx2 => unsafe { self.tile_avx2(i0, tile) },
            #[cfg(not(target_arch = "x86_64"))]
            Simd::Avx2 => unreachable!("Simd::Avx2 is never selected off x86-64"),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_avx2(&self, i0: usize, tile: &mut [f32]) {
        self.tile_g::<true>(i0, tile)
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

    /// Keys `j ≥` the returned bound are masked for every query of rows `i0..i1`.
    fn key_end(&self, i1: usize) -> usize {
        match self.mask {
            Mask::Causal { offset } => (offset + i1).min(self.sk),
            _ => self.sk,
        }
    }

    /// Whether the whole key tile `j0 .. j0 + BK` is admissible for query `i` without checks.
    #[inline(always)]
    fn tile_unmasked(&self, i: usize, j0: usize) -> bool {
        j0 + BK <= self.sk
            && self.key_valid.is_none()
            && match self.mask {
                Mask::Full => true,
                Mask::Causal { offset } => j0 + BK - 1 <= offset + i,
                Mask::Block { .. } => false,
            }
    }

    #[inline(always)]
    fn tile_g<const F: bool>(&self, i0: usize, tile: &mut [f32]) {
        let d = self.d;
        let nq = tile.len() / self.q_stride;
        debug_assert!(i0 + nq <= self.sq);
        let kend = self.key_end(i0 + nq);
        // Per query row: running max `m`, normaliser `l`, unnormalised output `acc`; the
        // scaled query rows of the current head in `qs`; one row of scores in `s`.
        let mut m = vec![f32::NEG_INFINITY; nq];
        let mut l = vec![0.0f32; nq];
        let mut acc = vec![0.0f32; nq * d];
        let mut qs = vec![0.0f32; nq * d];
        let mut s = [0.0f32; BK];
        let tile_len = d * BK;
        for p in 0..self.layout.n_q_present() {
            let slot = self.layout.kv_slot(p);
            let kt = &self.kt[slot * self.n_tiles * tile_len..][..self.n_tiles * tile_len];
            m.fill(f32::NEG_INFINITY);
            l.fill(0.0);
            acc.fill(0.0);
            for (r, qr) in qs.chunks_exact_mut(d).enumerate() {
                let src = &self.q[(i0 + r) * self.q_stride + p * d..][..d];
                qr.iter_mut()
                    .zip(src)
                    .for_each(|(a, &b)| *a = b * self.scale);
            }
            // Key tiles outside, query rows inside: a K/V tile stays in cache for all rows.
            for j0 in (0..kend).step_by(BK) {
                let ktile = &kt[(j0 / BK) * tile_len..][..tile_len];
                let nk = (kend - j0).min(BK);
                for r in 0..nq {
                    let i = i0 + r;
                    score_tile::<F>(&qs[r * d..(r + 1) * d], ktile, &mut s);
                    if !self.tile_unmasked(i, j0) {
                        for (jj, sv) in s.iter_mut().enumerate() {
                            let j = j0 + jj;
                            if j >= kend || !self.allowed(i, j) {
                                *sv = f32::NEG_INFINITY;
                            }
                        }
                    }
                    let tmax = row_max(self.simd, &s);
                    if tmax == f32::NEG_INFINITY {
                        continue; // nothing admissible in this tile
                    }
                    let m_new = m[r].max(tmax);
                    let corr = if m[r] == f32::NEG_INFINITY {
                        0.0
                    } else {
                        exp1(m[r] - m_new)
                    };
                    let sum = exp_shift_sum(self.simd, &mut s, m_new);
                    l[r] = l[r] * corr + sum;
                    let accr = &mut acc[r * d..(r + 1) * d];
                    if corr != 1.0 {
                        accr.iter_mut().for_each(|a| *a *= corr);
                    }
                    pv_accumulate::<F>(
                        &s[..nk],
                        self.v,
                        self.kv_stride,
                        j0 * self.kv_stride + slot * d,
                        accr,
                    );
                    m[r] = m_new;
                }
            }
            for r in 0..nq {
                let orow = &mut tile[r * self.q_stride + p * d..][..d];
                if l[r] > 0.0 {
                    let inv = 1.0 / l[r];
                    orow.iter_mut()
                        .zip(&acc[r * d..(r + 1) * d])
                        .for_each(|(o, &a)| *o = a * inv);
                } else {
                    orow.fill(0.0); // no admissible key
                }
            }
        }
    }
}

/// `s[jj] = Σ_c qs[c] · ktile[c·BK + jj]` for the `BK` keys of one tile (accumulators stay in
/// registers: `BK` lanes, one broadcast query value per step).
#[inline(always)]
fn score_tile<const F: bool>(qs: &[f32], ktile: &[f32], s: &mut [f32; BK]) {
    let mut a = [0.0f32; BK];
    for (krow, &qv) in ktile.chunks_exact(BK).zip(qs) {
        for l in 0..BK {
            a[l] = fmadd::<F>(qv, krow[l], a[l]);
        }
    }
    *s = a;
}

/// `acc[c] += Σ_jj p[jj] · v[base + jj·stride + c]`, channels in register blocks of 32,
/// then one of 16 and one of 8 (head dims such as 48 or 72 stay vectorized), then singles.
#[inline(always)]
fn pv_accumulate<const F: bool>(p: &[f32], v: &[f32], stride: usize, base: usize, acc: &mut [f32]) {
    let d = acc.len();
    let mut c0 = 0;
    while c0 + 32 <= d {
        pv_block::<F, 32>(p, v, stride, base + c0, &mut acc[c0..c0 + 32]);
        c0 += 32;
    }
    if c0 + 16 <= d {
        pv_block::<F, 16>(p, v, stride, base + c0, &mut acc[c0..c0 + 16]);
        c0 += 16;
    }
    if c0 + 8 <= d {
        pv_block::<F, 8>(p, v, stride, base + c0, &mut acc[c0..c0 + 8]);
        c0 += 8;
    }
    for c in c0..d {
        pv_block::<F, 1>(p, v, stride, base + c, &mut acc[c..c + 1]);
    }
}

/// One register block of [`pv_accumulate`]: `CB` channels read from `v[vbase + jj·stride ..]`.
/// Masked keys have `p = 0` and add `0 · v` (V rows are finite activations); a branch to skip
/// them costs more than the FMAs (it kept the block out of registers: ~25% of π0.5's expert
/// stage).
#[inline(always)]
fn pv_block<const F: bool, const CB: usize>(
    p: &[f32],
    v: &[f32],
    stride: usize,
    vbase: usize,
    acc: &mut [f32],
) {
    let mut a: [f32; CB] = acc.try_into().expect("CB channels");
    for (jj, &pj) in p.iter().enumerate() {
        let o = vbase + jj * stride;
        let vr: &[f32; CB] = v[o..o + CB].try_into().expect("CB channels");
        for l in 0..CB {
            a[l] = fmadd::<F>(pj, vr[l], a[l]);
        }
    }
    acc.copy_from_slice(&a);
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

    /// Naive attention in f64, straight from the definitions.
    #[allow(clippy::too_many_arguments)]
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
        let scale = p.scale.map_or(1.0 / (d as f64).sqrt(), |s| s as f64);
        let mut out = vec![0.0f64; sq * qs];
        for hp in 0..lay.n_q_present() {
            let h = lay.q_heads.map_or(hp, |x| x[hp] as usize);
            let slot = match lay.kv {
                KvHeads::SameAsQuery => hp,
                KvHeads::All => h / (lay.n_q_heads / lay.n_kv_heads),
            };
            for i in 0..sq {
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
                                .map(|c| {
                                    q[i * qs + hp * d + c] as f64 * k[j * kvs + slot * d + c] as f64
                                })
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
                    continue;
                }
                let w: Vec<f64> = sc
                    .iter()
                    .map(|s| s.map_or(0.0, |s| (s - mx).exp()))
                    .collect();
                let z: f64 = w.iter().sum();
                for c in 0..d {
                    out[i * qs + hp * d + c] = (0..sk)
                        .map(|j| w[j] * v[j * kvs + slot * d + c] as f64)
                        .sum::<f64>()
                        / z;
                }
            }
        }
        out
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
        for cpu in cpus() {
            let mut out = vec![f32::NAN; case.sq * qs];
            let mut energy = vec![0.5f32; qs];
            attention(
                &cpu,
                &p,
                &q,
                &k,
                &v,
                case.sq,
                case.sk,
                &mut out,
                Some(&mut energy),
            )
            .unwrap();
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
        ];
        for &(sq, sk) in &shapes {
            // A KV cache: queries are the last sq positions when sq ≤ sk.
            let offset = sk.saturating_sub(sq);
            let q_groups: Vec<u32> = (0..sq).map(|i| ((i + offset) / 5).min(3) as u32).collect();
            let k_groups: Vec<u32> = (0..sk).map(|j| (j / 5).min(3) as u32).collect();
            let valid: Vec<bool> = (0..sk).map(|j| j % 7 != 3).collect();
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
                attention(cpu, p, &q, &k, &v, sq, sk, &mut out, Some(&mut energy)).unwrap();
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
            attention(cpu, &p, &q[..16], &[], &[], 1, 0, &mut out, None).unwrap();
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
                        attention(&cpu, &p, &qk, &kk, &vv, sq, sk, &mut out, Some(&mut e)).unwrap();
                        assert_eq!(out, want, "{cpu:?} {nq}/{nkv} {kept:?} {kvh:?}");
                        assert_eq!(e, want_e, "{cpu:?} energy {nq}/{nkv} {kvh:?}");
                    }
                }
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
        assert!(attention(&cpu, &ok, &q, &k, &k, sq, sk, &mut out, None).is_ok());
        let run =
            |p: AttentionParams<'_>,
             q: &[f32],
             k: &[f32],
             out: &mut [f32],
             e: Option<&mut [f32]>| { attention(&cpu, &p, q, k, k, sq, sk, out, e) };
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
