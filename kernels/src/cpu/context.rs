use crate::{Isa, KernelError};

/// The execution context of the CPU kernels: which instruction set they use and the thread
/// pool they run on. Cheap to share by reference; build one per runtime.
pub struct Cpu {
    isa: Isa,
    pool: rayon::ThreadPool,
}

impl std::fmt::Debug for Cpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cpu")
            .field("isa", &self.isa)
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
        Self { isa, pool }
    }

    pub fn isa(&self) -> Isa {
        self.isa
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
