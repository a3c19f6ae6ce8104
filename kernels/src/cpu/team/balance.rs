//! How a [`Team::run_balanced`](super::Team::run_balanced) call divides its work: part 0,
//! which the caller claims first, against the workers' parts, its boundary moved by how
//! the recent calls' parts ended.
//!
//! On a shared machine one CPU is often slower than the other for seconds at a time (a
//! hypervisor's neighbour on the same core, a camera driver on a robot): on the 2-CPU
//! guests we measure on, a worker's half of the same GEMM ran 1.2–1.4 × as long as the
//! caller's for whole runs, and the caller then waited up to a fifth of the GEMM time. An
//! equal static split cannot absorb that; more, smaller parts would, but each GEMM part
//! packs its own copy of the A block, which cost 4–5 % at equal speeds. So the split stays
//! one part per thread and moves its boundary instead.
//!
//! The rule: part 0 gets the fraction `ρ / (ρ + threads − 1)` of the units and the other
//! parts equal shares of the rest (`ρ = 1`: the equal split). After each call whose part 0
//! the caller ran and whose other parts the workers ran, `ln ρ` moves by [`ALPHA`] times
//! `ln(worker end / caller end)`, both counted from the call's start, and stays within
//! `±ln` [`RHO_MAX`]: the boundary moves until the parts end together. (A speed ratio
//! measured per unit would not do: each part's fixed cost, such as a GEMM part's A packing,
//! makes the smaller part look slower per unit and would shrink it further.) One `ρ` serves
//! every call on the team, a compromise between their shapes that tracks which CPU is the
//! slow one. Splits never change what a kernel computes, only which thread computes it.

use std::ops::Range;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

/// How far one call's lateness moves `ln ρ`: a fraction of `ln(worker end / caller end)`.
pub(crate) const ALPHA: f32 = 0.125;
/// `ρ` is kept within `[1 / RHO_MAX, RHO_MAX]`: no part shrinks below a quarter of an
/// equal share on 2 threads, whatever one call measured.
pub(crate) const RHO_MAX: f32 = 3.0;
/// Calls whose parts ended sooner than this are not measured: their times are mostly the
/// claim protocol's.
pub(crate) const MIN_MEASURED: Duration = Duration::from_micros(20);

/// The state of the boundary: `ln ρ` (see the module docs), as f32 bits.
#[derive(Debug, Default)]
pub(crate) struct CallerShare {
    ln_rho: AtomicU32,
}

/// The ranges of one call's parts over `units` units.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Split {
    units: usize,
    parts: usize,
    first: usize,
}

impl Split {
    /// Units of part `i` (`i < parts`): part 0 the first `first`, the others equal shares
    /// of the rest.
    pub(crate) fn range(&self, i: usize) -> Range<usize> {
        if i == 0 {
            return 0..self.first;
        }
        let rest = self.units - self.first;
        let others = self.parts - 1;
        self.first + rest * (i - 1) / others..self.first + rest * i / others
    }
}

impl CallerShare {
    fn rho(&self) -> f64 {
        f64::from(f32::from_bits(self.ln_rho.load(Ordering::Relaxed))).exp()
    }

    /// The split of `units` over `parts ≥ 2` parts under the current `ρ`. With `ρ = 1` part
    /// `i` gets `[units·i/parts, units·(i+1)/parts)` on 2 threads, the equal split.
    pub(crate) fn split(&self, units: usize, parts: usize) -> Split {
        debug_assert!(parts >= 2 && units >= parts);
        let rho = self.rho();
        let share = rho / (rho + (parts - 1) as f64);
        // Rounded down (an odd count's extra unit goes to the workers, as in the equal
        // split), past the last bits of the share's rounding; every part keeps a unit.
        let first = ((units as f64 * share + 1e-4) as usize).clamp(1, units - (parts - 1));
        Split {
            units,
            parts,
            first,
        }
    }

    /// Sets `ρ` (tests: a split as uneven as a slow CPU would make it).
    #[cfg(test)]
    pub(crate) fn set_rho(&self, rho: f32) {
        self.ln_rho.store(rho.ln().to_bits(), Ordering::Relaxed);
    }

