//! The C ABI between the `ecovla` host and an adapter plugin (a `cdylib`).
//!
//! Everything here is `#[repr(C)]` and built only from integers, `f64`, raw pointers and
//! `extern "C"` function pointers — types whose layout is fixed by the platform's C ABI,
//! not by the Rust compiler that built either side. Any change to a struct or to the
//! vtable below (a field added, removed, reordered or retyped, a function's signature, the
//! meaning of a status code or of a JSON message) bumps [`ECOVLA_PLUGIN_ABI_VERSION`].
//!
//! The loader reads [`PluginHeader::abi_version`] and [`PluginHeader::ecovla_version`]
//! first — the header's first two fields never move, whatever the ABI version — and
//! dereferences [`PluginHeader::vtable`] only when both match exactly.

use std::ffi::{c_char, c_void};

/// The plugin ABI version: the layout of every type in this module and the protocol of
/// every vtable function. Compared exactly (there is no "compatible" range).
///
/// - 1: the first vtable.
/// - 2: [`PluginVTable::set_initial_noise`] added (after `summary`, in the order of the
///   `Policy` trait's methods), so every `Policy` method crosses.
/// - 3: [`StepResultC::tokens`] added (a step's visual-token report, as JSON).
pub const ECOVLA_PLUGIN_ABI_VERSION: u32 = 3;

/// The ecovla version both sides must have been built from, compared exactly: the JSON
/// messages (config, summary, blocks) follow the serde types of that version.
pub const ECOVLA_VERSION: &str = env!("CARGO_PKG_VERSION");

/// [`ECOVLA_VERSION`], NUL-terminated, for the header.
pub const ECOVLA_VERSION_NUL: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");

/// The one symbol a plugin exports (an [`EntryFn`]). The `_v1` names the header layout;
/// the ABI version inside the header is still checked.
pub const ENTRY_SYMBOL: &str = "ecovla_plugin_entry_v1";

/// The exported entry point: returns a pointer to a `static` [`PluginHeader`] and does
/// nothing else (no allocation, no initialization, cannot panic).
pub type EntryFn = unsafe extern "C" fn() -> *const PluginHeader;

/// What [`ENTRY_SYMBOL`] returns. Lives in the plugin's static data for as long as the
/// library is loaded.
#[repr(C)]
pub struct PluginHeader {
    /// Never moves: the first field of every ABI version.
    pub abi_version: u32,
    /// NUL-terminated UTF-8; never moves: the second field of every ABI version.
    pub ecovla_version: *const c_char,
    /// Read only after both versions matched.
    pub vtable: *const PluginVTable,
}

// SAFETY: the header is immutable static data (pointers to static strings and a static
// vtable); sharing it between threads only reads it.
unsafe impl Sync for PluginHeader {}

/// Status of a vtable call.
pub type Status = u32;
/// Success; the outputs are filled.
pub const STATUS_OK: Status = 0;
/// The call failed; `err` holds the message (the error and its sources, `: `-joined).
pub const STATUS_ERROR: Status = 1;
/// The call panicked inside the plugin; the panic was caught there and `err` holds its
/// message. The policy is poisoned: every later call on it answers [`STATUS_POISONED`].
pub const STATUS_PANIC: Status = 2;
/// The policy panicked in an earlier call and can no longer be used.
pub const STATUS_POISONED: Status = 3;

/// Bytes borrowed from the caller for the duration of one call (UTF-8 text, a JSON or
/// TOML document, a tensor container). `ptr` may be null only when `len` is 0.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct BytesRef {
    pub ptr: *const u8,
    pub len: usize,
}

impl BytesRef {
    pub fn new(bytes: &[u8]) -> Self {
        Self {
            ptr: bytes.as_ptr(),
            len: bytes.len(),
        }
    }

    /// # Safety
    /// `ptr` must point to `len` readable bytes that outlive `'a` (or `len` is 0).
    pub unsafe fn as_slice<'a>(self) -> &'a [u8] {
        if self.len == 0 {
            &[]
        } else {
            std::slice::from_raw_parts(self.ptr, self.len)
        }
    }
}

/// Bytes allocated by the plugin and handed to the host, which reads them and gives them
/// back through [`PluginVTable::free_bytes`] — never frees them itself (the two sides may
/// have different allocators). An empty value (null, 0, 0) needs no freeing.
#[repr(C)]
pub struct OwnedBytes {
    pub ptr: *mut u8,
    pub len: usize,
    pub cap: usize,
}

impl OwnedBytes {
    pub const EMPTY: OwnedBytes = OwnedBytes {
        ptr: std::ptr::null_mut(),
        len: 0,
        cap: 0,
    };
}

/// One camera image, borrowed: `height × width × 3` bytes, row-major HWC.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct ImageRef {
    pub width: usize,
    pub height: usize,
    pub data: BytesRef,
}

/// One observation, borrowed for the duration of the call that receives it.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct ObservationRef {
    pub images: *const ImageRef,
    pub image_count: usize,
    pub state: *const f32,
    pub state_len: usize,
    pub prompt: BytesRef,
}

/// [`ecovla_core::report::StepReport`] field by field (options as a flag + value, booleans as
/// 0/1, the pass mode as 0 dense / 1 sparse).
#[repr(C)]
#[derive(Clone, Copy, Default)]
pub struct StepReportC {
    pub step: u64,
    pub has_similarity: u8,
    pub similarity: f64,
    pub has_threshold: u8,
    pub threshold: f64,
    pub triggered: u8,
    pub mode: u8,
    pub latency_vision: f64,
    pub latency_backbone: f64,
    pub latency_expert: f64,
    pub latency_prune: f64,
    pub latency_total: f64,
    pub flops: u64,
    pub flops_vision: u64,
    pub flops_llm: u64,
    pub flops_expert: u64,
    pub flops_dense_total: u64,
    pub kept_fraction: f64,
    pub pattern_generation: u64,
}

