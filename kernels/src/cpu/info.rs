//! What the CPU is: its name, the SIMD features the kernels can use, its caches.
//!
//! Printed by `ecovla devices` and `ecovla bench kernels` so that every figure names the
//! machine it came from. On x86-64 everything comes from CPUID (caches: leaf 4 on Intel,
//! leaf 0x8000001D on AMD; sizes are ways × partitions × line × sets) and the features
//! are those the OS has enabled too (`is_x86_feature_detected!`, and XCR0 for AMX). Where
//! CPUID gives no cache list, Linux's `/sys/devices/system/cpu/cpu0/cache` is read.

use serde::Serialize;

/// One cache level as the first core sees it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct CacheLevel {
    pub level: u8,
    /// `data`, `instruction` or `unified`.
    pub kind: &'static str,
    pub size_bytes: usize,
    /// Logical CPUs sharing one instance (0: unknown).
    pub shared_by: usize,
}

/// The CPU the kernels run on.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct CpuInfo {
    /// The brand string (`lscpu`'s "Model name").
    pub model_name: String,
    pub vendor: String,
    /// Display family and model (0 where unknown).
    pub family: u32,
    pub model: u32,
    pub logical_cpus: usize,
    /// SIMD features relevant to the kernels that this CPU and OS support, lowest first.
    pub features: Vec<&'static str>,
    pub caches: Vec<CacheLevel>,
}

impl CpuInfo {
    pub fn detect() -> CpuInfo {
        let logical_cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        #[cfg(target_arch = "x86_64")]
        {
            let mut info = x86::detect(logical_cpus);
            if info.caches.is_empty() {
                info.caches = sysfs_caches();
            }
            info
        }
        #[cfg(not(target_arch = "x86_64"))]
        CpuInfo {
            model_name: std::env::consts::ARCH.to_string(),
            vendor: String::new(),
            family: 0,
            model: 0,
            logical_cpus,
            features: Vec::new(),
            caches: sysfs_caches(),
        }
    }

    /// One line: `AMD EPYC (family 25, model 1), 2 logical CPUs; avx2 fma f16c; L1d 32 KiB, …`.
    pub fn summary(&self) -> String {
        let caches: Vec<String> = self
            .caches
            .iter()
            .filter(|c| c.kind != "instruction")
            .map(|c| {
                let d = if c.level == 1 { "d" } else { "" };
                let shared = if c.shared_by > 1 {
                    format!(" per {} CPUs", c.shared_by)
                } else {
                    String::new()
                };
                format!("L{}{d} {}{shared}", c.level, human_bytes(c.size_bytes))
            })
            .collect();
        let features = if self.features.is_empty() {
            "no SIMD features detected".to_string()
        } else {
            self.features.join(" ")
        };
        format!(
            "{} (family {}, model {}), {} logical CPUs; {}; {}",
            self.model_name,
            self.family,
            self.model,
            self.logical_cpus,
            features,
            if caches.is_empty() {
                "caches unknown".to_string()
            } else {
                caches.join(", ")
            }
        )
    }
}

fn human_bytes(n: usize) -> String {
    if n >= 1 << 20 && n.is_multiple_of(1 << 20) {
        format!("{} MiB", n >> 20)
    } else {
        format!("{} KiB", n >> 10)
    }
}

/// Caches from Linux sysfs (`index*/{level,type,size,shared_cpu_list}`); empty elsewhere.
fn sysfs_caches() -> Vec<CacheLevel> {
    let root = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    let mut out = Vec::new();
    for i in 0..8 {
        let dir = root.join(format!("index{i}"));
        let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
        let (Some(level), Some(kind), Some(size)) = (read("level"), read("type"), read("size"))
        else {
            continue;
        };
        let Ok(level) = level.trim().parse::<u8>() else {
            continue;
        };
        let size = size.trim();
        let bytes = match size.strip_suffix('K') {
            Some(k) => k.parse::<usize>().ok().map(|k| k << 10),
            None => match size.strip_suffix('M') {
                Some(m) => m.parse::<usize>().ok().map(|m| m << 20),
                None => size.parse().ok(),
            },
        };
        let Some(size_bytes) = bytes else { continue };
        let kind = match kind.trim() {
            "Data" => "data",
            "Instruction" => "instruction",
            _ => "unified",
        };
        let shared_by = read("shared_cpu_list").map_or(0, |l| cpu_list_len(l.trim()));
        out.push(CacheLevel {
            level,
            kind,
            size_bytes,
            shared_by,
        });
    }
    out
}

