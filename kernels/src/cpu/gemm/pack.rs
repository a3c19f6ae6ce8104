//! Packing of the A (activations) and B (weights) operands into micro-panels.
//!
//! Layout, decided here once for every microkernel:
//! - A block: `ceil(mc/mr)` micro-panels of `mr` rows; panel `p` holds, for `k = 0..kc`, the
//!   `mr` values `X[row0 + p·mr + i, k0 + k]` contiguously (`i = 0..mr`). Rows past the end of
//!   X are zero, so the microkernel always runs a full `mr × nr` tile.
//! - B block: micro-panels of `nr` columns; panel `p` holds, for `k = 0..kc`, the `nr`
//!   values `B[k0 + k, col0 + p·nr + j]` contiguously. Columns past the end are zero.
//! - Buffers start 64-byte aligned (for speed only: microkernels use unaligned loads).
//! - bf16-pair panels (the `vdpbf16ps` kernel, [`PanelFormat::Bf16Pairs`]): the same
//!   layouts with one 32-bit word where an f32 panel has one depth; word `kp` holds depths
//!   `2·kp` (low half) and `2·kp + 1` (high half) as bf16, rounded to nearest even, so a
//!   panel of `kc` depths is `⌈kc/2⌉` words deep and an odd last depth pairs with zero.
//!   The words live in the same `f32` buffers; only their bits are ever read.
//!
//! [`PanelFormat::Bf16Pairs`]: super::microkernel::PanelFormat::Bf16Pairs
//!
//! Weights are converted from their stored dtype here, and kept-index lists are applied
//! here: the microkernels only ever see dense panels, of f32 or of bf16 pairs.

use std::ops::Range;

use crate::{FloatDType, WeightView};

/// One column of a B micro-panel whose `kc` values are consecutive elements of a stored
/// weight row (the row-major `N × K` form): element `start + k` of `view`.
#[derive(Clone, Copy)]
pub(crate) struct Lane<'a> {
    pub view: WeightView<'a>,
    pub start: usize,
}

/// Little-endian f32 at element `i` of `b`.
#[inline(always)]
fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
}

#[inline(always)]
fn u16_at(b: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([b[2 * i], b[2 * i + 1]])
}

