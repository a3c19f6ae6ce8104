use std::sync::Arc;

use super::team::Team;
use crate::{Compute, Isa, KernelError};

/// The execution context of the CPU kernels: which instruction set they use, the precision
/// the GEMMs multiply in, and the [`Team`] of threads they run on. Cheap to share by reference;
/// build one per runtime.
pub struct Cpu {
    isa: Isa,
    compute: Compute,
    team: Arc<Team>,
}

impl std::fmt::Debug for Cpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cpu")
            .field("isa", &self.isa)
            .field("compute", &self.compute)
            .field("threads", &self.threads())
            .finish()
    }
}

impl Cpu {
    /// The best ISA of this machine, `threads` worker threads (`None`: one per logical CPU).
    pub fn new(threads: Option<usize>) -> Self {
        Self::build(Isa::detect(), threads)
    }

    /// The kernels of `isa` where one is forced, else the best of this machine (as
    /// [`Cpu::new`]); an error if this CPU cannot run the forced one.
    pub fn open(isa: Option<Isa>, threads: Option<usize>) -> Result<Self, KernelError> {
        match isa {
            None => Ok(Self::new(threads)),
            Some(isa) => Self::with_isa(isa, threads),
        }
    }

    /// Forces an instruction set; an error if this CPU cannot run it.
    pub fn with_isa(isa: Isa, threads: Option<usize>) -> Result<Self, KernelError> {
        let missing = isa.missing_features();
        if !missing.is_empty() {
            return Err(KernelError::UnsupportedIsa {
                isa,
                reason: format!(
                    "needs the CPU features {}, which this CPU does not report (its best is {})",
                    missing.join(" + "),
                    Isa::detect()
                ),
            });
        }
        Ok(Self::build(isa, threads))
    }

    fn build(isa: Isa, threads: Option<usize>) -> Self {
        let threads = threads.filter(|&t| t > 0).unwrap_or_else(default_threads);
        Self {
            isa,
            compute: Compute::F32,
            team: Arc::new(Team::new(threads)),
        }
    }

    /// A context on the same threads with the GEMMs multiplying in `compute`: an error
    /// naming what is missing when this CPU cannot run it, or when the context's instruction
    /// set is not the one its kernel needs (bf16 runs on the AVX-512 context only).
    pub fn with_compute(&self, compute: Compute) -> Result<Self, KernelError> {
        let missing = compute.missing_features();
        if !missing.is_empty() {
            return Err(KernelError::UnsupportedCompute {
                compute,
                reason: format!(
                    "needs the CPU features {}, which this CPU does not report",
                    missing.join(" + ")
                ),
            });
        }
        if compute == Compute::Bf16 && self.isa != Isa::Avx512F {
            return Err(KernelError::UnsupportedCompute {
                compute,
                reason: format!(
                    "runs on the {} kernels, but this context is forced to {}",
                    Isa::Avx512F,
                    self.isa
                ),
            });
        }
        Ok(Self {
            isa: self.isa,
            compute,
            team: self.team.clone(),
        })
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The precision the GEMMs and fused gated MLPs multiply in.
    pub fn compute(&self) -> Compute {
        self.compute
    }

    pub fn threads(&self) -> usize {
        self.team.threads()
    }

    /// The threads the kernels split their parallel loops over: the calling thread and
    /// workers that stay awake between calls (see [`Team`]).
    pub fn team(&self) -> &Team {
        &self.team
    }
}

/// One thread per logical CPU, or `ECOVLA_THREADS` when set.
pub fn default_threads() -> usize {
    std::env::var("ECOVLA_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&t: &usize| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}
