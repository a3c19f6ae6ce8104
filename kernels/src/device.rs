//! [`Device`]: where tensors live and ops run.
//!
//! A device is a cheap handle (clone it freely). Two backends, variants of the private
//! `Backend` enum that every op dispatches on in one `match`: the CPU ([`crate::cpu`]:
//! runtime SIMD dispatch and a thread pool) and a GPU through wgpu ([`crate::wgpu`]: WGSL
//! kernels, resident tensors and weights).
//!
//! **Why an enum and not a trait.** The set of backends is closed and compiled into this
//! crate, and everything above it — blocks, adapters, the engine, the plugin ABI — must stay
//! non-generic: `Policy` is a trait object that crosses a C ABI, and a `B: Backend`
//! parameter would spread into every block, adapter and policy type (one monomorphized copy
//! per backend, no `dyn Policy` over a generic backbone). One `match` per op call costs
//! nothing next to the op itself; a new backend changes this crate and nothing above it.

use std::sync::{Arc, OnceLock};

use crate::cpu::Cpu;
use crate::wgpu::{AdapterRequest, Gpu};
use crate::{Isa, KernelError};

/// Where tensors live and ops run; see the module docs.
#[derive(Clone)]
pub struct Device {
    backend: Backend,
}

#[derive(Clone)]
pub(crate) enum Backend {
    Cpu(Arc<CpuDevice>),
    Wgpu(Arc<Gpu>),
}

/// The CPU backend: the kernel context, and a one-thread context of the same ISA for work
/// split into independent parts ([`Device::map_parts`]), made on first use.
pub(crate) struct CpuDevice {
    pub(crate) cpu: Cpu,
    single: OnceLock<Device>,
}

impl std::fmt::Debug for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.describe())
    }
}

impl Device {
    /// The CPU with its best instruction set and `threads` workers (`None` or 0: one per
    /// logical CPU, or `ECOVLA_THREADS`).
    pub fn cpu(threads: Option<usize>) -> Device {
        Self::from_cpu(Cpu::new(threads))
    }

    /// The CPU with a forced instruction set (tests cover every path the machine has); an
    /// error if this CPU cannot run it.
    pub fn cpu_with_isa(isa: Isa, threads: Option<usize>) -> Result<Device, KernelError> {
        Ok(Self::from_cpu(Cpu::with_isa(isa, threads)?))
    }

    /// A device over an existing CPU kernel context.
    pub fn from_cpu(cpu: Cpu) -> Device {
        Device {
            backend: Backend::Cpu(Arc::new(CpuDevice {
                cpu,
                single: OnceLock::new(),
            })),
        }
    }

    /// The GPU `request` selects, through wgpu; an error that lists the adapters found
    /// when none matches (or none exists).
    pub fn wgpu(request: &AdapterRequest) -> Result<Device, KernelError> {
        Ok(Device {
            backend: Backend::Wgpu(Arc::new(Gpu::open(request)?)),
        })
    }

    pub(crate) fn backend(&self) -> &Backend {
        &self.backend
    }

    /// The CPU kernel context, when this is the CPU (benchmarks and kernel tests).
    pub fn as_cpu(&self) -> Option<&Cpu> {
        match &self.backend {
            Backend::Cpu(c) => Some(&c.cpu),
            Backend::Wgpu(_) => None,
        }
    }

    /// Whether tensors of this device live in host memory (no transfers needed).
    pub fn is_host(&self) -> bool {
        matches!(self.backend, Backend::Cpu(_))
    }

    /// The adapter, when this is a GPU.
    pub fn gpu_adapter(&self) -> Option<&crate::wgpu::AdapterEntry> {
        match &self.backend {
            Backend::Cpu(_) => None,
            Backend::Wgpu(g) => Some(&g.entry),
        }
    }

