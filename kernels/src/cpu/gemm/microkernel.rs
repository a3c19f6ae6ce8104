//! The microkernel of each instruction set and the cache blocking it is tuned with: what
//! the GEMM driver and the attention kernel run their tiles on. [`MicroKernel::for_isa`]
//! is the one place an ISA picks its kernel, its tile shape and its packers;
//! [`MicroKernel::for_cpu`] the one place a context's compute precision picks the GEMMs'
//! (attention always multiplies in f32).

use std::ops::Range;
use std::sync::OnceLock;

use super::blocking::Blocking;
use super::epilogue::EpilogueLanes;
use super::pack::{self, Lane};
use super::tile::KernelFn;
use super::{avx2, avx512, avx512_bf16, portable};
use crate::cpu::Cpu;
use crate::{Compute, Isa, WeightView};

/// What one 32-bit element of a packed panel holds (the layouts are in [`pack`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PanelFormat {
    /// One depth, in f32.
    F32,
    /// Two consecutive depths as bf16, the even one in the low half.
    Bf16Pairs,
}

/// A microkernel and the cache blocking it runs with.
pub(crate) struct MicroKernel {
    pub mr: usize,
    pub nr: usize,
    /// The blocking where cache detection gives nothing (see [`blocking`](super::blocking)).
    pub fallback: Blocking,
    /// Whether the detected caches choose the blocking; `false`: `fallback` always (short
    /// of the override), for a kernel whose constants were measured and the rule's are not.
    pub from_caches: bool,
    /// The blocking on this machine, chosen the first time it is asked for.
    pub blocking: OnceLock<Blocking>,
    pub run: KernelFn,
    /// Kernels of the first `r` rows of a panel, by `r − 1` (for the `m mod mr` edge);
    /// `None`: the edge runs a full tile into a scratch tile.
    pub edge: Option<&'static [KernelFn]>,
    /// Pack B with the AVX2/F16C packers and run the AVX2 gated epilogue (when the CPU has
    /// AVX2, FMA and F16C).
    pub simd_pack: bool,
    /// Run the gated epilogue at 16 lanes (an AVX-512 kernel, whose `nr / 2` gate lanes a
    /// row are one zmm register).
    pub wide_epilogue: bool,
    pub format: PanelFormat,
}

// The portable kernel is the reference path whose results the snapshot tests pin: its
// blocking (and so its summation order) must not depend on the machine's caches.
static PORTABLE: MicroKernel = MicroKernel {
    mr: portable::MR,
    nr: portable::NR,
    fallback: Blocking {
        mc: 64,
        kc: 256,
        nc: 1024,
    },
    from_caches: false,
    blocking: OnceLock::new(),
    run: portable::kernel::<{ portable::MR }, { portable::NR }>,
    edge: None,
    simd_pack: false,
    wide_epilogue: false,
    format: PanelFormat::F32,
};

// Fallback tuned on Zen1: L1d 32 KiB, L2 512 KiB per core, L3 8 MiB shared. kc·nr·4 =
// 16 KiB of B plus kc·mr·4 = 6 KiB of A in L1; mc·kc·4 = 144 KiB of A in L2; kc·nc·4 = 2 MiB
// of B per thread.
#[cfg(target_arch = "x86_64")]
static AVX2: MicroKernel = MicroKernel {
    mr: avx2::MR,
    nr: avx2::NR,
    fallback: Blocking {
        mc: 144,
        kc: 256,
        nc: 2048,
    },
    from_caches: true,
    blocking: OnceLock::new(),
    run: avx2::kernel::<{ avx2::MR }>,
    edge: Some(&avx2::EDGE),
    simd_pack: true,
    wide_epilogue: false,
    format: PanelFormat::F32,
};

// Measured on an AVX-512 Xeon (docs/performance.md), where these constants met the kernel
// targets. The cache rule would give kc 128–192 there (a 32-wide B micro-panel in half of
// a 32–48 KiB L1d), which no session has timed on such a CPU: until one does, the measured
// blocking stays (ECOVLA_GEMM_BLOCKING overrides it for that comparison).
#[cfg(target_arch = "x86_64")]
static AVX512: MicroKernel = MicroKernel {
    mr: avx512::MR,
    nr: avx512::NR,
    fallback: Blocking {
        mc: 144,
        kc: 384,
        nc: 3072,
    },
    from_caches: false,
    blocking: OnceLock::new(),
    run: avx512::kernel::<{ avx512::MR }>,
    edge: Some(&avx512::EDGE),
    simd_pack: true,
    wide_epilogue: true,
    format: PanelFormat::F32,
};

// No measured constants yet: the cache rule, in pair words (on Zen 5's 48 KiB L1d, 1 MiB L2
// and 32 MiB L3 over 2 CPUs: kc 384 depths, mc 672, nc 10912). Its packers and the gated
// epilogue need AVX2 too, which every AVX-512 CPU has.
#[cfg(target_arch = "x86_64")]
static AVX512_BF16: MicroKernel = MicroKernel {
    mr: avx512_bf16::MR,
    nr: avx512_bf16::NR,
    fallback: Blocking {
        mc: 144,
        kc: 768,
        nc: 3072,
    },
    from_caches: true,
    blocking: OnceLock::new(),
    run: avx512_bf16::kernel::<{ avx512_bf16::MR }>,
    edge: Some(&avx512_bf16::EDGE),
    simd_pack: true,
    wide_epilogue: true,
    format: PanelFormat::Bf16Pairs,
};

