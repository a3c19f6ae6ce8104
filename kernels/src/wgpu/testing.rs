//! The GPU that tests run on, one rule for every crate's tests: the adapter wgpu picks
//! (lavapipe, Mesa's Vulkan software device, on a machine without a GPU). Where wgpu finds
//! none, a test says so on stderr and skips — unless `ECOVLA_REQUIRE_WGPU` is set, as CI
//! sets it, where that is a failure: CI must never pass GPU tests by skipping them.

use super::AdapterRequest;
use crate::Device;

/// The name of the variable that turns a missing GPU into a test failure.
pub const REQUIRE_WGPU: &str = "ECOVLA_REQUIRE_WGPU";

/// A wgpu device for the test `what`, or `None` (with the reason printed) where this
/// machine has none. Panics where none opens and [`REQUIRE_WGPU`] is set.
pub fn device_or_skip(what: &str) -> Option<Device> {
    match Device::wgpu(&AdapterRequest::default()) {
        Ok(d) => Some(d),
        Err(e) if std::env::var_os(REQUIRE_WGPU).is_some() => {
            panic!("{REQUIRE_WGPU} is set but no wgpu device opened for {what}: {e}")
        }
        Err(e) => {
            eprintln!("SKIPPED {what}: no wgpu device on this machine ({e})");
            None
        }
    }
}
