//! For tests in other crates: a CPU device computing in bf16 where this CPU can.

use crate::cpu::Cpu;
use crate::{Compute, Device};

/// A CPU device of `threads` workers whose GEMMs multiply in bf16, for the test `what`, or
/// `None` (with the reason printed) where this CPU lacks AVX-512-BF16.
pub fn bf16_compute_or_skip(what: &str, threads: usize) -> Option<Device> {
    match Cpu::new(Some(threads)).with_compute(Compute::Bf16) {
        Ok(cpu) => Some(Device::from_cpu(cpu)),
        Err(e) => {
            eprintln!("SKIPPED {what}: {e}");
            None
        }
    }
}