impl MicroKernel {
    /// The cache blocking on this machine (see [`blocking`](super::blocking)).
    pub(crate) fn blocking(&self) -> Blocking {
        *self.blocking.get_or_init(|| {
            let per_word = self.depths_per_word();
            Blocking::detect(self.mr, self.nr, self.fallback, self.from_caches, per_word)
        })
    }

    /// Bytes one weight element takes in the packed panels (f32: 4; bf16 pairs: 2).
    pub(crate) fn packed_element_bytes(&self) -> usize {
        std::mem::size_of::<f32>() / self.depths_per_word()
    }

    /// Depths one panel word holds.
    fn depths_per_word(&self) -> usize {
        match self.format {
            PanelFormat::F32 => 1,
            PanelFormat::Bf16Pairs => 2,
        }
    }

    /// Words deep a panel of `depths` depths is (its `kc` for the microkernel call).
    #[inline]
    pub(crate) fn words(&self, depths: usize) -> usize {
        depths.div_ceil(self.depths_per_word())
    }

    /// The kernel that computes the first `rows` rows of a panel (`rows ≥ mr`: the full
    /// one): an edge kernel where the ISA has them, else the full kernel, whose extra rows
    /// the caller leaves unread.
    #[inline]
    pub(crate) fn rows_kernel(&self, rows: usize) -> KernelFn {
        match self.edge {
            Some(edge) if rows < self.mr => edge[rows - 1],
            _ => self.run,
        }
    }

    /// The gated epilogue's vector width on this CPU.
    pub(crate) fn epilogue_lanes(&self) -> EpilogueLanes {
        if !self.use_simd_pack() {
            return EpilogueLanes::Scalar;
        }
        #[cfg(target_arch = "x86_64")]
        if self.wide_epilogue && std::arch::is_x86_feature_detected!("avx512f") {
            return EpilogueLanes::Avx512;
        }
        EpilogueLanes::Avx2
    }

    /// Whether the AVX2/F16C packers and the AVX2+FMA epilogue may run.
    pub(crate) fn use_simd_pack(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            self.simd_pack
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    pub(crate) fn pack_lanes(&self, panel: &mut [f32], kc: usize, lanes: &[Option<Lane<'_>>]) {
        #[cfg(target_arch = "x86_64")]
        if self.format == PanelFormat::Bf16Pairs {
            // SAFETY: the bf16 kernel is chosen only where AVX-512-BF16 was detected.
            unsafe { avx512_bf16::pack_b_lanes(panel, kc, lanes) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.use_simd_pack() {
            // SAFETY: AVX2 and F16C were detected; lane ranges are checked inside.
            unsafe { avx2::pack_b_lanes(panel, kc, lanes) };
            return;
        }
        pack::pack_b_lanes(panel, kc, lanes);
    }

    /// Packs an A block (see [`pack::pack_a`]) with this kernel's `mr`.
    pub(crate) fn pack_a(
        &self,
        dst: &mut [f32],
        x: &[f32],
        ldx: usize,
        rows: Range<usize>,
        ks: Range<usize>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.format == PanelFormat::Bf16Pairs {
            // SAFETY: AVX-512-BF16 was detected; mr = 12.
            unsafe { avx512_bf16::pack_a(dst, x, ldx, rows, ks, self.mr) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.use_simd_pack() && self.mr.is_multiple_of(2) {
            // SAFETY: AVX2 was detected; the ranges are those the portable packer takes.
            unsafe { avx2::pack_a(dst, x, ldx, rows, ks, self.mr) };
            return;
        }
        pack::pack_a(dst, x, ldx, rows, ks, self.mr);
    }

    /// Packs a B block of `jn` panels from rows of `Wᵀ` (see [`pack::pack_b_krows`]).
    pub(crate) fn pack_krows(
        &self,
        dst: &mut [f32],
        kc: usize,
        jn: usize,
        view: WeightView<'_>,
        row_start: impl Fn(usize) -> usize,
        cols: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.format == PanelFormat::Bf16Pairs {
            // SAFETY: AVX-512-BF16 was detected; nr = 32.
            unsafe { avx512_bf16::pack_b_krows(dst, self.nr, kc, jn, view, row_start, cols) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.use_simd_pack() && self.nr.is_multiple_of(8) {
            // SAFETY: AVX2 and F16C were detected; nr is a multiple of 8.
            unsafe { avx2::pack_b_krows(dst, self.nr, kc, jn, view, row_start, cols) };
            return;
        }
        pack::pack_b_krows(dst, self.nr, kc, jn, view, row_start, cols);
    }

    /// The kernel `cpu`'s GEMMs run: its ISA's, or the bf16 one when it computes in bf16
    /// (which [`Cpu::with_compute`] allows only where the CPU has AVX-512-BF16).
    pub(crate) fn for_cpu(cpu: &Cpu) -> &'static MicroKernel {
        match cpu.compute() {
            Compute::F32 => Self::for_isa(cpu.isa()),
            #[cfg(target_arch = "x86_64")]
            Compute::Bf16 => &AVX512_BF16,
            #[cfg(not(target_arch = "x86_64"))]
            Compute::Bf16 => unreachable!("bf16 compute is refused off x86-64"),
        }
    }

    pub(crate) fn for_isa(isa: Isa) -> &'static MicroKernel {
        match isa {
            Isa::Portable => &PORTABLE,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => &AVX2,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512F => &AVX512,
            #[cfg(not(target_arch = "x86_64"))]
            _ => &PORTABLE,
        }
    }
}
