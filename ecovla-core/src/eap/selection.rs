//! How many groups a pruned block keeps, and which (`docs/pruning.md`).
//!
//! With ratio r and C groups: MLP blocks prune ⌊r·C⌋ channels, then the kept count is
//! rounded *up* to a multiple of `channel_multiple` (never above C); attention blocks prune
//! ⌊r·H⌋ query heads. The lowest scores are pruned; ties keep the lower index, so the
//! pattern is a deterministic function of the scores. Kept indices are returned ascending.

/// `⌊r·n⌋`, robust to the binary representation of r (0.29·100 is 28.999…96 in f64).
fn pruned_count(ratio: f64, n: usize) -> usize {
    let x = ratio * n as f64;
    ((x + 1e-9 * x.max(1.0)).floor() as usize).min(n)
}

/// Kept MLP channels: `C − ⌊r·C⌋` rounded up to a multiple of `multiple`, at most `C`.
pub fn kept_channels(ratio: f64, channels: usize, multiple: usize) -> usize {
    let kept = channels - pruned_count(ratio, channels);
    let m = multiple.max(1);
    (kept.div_ceil(m) * m).min(channels)
}

/// Kept query heads: `H − ⌊r·H⌋`.
pub fn kept_heads(ratio: f64, heads: usize) -> usize {
    heads - pruned_count(ratio, heads)
}

/// Writes into `kept` the indices of the `keep` highest `scores`, ascending. `order` is
/// scratch of the same length as `scores` (so the caller can preallocate both).
pub fn select_top(scores: &[f32], keep: usize, order: &mut Vec<u32>, kept: &mut Vec<u32>) {
    order.clear();
    order.extend(0..scores.len() as u32);
    // Highest score first; equal scores: lower index first. NaN sorts as the lowest score.
    order.sort_unstable_by(|&a, &b| {
        let (sa, sb) = (scores[a as usize], scores[b as usize]);
        let key = |s: f32| if s.is_nan() { f32::NEG_INFINITY } else { s };
        key(sb).total_cmp(&key(sa)).then(a.cmp(&b))
    });
    kept.clear();
    kept.extend_from_slice(&order[..keep.min(order.len())]);
    kept.sort_unstable();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_heads_for_the_paper_ratios() {
        // (r, H, kept): pruned = ⌊r·H⌋.
        let cases = [
            (0.25, 8, 6),
            (0.25, 16, 12),
            (0.25, 32, 24),
            (0.375, 8, 5),
            (0.375, 16, 10),
            (0.375, 32, 20),
            (0.4, 8, 5),   // ⌊3.2⌋ = 3
            (0.4, 16, 10), // ⌊6.4⌋ = 6
            (0.4, 32, 20), // ⌊12.8⌋ = 12
        ];
        for (r, h, want) in cases {
            assert_eq!(kept_heads(r, h), want, "r={r} H={h}");
        }
    }

    #[test]
    fn kept_channels_with_and_without_a_multiple() {
        // multiple 1: C − ⌊r·C⌋.
        assert_eq!(kept_channels(0.25, 11008, 1), 8256);
        assert_eq!(kept_channels(0.375, 11008, 1), 6880);
        assert_eq!(kept_channels(0.4, 11008, 1), 6605); // ⌊4403.2⌋ = 4403
                                                        // multiple 64: rounded up.
        assert_eq!(kept_channels(0.25, 11008, 64), 8256); // 129·64
        assert_eq!(kept_channels(0.375, 11008, 64), 6912); // 6880 → 108·64
        assert_eq!(kept_channels(0.4, 11008, 64), 6656); // 6605 → 104·64
        assert_eq!(kept_channels(0.4, 16384, 64), 9856); // 9831 → 154·64
                                                         // Rounding never exceeds C; r = 0 keeps everything.
        assert_eq!(kept_channels(0.01, 100, 64), 100);
        assert_eq!(kept_channels(0.0, 2816, 64), 2816);
        // f64 representation: 0.29·100 = 28.999…, still ⌊29⌋ pruned.
        assert_eq!(kept_channels(0.29, 100, 1), 71);
    }

    #[test]
    fn select_top_prunes_the_lowest_scores_and_breaks_ties_by_index() {
        let scores = [0.5, 0.1, 0.9, 0.1, 0.3, f32::NAN];
        let (mut order, mut kept) = (Vec::new(), Vec::new());
        select_top(&scores, 3, &mut order, &mut kept);
        assert_eq!(kept, [0, 2, 4]);
        select_top(&scores, 4, &mut order, &mut kept);
        assert_eq!(
            kept,
            [0, 1, 2, 4],
            "tie between 1 and 3 keeps the lower index"
        );
        select_top(&scores, 6, &mut order, &mut kept);
        assert_eq!(kept, [0, 1, 2, 3, 4, 5]);
    }
}
