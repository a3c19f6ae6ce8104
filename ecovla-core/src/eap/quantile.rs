//! The linear-interpolation quantile of the trigger (`Quantile(H_t, p)`, `docs/pruning.md`).
//!
//! For `n` sorted values `v₀ ≤ … ≤ v_{n−1}` and `q ∈ [0, 1]`: `h = q·(n−1)`,
//! `Quantile = v_⌊h⌋ + (h − ⌊h⌋)·(v_⌊h⌋+1 − v_⌊h⌋)` — numpy's default (`method="linear"`).

/// The `q`-quantile (`q` in [0, 1]) of `sorted` (ascending, non-empty, no NaN).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    debug_assert!(!sorted.is_empty());
    let h = q.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_linear_interpolation() {
        let v = [1.0, 2.0, 4.0, 8.0];
        // h = q·3
        assert_eq!(quantile_sorted(&v, 0.0), 1.0);
        assert_eq!(quantile_sorted(&v, 1.0), 8.0);
        assert_eq!(quantile_sorted(&v, 0.5), 3.0); // h = 1.5: 2 + 0.5·2
        assert!((quantile_sorted(&v, 0.05) - 1.15).abs() < 1e-12); // h = 0.15: 1 + 0.15·1
        assert!((quantile_sorted(&v, 0.9) - 6.8).abs() < 1e-12); // h = 2.7: 4 + 0.7·4
    }

    #[test]
    fn single_value_is_its_own_quantile() {
        assert_eq!(quantile_sorted(&[0.3], 0.05), 0.3);
        assert_eq!(quantile_sorted(&[0.3], 1.0), 0.3);
    }
}