    /// One line for logs and reports: `cpu (avx512f, 2 threads)`, `wgpu (NVIDIA …, vulkan,
    /// subgroup GEMM)` (the last where the GEMM runs its subgroup path).
    pub fn describe(&self) -> String {
        match &self.backend {
            Backend::Cpu(c) => format!(
                "cpu ({}{}, {} thread{})",
                c.cpu.isa(),
                match c.cpu.compute() {
                    crate::Compute::F32 => "",
                    crate::Compute::Bf16 => ", bf16 compute",
                },
                c.cpu.threads(),
                if c.cpu.threads() == 1 { "" } else { "s" }
            ),
            Backend::Wgpu(g) => format!(
                "wgpu ({}, {}{})",
                g.entry.name,
                g.entry.backend,
                if g.subgroups { ", subgroup GEMM" } else { "" }
            ),
        }
    }

    /// How many workers run the ops in parallel (CPU threads; 1 for a GPU, whose
    /// parallelism is inside each kernel).
    pub fn threads(&self) -> usize {
        match &self.backend {
            Backend::Cpu(c) => c.cpu.threads(),
            Backend::Wgpu(_) => 1,
        }
    }

    /// Whether `self` and `other` are the same device (one handle cloned).
    pub fn same_as(&self, other: &Device) -> bool {
        match (&self.backend, &other.backend) {
            (Backend::Cpu(a), Backend::Cpu(b)) => Arc::ptr_eq(a, b),
            (Backend::Wgpu(a), Backend::Wgpu(b)) => Arc::ptr_eq(a, b),
            _ => false,
        }
    }

    /// Runs a whole stage of ops. On the CPU, on the calling thread, which takes part in
    /// every kernel's work with the team's workers (see [`Cpu::team`]). On a GPU, the
    /// stage's ops are recorded into one batch that is submitted when the stage returns.
    pub fn install<R: Send>(&self, stage: impl FnOnce() -> R + Send) -> R {
        match &self.backend {
            Backend::Cpu(_) => stage(),
            Backend::Wgpu(g) => {
                let r = stage();
                g.flush();
                r
            }
        }
    }

    /// What has crossed between the host and a GPU device since it was opened (`None` on
    /// the CPU, whose tensors are host memory).
    pub fn transfer_counts(&self) -> Option<crate::wgpu::TransferCounts> {
        match &self.backend {
            Backend::Cpu(_) => None,
            Backend::Wgpu(g) => Some(g.transfer_counts()),
        }
    }

    /// Waits until everything the device was given has run, and reports a GPU error that
    /// happened meanwhile (the CPU runs ops synchronously: nothing to wait for).
    pub fn synchronize(&self) -> Result<(), KernelError> {
        match &self.backend {
            Backend::Cpu(_) => Ok(()),
            Backend::Wgpu(g) => {
                g.submit()?;
                g.wait()
            }
        }
    }

    /// Runs `f(device, part)` for every part and returns the results in order. On the CPU
    /// with several threads and parts, the parts run in parallel, one per worker, each on a
    /// one-thread device of the same ISA — independent whole parts (one camera image through
    /// a vision tower) scale across threads better than each of their kernels does. The
    /// kernels' results do not depend on the thread count, so neither do the parts'.
    pub fn map_parts<T, R, F>(&self, parts: Vec<T>, f: F) -> Vec<R>
    where
        T: Send,
        R: Send,
        F: Fn(&Device, T) -> R + Sync + Send,
    {
        match &self.backend {
            Backend::Cpu(c) if parts.len() > 1 && c.cpu.threads() > 1 => {
                let single = c.single.get_or_init(|| {
                    let cpu = Cpu::with_isa(c.cpu.isa(), Some(1))
                        .and_then(|cpu| cpu.with_compute(c.cpu.compute()))
                        .expect("the ISA and compute of a running context are supported");
                    Device::from_cpu(cpu)
                });
                let mut slots: Vec<(Option<T>, Option<R>)> =
                    parts.into_iter().map(|p| (Some(p), None)).collect();
                c.cpu.team().for_each_mut(&mut slots, |_, (part, result)| {
                    *result = part.take().map(|p| f(single, p));
                });
                slots
                    .into_iter()
                    .map(|(_, r)| r.expect("every part ran"))
                    .collect()
            }
            Backend::Cpu(_) | Backend::Wgpu(_) => parts.into_iter().map(|p| f(self, p)).collect(),
        }
    }
}
