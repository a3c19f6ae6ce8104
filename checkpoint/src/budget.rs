//! How much memory one load may allocate. Tensors are ranges of memory maps and cost no
//! allocation; what a load does allocate is sized by what the file declares — a pickle
//! record, decompressed storages, copies of non-contiguous views, f32 upcasts — so a
//! crafted file could declare far more than the machine has (a zip bomb, or a thousand
//! transposed views of one storage). Every such allocation is reserved here first, against
//! a cap: `LoadOptions::memory_cap`, else `ECOVLA_MEMORY_CAP`, else the physical memory.

use std::path::Path;

use crate::CheckpointError;

/// The environment variable that overrides the default cap.
pub const MEMORY_CAP_ENV: &str = "ECOVLA_MEMORY_CAP";

/// The running total of one load's allocations.
#[derive(Debug)]
pub(crate) struct AllocationBudget {
    cap: u64,
    used: u64,
}

impl AllocationBudget {
    pub fn new(cap: u64) -> Self {
        Self { cap, used: 0 }
    }

    /// Reserves `bytes` for `what` (read from `file`), or refuses before anything is
    /// allocated.
    pub fn reserve(
        &mut self,
        file: &Path,
        what: impl FnOnce() -> String,
        bytes: u64,
    ) -> Result<(), CheckpointError> {
        match self.used.checked_add(bytes) {
            Some(total) if total <= self.cap => {
                self.used = total;
                Ok(())
            }
            _ => Err(CheckpointError::MemoryCap {
                file: file.to_path_buf(),
                what: what(),
                requested: bytes,
                used: self.used,
                cap: self.cap,
            }),
        }
    }
}

/// `1234`, `512K`, `64M`, `16G`, `1T` (powers of 1024; a trailing `B`/`iB` is allowed).
pub fn parse_memory_size(text: &str) -> Option<u64> {
    let t = text.trim();
    let t = t
        .strip_suffix("iB")
        .or_else(|| t.strip_suffix('B'))
        .unwrap_or(t);
    let (digits, shift) = match t.char_indices().last()? {
        (i, 'K' | 'k') => (&t[..i], 10),
        (i, 'M' | 'm') => (&t[..i], 20),
        (i, 'G' | 'g') => (&t[..i], 30),
        (i, 'T' | 't') => (&t[..i], 40),
        _ => (t, 0),
    };
    digits
        .trim()
        .parse::<u64>()
        .ok()?
        .checked_mul(1u64 << shift)
}

/// The physical memory (`MemTotal` in `/proc/meminfo`), where the system says.
fn physical_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// The cap when the options name none: `ECOVLA_MEMORY_CAP`, else the physical memory, else
/// no cap (a system that does not say how much memory it has).
pub fn default_memory_cap() -> Result<u64, CheckpointError> {
    match std::env::var(MEMORY_CAP_ENV) {
        Ok(value) => parse_memory_size(&value).ok_or(CheckpointError::BadMemoryCap { value }),
        Err(_) => Ok(physical_memory().unwrap_or(u64::MAX)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_sizes() {
        assert_eq!(parse_memory_size("1234"), Some(1234));
        assert_eq!(parse_memory_size("512K"), Some(512 << 10));
        assert_eq!(parse_memory_size("64MiB"), Some(64 << 20));
        assert_eq!(parse_memory_size(" 16G "), Some(16 << 30));
        assert_eq!(parse_memory_size("2TB"), Some(2 << 40));
        assert_eq!(parse_memory_size("lots"), None);
        assert_eq!(parse_memory_size(""), None);
        assert_eq!(parse_memory_size("99999999999T"), None);
    }

    #[test]
    fn reservations_add_up_to_the_cap() {
        let mut b = AllocationBudget::new(100);
        b.reserve(Path::new("f.pt"), || "a".into(), 60).unwrap();
        b.reserve(Path::new("f.pt"), || "b".into(), 40).unwrap();
        let err = b
            .reserve(Path::new("f.pt"), || "storage `c`".into(), 1)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("f.pt") && err.contains("storage `c`") && err.contains("100-byte cap"),
            "{err}"
        );
        assert!(physical_memory().is_some_and(|m| m > 1 << 20));
    }
}