/// What a step returns: the report, the action chunk (`horizon × dim` little-endian f32
/// in each buffer), and the generation of the pattern the policy now holds (the host
/// re-reads the pattern when it changed).
#[repr(C)]
pub struct StepResultC {
    pub report: StepReportC,
    pub horizon: usize,
    pub dim: usize,
    pub actions: OwnedBytes,
    pub normalized: OwnedBytes,
    pub current_pattern_generation: u64,
    /// The report's `tokens` (`TokenReport`) as JSON; empty when the step ran no token
    /// reduction.
    pub tokens: OwnedBytes,
}

/// The host's observation source for [`PluginVTable::calibrate`]: fills `out` with the
/// next observation (valid until the next call or until `calibrate` returns) and answers
/// [`NEXT_SOME`], or answers [`NEXT_END`] / [`NEXT_FAILED`]. Never unwinds.
pub type NextObservationFn =
    unsafe extern "C" fn(ctx: *mut c_void, out: *mut ObservationRef) -> u32;
pub const NEXT_SOME: u32 = 1;
pub const NEXT_END: u32 = 0;
/// The host's iterator panicked (the host re-raises the panic after the call returns).
pub const NEXT_FAILED: u32 = 2;

/// An opaque policy owned by the plugin.
pub type PolicyHandle = *mut c_void;

/// The plugin's functions: `describe`, `create` and `destroy`, then one entry per method
/// of [`ecovla_core::model::Policy`] in the trait's order (`step`, `reset`, `summary`,
/// `set_initial_noise`, `inspect`, `blocks`, `pattern`, `set_recording`,
/// `write_pruning_dump`, `calibrate`), then `free_bytes`. Every function catches panics
/// before returning; `err` (when given) receives a UTF-8 message on a non-OK status. All
/// JSON documents are UTF-8 and described in [`super::wire`].
#[repr(C)]
pub struct PluginVTable {
    /// The adapter this plugin exports ([`super::wire::AdapterWire`] as JSON).
    pub describe: unsafe extern "C" fn(out: *mut OwnedBytes, err: *mut OwnedBytes) -> Status,
    /// Builds a policy from a config (TOML text of [`ecovla_core::config::Config`]).
    pub create: unsafe extern "C" fn(
        config_toml: BytesRef,
        out: *mut PolicyHandle,
        err: *mut OwnedBytes,
    ) -> Status,
    /// Frees a policy (catches and swallows a panic of its destructor).
    pub destroy: unsafe extern "C" fn(policy: PolicyHandle),
    pub step: unsafe extern "C" fn(
        policy: PolicyHandle,
        obs: *const ObservationRef,
        out: *mut StepResultC,
        err: *mut OwnedBytes,
    ) -> Status,
    pub reset: unsafe extern "C" fn(policy: PolicyHandle, err: *mut OwnedBytes) -> Status,
    /// [`ecovla_core::model::ModelSummary`] as JSON.
    pub summary: unsafe extern "C" fn(
        policy: PolicyHandle,
        out: *mut OwnedBytes,
        err: *mut OwnedBytes,
    ) -> Status,
    /// `Policy::set_initial_noise`: `noise` is a tensor container
    /// ([`super::wire::encode_noise`]: exactly one tensor, named
    /// [`super::wire::NOISE_TENSOR`]) borrowed for the call. A malformed container is
    /// [`STATUS_ERROR`] with a message naming what is wrong; so is a noise the policy
    /// refuses (its own error, e.g. a deterministic expert's `Unsupported`).
    pub set_initial_noise:
        unsafe extern "C" fn(policy: PolicyHandle, noise: BytesRef, err: *mut OwnedBytes) -> Status,
    /// The named tensors of `Policy::inspect` ([`super::wire::encode_tensors`]).
    pub inspect: unsafe extern "C" fn(
        policy: PolicyHandle,
        obs: *const ObservationRef,
        out: *mut OwnedBytes,
        err: *mut OwnedBytes,
    ) -> Status,
    /// The prunable blocks ([`super::wire::BlockWire`] list as JSON).
    pub blocks: unsafe extern "C" fn(
        policy: PolicyHandle,
        out: *mut OwnedBytes,
        err: *mut OwnedBytes,
    ) -> Status,
    /// The current pattern ([`super::wire::PatternWire`] as JSON).
    pub pattern: unsafe extern "C" fn(
        policy: PolicyHandle,
        out: *mut OwnedBytes,
        err: *mut OwnedBytes,
    ) -> Status,
    pub set_recording:
        unsafe extern "C" fn(policy: PolicyHandle, on: u8, err: *mut OwnedBytes) -> Status,
    /// Writes the pruning dump to a UTF-8 path.
    pub write_pruning_dump:
        unsafe extern "C" fn(policy: PolicyHandle, path: BytesRef, err: *mut OwnedBytes) -> Status,
    /// `E^(0)` over the host's observations ([`super::wire::EnergiesWire`] as JSON).
    pub calibrate: unsafe extern "C" fn(
        policy: PolicyHandle,
        next: NextObservationFn,
        ctx: *mut c_void,
        out: *mut OwnedBytes,
        err: *mut OwnedBytes,
    ) -> Status,
    /// Gives back bytes the plugin allocated.
    pub free_bytes: unsafe extern "C" fn(bytes: OwnedBytes),
}
