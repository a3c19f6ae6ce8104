//! The plugin (guest) side: the `extern "C"` shims [`export_plugin!`](crate::export_plugin)
//! puts into an adapter's `cdylib`.
//!
//! Each shim converts the C arguments into Rust values (copying borrowed buffers), calls the
//! adapter's [`Policy`] inside [`std::panic::catch_unwind`], and converts the result back:
//! an error becomes [`STATUS_ERROR`] with its message, a panic becomes [`STATUS_PANIC`] with
//! the panic message — nothing unwinds into the host. A policy that panicked is *poisoned*
//! (its state may be half-updated): every later call on it answers [`STATUS_POISONED`],
//! except `destroy`.

use std::error::Error;
use std::ffi::c_void;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use super::abi::*;
use super::wire::{
    decode_noise, encode_tensors, AdapterWire, BlockWire, EnergiesWire, PatternWire, SummaryWire,
};
use ecovla_core::config::Config;
use ecovla_core::model::Policy;
use ecovla_core::observation::{Observation, RgbImage};
use ecovla_core::registry::AdapterEntry;

/// What [`export_plugin!`](crate::export_plugin) needs from the adapter crate.
pub trait PluginExport {
    /// The exported adapter; its descriptor's `build` constructs the policies.
    fn adapter() -> AdapterEntry;
}

/// The vtable of adapter `P` (what [`export_plugin!`](crate::export_plugin) stores in a
/// `static`).
pub const fn vtable<P: PluginExport>() -> PluginVTable {
    PluginVTable {
        describe: describe::<P>,
        create: create::<P>,
        destroy,
        step,
        reset,
        summary,
        set_initial_noise,
        inspect,
        blocks,
        pattern,
        set_recording,
        write_pruning_dump,
        calibrate,
        free_bytes,
    }
}

/// Exports an adapter from a `cdylib`: generates the `ecovla_plugin_entry_v1` symbol and
/// the vtable behind it. The argument is a function returning an
/// [`AdapterDescriptor`](ecovla_core::registry::AdapterDescriptor) or an
/// [`AdapterEntry`](ecovla_core::registry::AdapterEntry) whose `build` is set.
///
/// ```ignore
/// ecovla_plugin::export_plugin!(my_adapter::entry);
/// ```
///
/// Invoke it once per shared library (the symbol is unmangled, so two crates that both
/// invoke it cannot be linked into one binary; keep the invocation in a thin `cdylib` crate
/// when that matters).
#[macro_export]
macro_rules! export_plugin {
    ($adapter:path) => {
        #[doc(hidden)]
        pub struct __EcovlaPluginExport;

        impl $crate::export::PluginExport for __EcovlaPluginExport {
            fn adapter() -> $crate::AdapterEntry {
                ::core::convert::Into::into($adapter())
            }
        }

        /// The ecovla plugin entry point: a pointer to this library's static header.
        #[no_mangle]
        pub extern "C" fn ecovla_plugin_entry_v1() -> *const $crate::abi::PluginHeader {
            static VTABLE: $crate::abi::PluginVTable =
                $crate::export::vtable::<__EcovlaPluginExport>();
            static HEADER: $crate::abi::PluginHeader = $crate::abi::PluginHeader {
                abi_version: $crate::abi::ECOVLA_PLUGIN_ABI_VERSION,
                ecovla_version: $crate::abi::ECOVLA_VERSION_NUL.as_ptr()
                    as *const ::core::ffi::c_char,
                vtable: &VTABLE,
            };
            &HEADER
        }
    };
}

/// A policy as the plugin keeps it behind a [`PolicyHandle`].
struct GuestPolicy {
    policy: Box<dyn Policy>,
    poisoned: bool,
}

/// Hands `bytes` to the host (freed by [`free_bytes`]).
fn give(bytes: Vec<u8>) -> OwnedBytes {
    let mut v = std::mem::ManuallyDrop::new(bytes);
    OwnedBytes {
        ptr: v.as_mut_ptr(),
        len: v.len(),
        cap: v.capacity(),
    }
}