    /// One call's timing: part 0, which the caller ran, ended `caller_end` after the call
    /// began, and the workers' parts had all ended `worker_end` after it.
    pub(crate) fn observe(&self, caller_end: Duration, worker_end: Duration) {
        if caller_end < MIN_MEASURED || worker_end < MIN_MEASURED {
            return;
        }
        // One call moves the boundary by at most ALPHA of the bound.
        let bound = RHO_MAX.ln();
        let late = (worker_end.as_secs_f32() / caller_end.as_secs_f32())
            .ln()
            .clamp(-bound, bound);
        let old = f32::from_bits(self.ln_rho.load(Ordering::Relaxed));
        let new = (old + ALPHA * late).clamp(-bound, bound);
        self.ln_rho.store(new.to_bits(), Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn covers(split: Split) -> Vec<Range<usize>> {
        let ranges: Vec<_> = (0..split.parts).map(|i| split.range(i)).collect();
        assert_eq!(ranges[0].start, 0);
        for w in ranges.windows(2) {
            assert_eq!(w[0].end, w[1].start, "{ranges:?}");
        }
        assert_eq!(ranges.last().unwrap().end, split.units);
        assert!(ranges.iter().all(|r| !r.is_empty()), "{ranges:?}");
        ranges
    }

    #[test]
    fn equal_speeds_split_like_the_static_split() {
        let share = CallerShare::default();
        for units in 2..100 {
            let ranges = covers(share.split(units, 2));
            assert_eq!(ranges[0], 0..units / 2);
        }
        for (units, parts) in [(3, 3), (10, 3), (64, 5), (7, 7)] {
            let ranges = covers(share.split(units, parts));
            let sizes: Vec<_> = ranges.iter().map(|r| r.len()).collect();
            let (lo, hi) = (sizes.iter().min().unwrap(), sizes.iter().max().unwrap());
            assert!(hi - lo <= 1, "{units} over {parts}: {sizes:?}");
        }
    }

    /// A worker that needs 1.3 × the caller's time per unit, and a fixed cost per part
    /// (the A packing), move the boundary until both parts end together, and no further.
    #[test]
    fn a_slower_worker_hands_units_to_the_caller_until_both_end_together() {
        let share = CallerShare::default();
        let (units, unit) = (64, Duration::from_micros(50));
        let mut ends = (Duration::ZERO, Duration::ZERO);
        for _ in 0..200 {
            let s = share.split(units, 2);
            let (c, w) = (s.range(0).len(), s.range(1).len());
            let fixed = unit * 4;
            ends = (
                fixed + unit * c as u32,
                fixed + unit.mul_f32(1.3) * w as u32,
            );
            share.observe(ends.0, ends.1);
        }
        let s = share.split(units, 2);
        // c + 4 = 1.3 · (64 − c) + 4 at c = 36.2.
        assert!((36..=37).contains(&s.range(0).end), "rho {}", share.rho());
        let imbalance = ends.1.as_secs_f64() / ends.0.as_secs_f64();
        assert!((imbalance - 1.0).abs() < 0.05, "ends {ends:?}");
    }

    #[test]
    fn one_late_call_moves_the_split_a_little_and_never_past_the_bound() {
        let share = CallerShare::default();
        share.observe(Duration::from_millis(1), Duration::from_secs(1));
        assert!(share.split(64, 2).range(0).len() <= 36);
        for _ in 0..1000 {
            share.observe(Duration::from_millis(1), Duration::from_secs(1));
        }
        assert!((share.rho() - f64::from(RHO_MAX)).abs() < 1e-3);
        assert_eq!(share.split(64, 2).range(0), 0..48);
        for _ in 0..1000 {
            share.observe(Duration::from_secs(1), Duration::from_millis(1));
        }
        assert_eq!(share.split(64, 2).range(0), 0..16);
        // Every part keeps a unit, however uneven.
        covers(share.split(2, 2));
        covers(share.split(5, 4));
    }

    #[test]
    fn calls_too_short_to_time_are_not_measured() {
        let share = CallerShare::default();
        for _ in 0..100 {
            share.observe(Duration::from_micros(5), Duration::from_micros(15));
        }
        assert_eq!(share.rho(), 1.0);
    }
}
