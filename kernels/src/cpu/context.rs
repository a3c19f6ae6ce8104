use crate::{Compute, Isa, KernelError};

/// The execution context of the CPU kernels: which instruction set they use, the precision
/// the GEMMs multiply in, and the thread pool they run on. Cheap to share by reference;
/// build one per runtime.
pub struct Cpu {
    isa: Isa,
    compute: Compute,
    pool: std::sync::Arc<rayon::ThreadPool>,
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

    /// Forces an instruction set; an error if this CPU cannot run it.
    pub fn with_isa(isa: Isa, threads: Option<usize>) -> Result<Self, KernelError> {
        if !isa.is_supported() {
            return Err(KernelError::UnsupportedIsa(isa));
        }
        Ok(Self::build(isa, threads))
    }

    fn build(isa: Isa, threads: Option<usize>) -> Self {
        let threads = threads.filter(|&t| t > 0).unwrap_or_else(default_threads);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("ecovla-kernel-{i}"))
            .build()
            .expect("building a rayon thread pool with a positive thread count");
        Self {
            isa,
            compute: Compute::F32,
            pool: std::sync::Arc::new(pool),
        }
    }

    /// A context on the same thread pool with the GEMMs multiplying in `compute`: an error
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
            pool: self.pool.clone(),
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
        self.pool.current_num_threads()
    }

    /// The pool the kernels run their parallel loops on. Run a whole stage inside
    /// `pool().install(..)`: a kernel called from outside the pool hands its work over and
    /// sleeps until it comes back (≈ 400 such calls per π0.5 action chunk), while nested
    /// calls from one of its workers split the work between the workers directly.
    pub fn pool(&self) -> &rayon::ThreadPool {
        &self.pool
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