unsafe extern "C" fn free_bytes(bytes: OwnedBytes) {
    if !bytes.ptr.is_null() {
        // SAFETY: made by `give` from a Vec<u8> of this library's allocator.
        let _ = catch_unwind(|| drop(Vec::from_raw_parts(bytes.ptr, bytes.len, bytes.cap)));
    }
}

/// Writes `msg` into the host's error slot (when it gave one).
unsafe fn set_err(err: *mut OwnedBytes, msg: String) {
    if !err.is_null() {
        err.write(give(msg.into_bytes()));
    }
}

unsafe fn set_out(out: *mut OwnedBytes, bytes: Vec<u8>) -> Result<(), String> {
    if out.is_null() {
        return Err("null output pointer".into());
    }
    out.write(give(bytes));
    Ok(())
}

/// An error and its sources, `: `-joined (a source already quoted by its parent's message
/// is not repeated).
pub fn error_chain(e: &dyn Error) -> String {
    let mut msg = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !msg.contains(&text) {
            msg.push_str(": ");
            msg.push_str(&text);
        }
        source = s.source();
    }
    msg
}

fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    let msg = if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic with a non-string payload".to_string()
    };
    // A payload whose destructor panics is leaked rather than allowed to unwind.
    if let Err(p) = catch_unwind(AssertUnwindSafe(|| drop(payload))) {
        std::mem::forget(p);
    }
    msg
}

/// Runs `f` with panics caught: the status and, on failure, the message in `err`.
unsafe fn guard(err: *mut OwnedBytes, f: impl FnOnce() -> Result<(), String>) -> Status {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => STATUS_OK,
        Ok(Err(msg)) => {
            set_err(err, msg);
            STATUS_ERROR
        }
        Err(payload) => {
            set_err(err, panic_message(payload));
            STATUS_PANIC
        }
    }
}

/// [`guard`] on a policy: refuses a poisoned one and poisons it on a panic.
unsafe fn with_policy(
    handle: PolicyHandle,
    err: *mut OwnedBytes,
    f: impl FnOnce(&mut dyn Policy) -> Result<(), String>,
) -> Status {
    if handle.is_null() {
        set_err(err, "null policy handle".into());
        return STATUS_ERROR;
    }
    // SAFETY: the host passes back the handle `create` made and never shares it between
    // threads at once (`PluginPolicy` calls through `&mut self` or holds it exclusively).
    let g = &mut *(handle as *mut GuestPolicy);
    if g.poisoned {
        set_err(
            err,
            "the policy panicked earlier and can no longer be used".into(),
        );
        return STATUS_POISONED;
    }
    let status = guard(err, || f(&mut *g.policy));
    if status == STATUS_PANIC {
        g.poisoned = true;
    }
    status
}

/// Copies a borrowed observation.
///
/// # Safety
/// The pointers and lengths of `r` describe readable memory (the ABI's contract).
unsafe fn observation(r: &ObservationRef) -> Result<Observation, String> {
    let images: &[ImageRef] = if r.image_count == 0 {
        &[]
    } else if r.images.is_null() {
        return Err("observation: null image array".into());
    } else {
        std::slice::from_raw_parts(r.images, r.image_count)
    };
    let mut out = Vec::with_capacity(images.len());
    for (i, img) in images.iter().enumerate() {
        let want = img
            .width
            .checked_mul(img.height)
            .and_then(|n| n.checked_mul(3));
        if want != Some(img.data.len) || (img.data.len > 0 && img.data.ptr.is_null()) {
            return Err(format!(
                "observation image {i}: {}×{}×3 needs {:?} bytes, got {}",
                img.height, img.width, want, img.data.len
            ));
        }
        out.push(RgbImage {
            width: img.width,
            height: img.height,
            data: img.data.as_slice().to_vec(),
        });
    }
    let state = if r.state_len == 0 {
        Vec::new()
    } else if r.state.is_null() {
        return Err("observation: null state".into());
    } else {
        std::slice::from_raw_parts(r.state, r.state_len).to_vec()
    };
    let prompt = String::from_utf8(r.prompt.as_slice().to_vec())
        .map_err(|e| format!("observation prompt is not UTF-8: {e}"))?;
    Ok(Observation {
        images: out,
        state,
        prompt,
    })
}