/// The number of CPUs in a list such as `0-3,8,10-11`.
fn cpu_list_len(list: &str) -> usize {
    list.split(',')
        .filter_map(|part| match part.split_once('-') {
            Some((a, b)) => Some(b.parse::<usize>().ok()? + 1 - a.parse::<usize>().ok()?),
            None => part.parse::<usize>().ok().map(|_| 1),
        })
        .sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::{__cpuid_count, CpuidResult};

    use super::{CacheLevel, CpuInfo};

    /// CPUID exists on every x86-64 CPU; leaves above the reported maximum return zeros
    /// or the highest basic leaf, so the callers range-check the leaf first.
    fn cpuid(leaf: u32, sub: u32) -> CpuidResult {
        __cpuid_count(leaf, sub)
    }

    fn regs_text(regs: &[u32]) -> String {
        let bytes: Vec<u8> = regs.iter().flat_map(|r| r.to_le_bytes()).collect();
        String::from_utf8_lossy(&bytes)
            .trim_matches(char::from(0))
            .trim()
            .to_string()
    }

    pub(super) fn detect(logical_cpus: usize) -> CpuInfo {
        let basic = cpuid(0, 0);
        let max_basic = basic.eax;
        let vendor = regs_text(&[basic.ebx, basic.edx, basic.ecx]);
        let max_ext = cpuid(0x8000_0000, 0).eax;
        let model_name = if max_ext >= 0x8000_0004 {
            let mut regs = Vec::with_capacity(12);
            for leaf in 0x8000_0002..=0x8000_0004 {
                let r = cpuid(leaf, 0);
                regs.extend([r.eax, r.ebx, r.ecx, r.edx]);
            }
            regs_text(&regs)
        } else {
            vendor.clone()
        };
        let sig = cpuid(1, 0).eax;
        let base_family = (sig >> 8) & 0xf;
        let family = if base_family == 0xf {
            base_family + ((sig >> 20) & 0xff)
        } else {
            base_family
        };
        let model = if base_family == 0x6 || base_family == 0xf {
            ((sig >> 4) & 0xf) | (((sig >> 16) & 0xf) << 4)
        } else {
            (sig >> 4) & 0xf
        };
        let cache_leaf = if vendor == "AuthenticAMD" || vendor == "HygonGenuine" {
            (max_ext >= 0x8000_001d).then_some(0x8000_001d)
        } else {
            (max_basic >= 4).then_some(4)
        };
        CpuInfo {
            model_name,
            vendor,
            family,
            model,
            logical_cpus,
            features: features(max_basic),
            caches: cache_leaf.map_or_else(Vec::new, caches),
        }
    }

    fn features(max_basic: u32) -> Vec<&'static str> {
        let mut f = Vec::new();
        macro_rules! detect {
            ($($name:tt),*) => {
                $(if std::arch::is_x86_feature_detected!($name) { f.push($name); })*
            };
        }
        detect!(
            "avx2",
            "fma",
            "f16c",
            "avx512f",
            "avx512bw",
            "avx512vl",
            "avx512bf16"
        );
        // AMX is not in `is_x86_feature_detected!` on stable Rust: CPUID leaf 7 EDX bits 22
        // (AMX-BF16) and 24 (AMX-TILE), usable only where the OS enables the tile state
        // (XCR0 bits 17 and 18).
        if max_basic >= 7 {
            let edx = cpuid(7, 0).edx;
            let os_tiles = std::arch::is_x86_feature_detected!("xsave") && {
                // SAFETY: XGETBV is available when the CPU reports XSAVE (checked above
                // together with the OS's OSXSAVE bit by `is_x86_feature_detected!`).
                let xcr0 = unsafe { xcr0() };
                xcr0 & (0b11 << 17) == 0b11 << 17
            };
            if os_tiles && edx & (1 << 24) != 0 {
                f.push("amx-tile");
                if edx & (1 << 22) != 0 {
                    f.push("amx-bf16");
                }
            }
        }
        f
    }

    #[target_feature(enable = "xsave")]
    unsafe fn xcr0() -> u64 {
        // SAFETY: the caller checked XSAVE support.
        unsafe { std::arch::x86_64::_xgetbv(0) }
    }

    /// Deterministic cache parameters (leaf 4 / 0x8000001D have the same layout).
    fn caches(leaf: u32) -> Vec<CacheLevel> {
        let mut out = Vec::new();
        for sub in 0..16 {
            let r = cpuid(leaf, sub);
            let kind = match r.eax & 0x1f {
                0 => break,
                1 => "data",
                2 => "instruction",
                3 => "unified",
                _ => continue,
            };
            let level = ((r.eax >> 5) & 0x7) as u8;
            let ways = ((r.ebx >> 22) & 0x3ff) as usize + 1;
            let partitions = ((r.ebx >> 12) & 0x3ff) as usize + 1;
            let line = (r.ebx & 0xfff) as usize + 1;
            let sets = r.ecx as usize + 1;
            out.push(CacheLevel {
                level,
                kind,
                size_bytes: ways * partitions * line * sets,
                shared_by: ((r.eax >> 14) & 0xfff) as usize + 1,
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_count_their_cpus() {
        assert_eq!(cpu_list_len("0"), 1);
        assert_eq!(cpu_list_len("0-3,8,10-11"), 7);
        assert_eq!(cpu_list_len(""), 0);
    }

    #[test]
    fn detection_agrees_with_the_isa_the_kernels_pick() {
        let info = CpuInfo::detect();
        assert!(!info.model_name.is_empty());
        assert!(info.logical_cpus >= 1);
        let has = |f: &str| info.features.contains(&f);
        match crate::Isa::detect() {
            crate::Isa::Avx512F => assert!(has("avx512f")),
            crate::Isa::Avx2Fma => assert!(has("avx2") && has("fma") && has("f16c")),
            crate::Isa::Portable => assert!(!(has("avx2") && has("fma") && has("f16c"))),
        }
        // Every level present is a plausible size, and a data/unified L1 is found where
        // caches are reported at all.
        for c in &info.caches {
            assert!((1..=4).contains(&c.level), "{c:?}");
            assert!(c.size_bytes >= 1 << 10, "{c:?}");
        }
        if !info.caches.is_empty() {
            let l1 = info
                .caches
                .iter()
                .any(|c| c.level == 1 && c.kind != "instruction");
            assert!(l1, "{:?}", info.caches);
        }
        let s = info.summary();
        assert!(s.contains(&info.model_name), "{s}");
    }
}