#[inline(always)]
fn bf16_to_f32(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// For the SIMD packers: the dtype of a group of `N` lanes that all exist and share it, and
/// the first byte of each lane's run `[start, start + kc)` (bounds-checked here, once);
/// `None` for any other group, which the scalar packers take.
pub(crate) fn lane_group<const N: usize>(
    group: &[Option<Lane<'_>>],
    kc: usize,
) -> Option<(FloatDType, [*const u8; N])> {
    let dtype = group.first()?.as_ref()?.view.dtype();
    if group.len() != N
        || !group
            .iter()
            .all(|l| l.is_some_and(|l| l.view.dtype() == dtype))
    {
        return None;
    }
    let sz = dtype.size_bytes();
    let mut src = [std::ptr::null::<u8>(); N];
    for (s, lane) in src.iter_mut().zip(group.iter().flatten()) {
        *s = lane.view.bytes()[lane.start * sz..(lane.start + kc) * sz].as_ptr();
    }
    Some((dtype, src))
}

/// Packs one B micro-panel from `lanes` (`None`: a zero column past the end).
/// `dst` holds `kc · nr` floats, `lanes.len() == nr`.
pub(crate) fn pack_b_lanes(dst: &mut [f32], kc: usize, lanes: &[Option<Lane<'_>>]) {
    debug_assert_eq!(dst.len(), kc * lanes.len());
    for (j, lane) in lanes.iter().enumerate() {
        pack_lane(dst, kc, lanes.len(), j, lane.as_ref(), 0);
    }
}

/// Writes `dst[k·nr + j]` for `k` in `k_from..kc` from one lane (zeros for `None`).
pub(crate) fn pack_lane(
    dst: &mut [f32],
    kc: usize,
    nr: usize,
    j: usize,
    lane: Option<&Lane<'_>>,
    k_from: usize,
) {
    let Some(lane) = lane else {
        for k in k_from..kc {
            dst[k * nr + j] = 0.0;
        }
        return;
    };
    let dtype = lane.view.dtype();
    let sz = dtype.size_bytes();
    let src = &lane.view.bytes()[lane.start * sz..(lane.start + kc) * sz];
    match dtype {
        FloatDType::F32 => {
            for k in k_from..kc {
                dst[k * nr + j] = f32_at(src, k);
            }
        }
        FloatDType::BF16 => {
            for k in k_from..kc {
                dst[k * nr + j] = bf16_to_f32(u16_at(src, k));
            }
        }
        FloatDType::F16 => {
            for k in k_from..kc {
                dst[k * nr + j] = half::f16::from_bits(u16_at(src, k)).to_f32();
            }
        }
    }
}

/// Panels dealt per pass over the depths by the `Wᵀ` packers: a pass reads `KROWS_GROUP · nr`
/// contiguous elements of each of the block's stored rows and writes as many panel
/// streams, so neither side strides through more than a handful of lines at once.
pub(crate) const KROWS_GROUP: usize = 8;

/// Packs a B block whose depths are stored rows of `Wᵀ` (the transposed `K × N` form):
/// depth `kk` of panel `p` is elements `[row_start(kk) + p·nr, … + nr)` of `view`, for the
/// `jn` panels of `dst` (panel stride `kc · nr`); columns from `cols` on are zero.
pub(crate) fn pack_b_krows(
    dst: &mut [f32],
    nr: usize,
    kc: usize,
    jn: usize,
    view: WeightView<'_>,
    row_start: impl Fn(usize) -> usize,
    cols: usize,
) {
    for g0 in (0..jn).step_by(KROWS_GROUP) {
        let g1 = (g0 + KROWS_GROUP).min(jn);
        for kk in 0..kc {
            let s = row_start(kk);
            for p in g0..g1 {
                let row = &mut dst[(p * kc + kk) * nr..][..nr];
                let valid = cols.saturating_sub(p * nr).min(nr);
                if valid > 0 {
                    convert(view, s + p * nr, &mut row[..valid]);
                }
                row[valid..].fill(0.0);
            }
        }
    }
}

/// Converts elements `[start, start + out.len())` of `view` to f32.
#[inline]
pub(crate) fn convert(view: WeightView<'_>, start: usize, out: &mut [f32]) {
    let n = out.len();
    let sz = view.dtype().size_bytes();
    let src = &view.bytes()[start * sz..(start + n) * sz];
    match view.dtype() {
        FloatDType::F32 => {
            for (o, b) in out.iter_mut().zip(src.chunks_exact(4)) {
                *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
        FloatDType::BF16 => {
            for (o, b) in out.iter_mut().zip(src.chunks_exact(2)) {
                *o = bf16_to_f32(u16::from_le_bytes([b[0], b[1]]));
            }
        }
        FloatDType::F16 => {
            for (o, b) in out.iter_mut().zip(src.chunks_exact(2)) {
                *o = half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32();
            }
        }
    }
}

/// Packs an A block: rows `rows` and columns `ks` of the row-major f32 matrix `x`
/// (leading dimension `ldx`) into `ceil(rows.len()/mr)` micro-panels.
/// `dst` holds `ceil(rows.len()/mr) · mr · ks.len()` floats.
pub(crate) fn pack_a(
    dst: &mut [f32],
    x: &[f32],
    ldx: usize,
    rows: Range<usize>,
    ks: Range<usize>,
    mr: usize,
) {
    let kc = ks.len();
    for (p, panel) in dst.chunks_exact_mut(mr * kc).enumerate() {
        for i in 0..mr {
            let r = rows.start + p * mr + i;
            if r < rows.end {
                let src = &x[r * ldx + ks.start..r * ldx + ks.end];
                for (k, &v) in src.iter().enumerate() {
                    panel[k * mr + i] = v;
                }
            } else {
                for k in 0..kc {
                    panel[k * mr + i] = 0.0;
                }
            }
        }
    }
}

/// Element `i` of `view` as f32.
#[inline]
pub(crate) fn element(view: WeightView<'_>, i: usize) -> f32 {
    let b = view.bytes();
    match view.dtype() {
        FloatDType::F32 => f32_at(b, i),
        FloatDType::BF16 => bf16_to_f32(u16_at(b, i)),
        FloatDType::F16 => half::f16::from_bits(u16_at(b, i)).to_f32(),
    }
}

/// The panel word of the bf16 pair (`lo`, `hi`), each rounded to nearest even.
#[inline]
pub(crate) fn pair_word(lo: f32, hi: f32) -> f32 {
    let bits = |v: f32| u32::from(half::bf16::from_f32(v).to_bits());
    f32::from_bits(bits(lo) | bits(hi) << 16)
}

/// Word `kp` of a run of `kc` depths whose depth `k` is `at(k)`: depths `2·kp` and
/// `2·kp + 1`, the second zero past the end of the run.
#[inline]
pub(crate) fn run_word(kc: usize, kp: usize, at: impl Fn(usize) -> f32) -> f32 {
    let hi = if 2 * kp + 1 < kc { at(2 * kp + 1) } else { 0.0 };
    pair_word(at(2 * kp), hi)
}

/// [`pack_lane`] for a bf16-pair panel: `dst[kp·nr + j]` for words `kp` in
/// `kp_from..⌈kc/2⌉` from one lane (zeros for `None`).
pub(crate) fn pack_lane_pairs(
    dst: &mut [f32],
    kc: usize,
    nr: usize,
    j: usize,
    lane: Option<&Lane<'_>>,
    kp_from: usize,
) {
    for kp in kp_from..kc.div_ceil(2) {
        dst[kp * nr + j] = lane.map_or(0.0, |l| run_word(kc, kp, |k| element(l.view, l.start + k)));
    }
}

/// [`pack_b_krows`] into bf16-pair panels (panel stride `⌈kc/2⌉ · nr` words).
pub(crate) fn pack_b_krows_pairs(
    dst: &mut [f32],
    nr: usize,
    kc: usize,
    jn: usize,
    view: WeightView<'_>,
    row_start: impl Fn(usize) -> usize,
    cols: usize,
) {
    let kw = kc.div_ceil(2);
    for kp in 0..kw {
        let lo = row_start(2 * kp);
        let hi = (2 * kp + 1 < kc).then(|| row_start(2 * kp + 1));
        for p in 0..jn {
            let row = &mut dst[(p * kw + kp) * nr..][..nr];
            let valid = cols.saturating_sub(p * nr).min(nr);
            for (j, w) in row.iter_mut().enumerate() {
                *w = if j < valid {
                    let c = p * nr + j;
                    pair_word(
                        element(view, lo + c),
                        hi.map_or(0.0, |h| element(view, h + c)),
                    )
                } else {
                    0.0
                };
            }
        }
    }
}

/// [`pack_a`] into bf16-pair panels: `⌈rows.len()/mr⌉` panels of `⌈ks.len()/2⌉ · mr`
/// words; rows past the end of X are zero.
pub(crate) fn pack_a_pairs(
    dst: &mut [f32],
    x: &[f32],
    ldx: usize,
    rows: Range<usize>,
    ks: Range<usize>,
    mr: usize,
) {
    let kc = ks.len();
    let kw = kc.div_ceil(2);
    for (p, panel) in dst.chunks_exact_mut(mr * kw).enumerate() {
        for i in 0..mr {
            let r = rows.start + p * mr + i;
            for kp in 0..kw {
                panel[kp * mr + i] = if r < rows.end {
                    run_word(kc, kp, |k| x[r * ldx + ks.start + k])
                } else {
                    0.0
                };
            }
        }
    }
}