fn json<T: serde::Serialize>(v: &T) -> Result<Vec<u8>, String> {
    serde_json::to_vec(v).map_err(|e| format!("serializing the reply: {e}"))
}

unsafe extern "C" fn describe<P: PluginExport>(
    out: *mut OwnedBytes,
    err: *mut OwnedBytes,
) -> Status {
    guard(err, || {
        let a = P::adapter();
        let wire = AdapterWire {
            name: a.descriptor.name,
            description: a.descriptor.description,
            info: a.info,
        };
        set_out(out, json(&wire)?)
    })
}

unsafe extern "C" fn create<P: PluginExport>(
    config_toml: BytesRef,
    out: *mut PolicyHandle,
    err: *mut OwnedBytes,
) -> Status {
    guard(err, || {
        if out.is_null() {
            return Err("null output pointer".into());
        }
        let text = std::str::from_utf8(config_toml.as_slice())
            .map_err(|e| format!("config is not UTF-8: {e}"))?;
        let config = Config::parse(text, Path::new("<config from the host>"))
            .map_err(|e| error_chain(&e))?;
        let adapter = P::adapter();
        let build = adapter.descriptor.build.ok_or_else(|| {
            format!(
                "adapter `{}` cannot build a policy",
                adapter.descriptor.name
            )
        })?;
        let device = config
            .model
            .open_device()
            .map_err(|e| format!("opening the device of [model]: {e}"))?;
        let policy = build(&config, device).map_err(|e| error_chain(&e))?;
        let g = Box::new(GuestPolicy {
            policy,
            poisoned: false,
        });
        out.write(Box::into_raw(g) as *mut c_void);
        Ok(())
    })
}

unsafe extern "C" fn destroy(handle: PolicyHandle) {
    if !handle.is_null() {
        // SAFETY: made by `create`; the host destroys each handle once.
        let g = Box::from_raw(handle as *mut GuestPolicy);
        if let Err(p) = catch_unwind(AssertUnwindSafe(|| drop(g))) {
            std::mem::forget(p);
        }
    }
}

unsafe extern "C" fn step(
    handle: PolicyHandle,
    obs: *const ObservationRef,
    out: *mut StepResultC,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        if obs.is_null() || out.is_null() {
            return Err("null observation or output pointer".into());
        }
        let o = observation(&*obs)?;
        let s = p.step(&o).map_err(|e| error_chain(&e))?;
        let r = &s.report;
        let report = StepReportC {
            step: r.step,
            has_similarity: r.similarity.is_some() as u8,
            similarity: r.similarity.unwrap_or(0.0),
            has_threshold: r.threshold.is_some() as u8,
            threshold: r.threshold.unwrap_or(0.0),
            triggered: r.triggered as u8,
            mode: match r.mode {
                ecovla_core::report::PassMode::Dense => 0,
                ecovla_core::report::PassMode::Sparse => 1,
            },
            latency_vision: r.latency_ms.vision,
            latency_backbone: r.latency_ms.backbone,
            latency_expert: r.latency_ms.expert,
            latency_prune: r.latency_ms.prune,
            latency_total: r.latency_ms.total,
            flops: r.flops,
            flops_vision: r.flops_detail.vision,
            flops_llm: r.flops_detail.llm,
            flops_expert: r.flops_detail.expert,
            flops_dense_total: r.flops_detail.dense_total,
            kept_fraction: r.kept_fraction,
            pattern_generation: r.pattern_generation,
        };
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        out.write(StepResultC {
            report,
            horizon: s.actions.horizon,
            dim: s.actions.dim,
            actions: give(f32s(&s.actions.actions)),
            normalized: give(f32s(&s.actions.normalized)),
            current_pattern_generation: p.pattern().generation(),
            tokens: match &r.tokens {
                Some(t) => give(json(t)?),
                None => OwnedBytes::EMPTY,
            },
        });
        Ok(())
    })
}

