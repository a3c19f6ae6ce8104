//! The cache blocking (`mc`, `kc`, `nc`) of the GEMM loop nest (see [`super::driver`]),
//! chosen once per microkernel from the caches [`CpuInfo::detect`] finds (the AVX2 kernel;
//! the AVX-512 kernel keeps its measured constants, and the portable kernel fixed ones so
//! its results do not depend on the machine, see `microkernel.rs`).
//!
//! The rule, for a kernel of `mr × nr` tiles and f32 panels:
//! - `kc`: one `kc × nr` B micro-panel fills half of L1d; the other half holds the
//!   `kc × mr` A micro-panels streaming through it and the C tile. A multiple of 8, in
//!   `[KC_MIN, KC_MAX]`. (Fitting B and A micro-panels together into half of L1d, kc 184
//!   instead of 256 on Zen 2's 32 KiB, ran 5–15 % slower at M = 300 and 605.)
//! - `mc`: an `mc × kc` A block fills about half of one core's L2; a multiple of `mr`.
//! - `nc`: a `kc × nc` B block fills about half of the L3 share of one logical CPU
//!   (the L3 over the CPUs that share it); a multiple of `nr`.
//!
//! A level that detection does not report leaves its dimension at the kernel's
//! fallback (the constants tuned by hand before detection existed). The driver relies on
//! `mc` being a multiple of `mr`, `nc` of `nr`, and all three being non-zero;
//! [`Blocking::normalized`] makes sure of it, whatever the caches or the override say.
//!
//! For a kernel whose panels hold bf16 pairs (two depths per 32-bit word) the rule counts
//! words where it says floats, and `kc` is twice the words it finds.
//!
//! `ECOVLA_GEMM_BLOCKING=mc,kc,nc` overrides the rule (for benchmarks); it is read once,
//! the first time a kernel's blocking is asked for, normalized like the rule's output, and
//! ignored unless it is three positive integers.
//! The blocking is fixed for the life of the process: a [`PackedWeight`] is laid out in
//! depth blocks of `kc` and must meet the same `kc` when it runs.
//!
//! [`CpuInfo::detect`]: crate::cpu::CpuInfo::detect
//! [`PackedWeight`]: super::PackedWeight

use crate::cpu::CacheLevel;

const F32: usize = std::mem::size_of::<f32>();
/// Bounds on `kc`: below, the C tile's loads and stores dominate; above, nothing gains.
const KC_MIN: usize = 32;
const KC_MAX: usize = 1024;
/// Bound on `mc`: an A block that large amortizes the B micro-panel loads fully.
const MC_MAX: usize = 2048;
/// Bound on `nc`: past it a B block only grows the pack buffer.
const NC_MAX: usize = 16384;

/// The environment variable that overrides the rule: `mc,kc,nc`.
pub(crate) const OVERRIDE_VAR: &str = "ECOVLA_GEMM_BLOCKING";

/// Rows of an A block, depth of a block, columns of a B block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Blocking {
    pub mc: usize,
    pub kc: usize,
    pub nc: usize,
}

impl Blocking {
    /// The rule above on `caches`; `fallback` for the dimensions whose level is missing.
    pub(crate) fn from_caches(
        caches: &[CacheLevel],
        mr: usize,
        nr: usize,
        fallback: Blocking,
    ) -> Blocking {
        let data = |level: u8| {
            caches
                .iter()
                .filter(move |c| c.level == level && c.kind != "instruction" && c.size_bytes > 0)
        };
        // L1d and L2: one instance (one core's); L3: one instance over the CPUs sharing it.
        let l1 = data(1).map(|c| c.size_bytes).max();
        let l2 = data(2).map(|c| c.size_bytes).max();
        let l3_share = data(3).map(|c| c.size_bytes / c.shared_by.max(1)).max();
        let kc = l1.map_or(fallback.kc, |l1| {
            (l1 / 2 / (nr * F32) / 8 * 8).clamp(KC_MIN, KC_MAX)
        });
        let mc = l2.map_or(fallback.mc, |l2| l2 / 2 / (kc * F32));
        let nc = l3_share.map_or(fallback.nc, |l3| l3 / 2 / (kc * F32));
        Blocking { mc, kc, nc }.normalized(mr, nr)
    }

    /// `mc` a multiple of `mr` in `[mr, MC_MAX]`, `nc` a multiple of `nr` in `[nr, NC_MAX]`,
    /// `kc` in `[1, KC_MAX]` (rounded down to those multiples, up to the minimum).
    pub(crate) fn normalized(self, mr: usize, nr: usize) -> Blocking {
        let round = |v: usize, step: usize, max: usize| (v.min(max) / step * step).max(step);
        Blocking {
            mc: round(self.mc, mr, MC_MAX.max(mr)),
            kc: self.kc.clamp(1, KC_MAX),
            nc: round(self.nc, nr, NC_MAX.max(nr)),
        }
    }

    /// `mc,kc,nc` (three positive integers), normalized; `None` when it is not that.
    pub(crate) fn parse(text: &str, mr: usize, nr: usize) -> Option<Blocking> {
        let v: Vec<usize> = text
            .split(',')
            .map(|s| s.trim().parse().ok().filter(|&v| v > 0))
            .collect::<Option<_>>()?;
        let [mc, kc, nc] = v[..] else { return None };
        Some(Blocking { mc, kc, nc }.normalized(mr, nr))
    }