unsafe extern "C" fn reset(handle: PolicyHandle, err: *mut OwnedBytes) -> Status {
    with_policy(handle, err, |p| {
        p.reset();
        Ok(())
    })
}

unsafe extern "C" fn summary(
    handle: PolicyHandle,
    out: *mut OwnedBytes,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        set_out(out, json(&SummaryWire::from(&p.summary()))?)
    })
}

unsafe extern "C" fn set_initial_noise(
    handle: PolicyHandle,
    noise: BytesRef,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        if noise.len > 0 && noise.ptr.is_null() {
            return Err("initial noise container: null pointer".into());
        }
        let tensor = decode_noise(noise.as_slice())?;
        p.set_initial_noise(&tensor).map_err(|e| error_chain(&e))
    })
}

unsafe extern "C" fn inspect(
    handle: PolicyHandle,
    obs: *const ObservationRef,
    out: *mut OwnedBytes,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        if obs.is_null() {
            return Err("null observation".into());
        }
        let o = observation(&*obs)?;
        let tensors = p.inspect(&o).map_err(|e| error_chain(&e))?;
        set_out(out, encode_tensors(&tensors)?)
    })
}

unsafe extern "C" fn blocks(
    handle: PolicyHandle,
    out: *mut OwnedBytes,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        let wire: Vec<BlockWire> = p.blocks().iter().map(BlockWire::from).collect();
        set_out(out, json(&wire)?)
    })
}

unsafe extern "C" fn pattern(
    handle: PolicyHandle,
    out: *mut OwnedBytes,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        set_out(out, json(&PatternWire::from(p.pattern()))?)
    })
}

unsafe extern "C" fn set_recording(handle: PolicyHandle, on: u8, err: *mut OwnedBytes) -> Status {
    with_policy(handle, err, |p| {
        p.set_recording(on != 0);
        Ok(())
    })
}

unsafe extern "C" fn write_pruning_dump(
    handle: PolicyHandle,
    path: BytesRef,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        let path = std::str::from_utf8(path.as_slice())
            .map_err(|e| format!("dump path is not UTF-8: {e}"))?;
        p.write_pruning_dump(Path::new(path))
            .map_err(|e| error_chain(&e))
    })
}

/// The host's observations as an iterator.
struct HostObservations {
    next: NextObservationFn,
    ctx: *mut c_void,
    failed: bool,
    invalid: Option<String>,
}

impl Iterator for HostObservations {
    type Item = Observation;

    fn next(&mut self) -> Option<Observation> {
        if self.failed || self.invalid.is_some() {
            return None;
        }
        let mut r = ObservationRef {
            images: std::ptr::null(),
            image_count: 0,
            state: std::ptr::null(),
            state_len: 0,
            prompt: BytesRef::new(&[]),
        };
        // SAFETY: the host's callback and context, valid for the `calibrate` call.
        match unsafe { (self.next)(self.ctx, &mut r) } {
            NEXT_SOME => match unsafe { observation(&r) } {
                Ok(o) => Some(o),
                Err(e) => {
                    self.invalid = Some(e);
                    None
                }
            },
            NEXT_END => None,
            _ => {
                self.failed = true;
                None
            }
        }
    }
}

unsafe extern "C" fn calibrate(
    handle: PolicyHandle,
    next: NextObservationFn,
    ctx: *mut c_void,
    out: *mut OwnedBytes,
    err: *mut OwnedBytes,
) -> Status {
    with_policy(handle, err, |p| {
        let mut it = HostObservations {
            next,
            ctx,
            failed: false,
            invalid: None,
        };
        let (energies, frames) = p.calibrate(&mut it).map_err(|e| error_chain(&e))?;
        if it.failed {
            return Err("the host's observation source failed".into());
        }
        if let Some(e) = it.invalid {
            return Err(e);
        }
        set_out(out, json(&EnergiesWire::new(&energies, frames))?)
    })
}