    /// The blocking of an `mr × nr` kernel on this machine: the override, else the rule on
    /// the detected caches (`from_caches`) or `fallback`. `depths_per_word`: depths one
    /// 32-bit panel element holds (1 for f32 panels, 2 for bf16 pairs); the rule sizes the
    /// panels in those words, `kc` counts depths and is a multiple of it.
    pub(crate) fn detect(
        mr: usize,
        nr: usize,
        fallback: Blocking,
        from_caches: bool,
        depths_per_word: usize,
    ) -> Blocking {
        let whole_words = |b: Blocking| Blocking {
            kc: b.kc.next_multiple_of(depths_per_word),
            ..b
        };
        if let Some(b) = std::env::var(OVERRIDE_VAR)
            .ok()
            .and_then(|s| Blocking::parse(&s, mr, nr))
        {
            return whole_words(b);
        }
        if !from_caches {
            return whole_words(fallback.normalized(mr, nr));
        }
        let in_words = Blocking {
            kc: (fallback.kc / depths_per_word).max(1),
            ..fallback
        };
        let w = Blocking::from_caches(&crate::cpu::CpuInfo::detect().caches, mr, nr, in_words);
        Blocking {
            kc: w.kc * depths_per_word,
            ..w
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn level(level: u8, kind: &'static str, size_bytes: usize, shared_by: usize) -> CacheLevel {
        CacheLevel {
            level,
            kind,
            size_bytes,
            shared_by,
        }
    }

    const FALLBACK: Blocking = Blocking {
        mc: 144,
        kc: 256,
        nc: 2048,
    };

    fn assert_valid(b: Blocking, mr: usize, nr: usize, what: &str) {
        assert!(b.mc >= mr && b.mc.is_multiple_of(mr), "{what}: {b:?}");
        assert!(b.nc >= nr && b.nc.is_multiple_of(nr), "{what}: {b:?}");
        assert!((1..=KC_MAX).contains(&b.kc), "{what}: {b:?}");
    }

    #[test]
    fn the_rule_on_zen2() {
        // AMD EPYC family 23 model 49 as CPUID reports it in a 2-CPU guest.
        let caches = [
            level(1, "data", 32 << 10, 1),
            level(1, "instruction", 32 << 10, 1),
            level(2, "unified", 512 << 10, 1),
            level(3, "unified", 16 << 20, 2),
        ];
        let b = Blocking::from_caches(&caches, 6, 16, FALLBACK);
        // 16 KiB / (16 · 4 B) = 256; 256 KiB / (256 · 4 B) = 256 → 252; 4 MiB / (256 · 4 B)
        // = 4096.
        assert_eq!(
            b,
            Blocking {
                mc: 252,
                kc: 256,
                nc: 4096
            }
        );
        // kc·nr floats in half of L1d, mc·kc in half of L2, kc·nc in half the L3 share.
        assert!(b.kc * 16 * 4 <= 16 << 10);
        assert!(b.mc * b.kc * 4 <= 256 << 10);
        assert!(b.kc * b.nc * 4 <= 4 << 20);
    }

    #[test]
    fn every_cache_configuration_gives_a_valid_blocking() {
        let configs: Vec<(&str, Vec<CacheLevel>)> = vec![
            ("none", vec![]),
            (
                "instruction only",
                vec![level(1, "instruction", 32 << 10, 1)],
            ),
            (
                "tiny",
                vec![
                    level(1, "data", 1 << 10, 1),
                    level(2, "unified", 2 << 10, 1),
                ],
            ),
            (
                "huge",
                vec![
                    level(1, "data", 16 << 20, 1),
                    level(2, "unified", 1 << 30, 1),
                    level(3, "unified", 1 << 40, 0),
                ],
            ),
            ("L1 only", vec![level(1, "data", 48 << 10, 2)]),
            (
                "no L2",
                vec![
                    level(1, "data", 48 << 10, 1),
                    level(3, "unified", 32 << 20, 16),
                ],
            ),
            (
                "zero sized",
                vec![level(1, "data", 0, 1), level(3, "unified", 0, 0)],
            ),
            (
                "L3 shared by many",
                vec![
                    level(1, "data", 32 << 10, 2),
                    level(3, "unified", 1 << 20, 4096),
                ],
            ),
        ];
        for (mr, nr) in [(4, 8), (6, 16), (12, 32)] {
            for (name, caches) in &configs {
                let what = format!("{name}, {mr}×{nr}");
                let b = Blocking::from_caches(caches, mr, nr, FALLBACK);
                assert_valid(b, mr, nr, &what);
                assert!(
                    b.kc >= KC_MIN || !caches.iter().any(|c| c.level == 1),
                    "{what}"
                );
            }
        }
        // A missing level leaves exactly its dimension at the fallback (normalized).
        let none = Blocking::from_caches(&[], 6, 16, FALLBACK);
        assert_eq!(none, FALLBACK);
        let no_l2 = Blocking::from_caches(&configs[5].1, 6, 16, FALLBACK);
        assert_eq!(no_l2.mc, FALLBACK.mc);
        assert_ne!(no_l2.kc, FALLBACK.kc);
    }

    #[test]
    fn the_override_parses_and_is_normalized() {
        let b = Blocking::parse("100, 200,300", 6, 16).unwrap();
        assert_eq!(
            b,
            Blocking {
                mc: 96,
                kc: 200,
                nc: 288
            }
        );
        assert_eq!(
            Blocking::parse("1,1,1", 6, 16),
            Some(Blocking {
                mc: 6,
                kc: 1,
                nc: 16
            })
        );
        for bad in ["", "1,2", "1,2,3,4", "0,256,2048", "a,b,c", "-1,2,3"] {
            assert_eq!(Blocking::parse(bad, 6, 16), None, "{bad:?}");
        }
    }
}
