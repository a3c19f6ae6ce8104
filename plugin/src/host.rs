//! The host side: loading a plugin library and driving its policies through the vtable.

use std::any::Any;
use std::ffi::{c_void, CStr};
use std::mem::ManuallyDrop;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use thiserror::Error;

use super::abi::*;
use super::wire::{
    decode_tensors, encode_noise, AdapterWire, BlockWire, EnergiesWire, PatternWire, SummaryWire,
};
use ecovla_core::config::Config;
use ecovla_core::eap::{BlockDescriptor, EnergySet, PruningPattern};
use ecovla_core::engine::EngineError;
use ecovla_core::model::{ActionChunk, ModelSummary, Policy, StepOutput};
use ecovla_core::observation::Observation;
use ecovla_core::registry::{AdapterDescriptor, AdapterEntry, AdapterInfo, AdapterOrigin};
use ecovla_core::report::{PassMode, StepFlops, StepLatency, StepReport};
use ecovla_kernels::tensor::Tensor;

/// Why a plugin could not be loaded or a call into it failed.
#[derive(Debug, Error)]
pub enum PluginError {
    #[error("plugin {}: no such file", path.display())]
    NotFound { path: PathBuf },
    #[error("plugin {}: not a loadable shared library: {reason}", path.display())]
    NotALibrary { path: PathBuf, reason: String },
    #[error(
        "plugin {}: entry point `{symbol}` not found — is it an ecovla plugin (a cdylib that invokes `ecovla_plugin::export_plugin!`)? ({reason})",
        path.display()
    )]
    EntryMissing {
        path: PathBuf,
        symbol: &'static str,
        reason: String,
    },
    #[error(
        "plugin {}: plugin ABI version {plugin} does not match this host's plugin ABI version {host}; rebuild the plugin against ecovla {ecovla}",
        path.display()
    )]
    AbiMismatch {
        path: PathBuf,
        plugin: u32,
        host: u32,
        ecovla: &'static str,
    },
    #[error(
        "plugin {}: built against ecovla {plugin}, but this host is ecovla {host}; rebuild the plugin against ecovla {host}",
        path.display()
    )]
    VersionMismatch {
        path: PathBuf,
        plugin: String,
        host: &'static str,
    },
    #[error("plugin {}: invalid header: {detail}", path.display())]
    BadHeader { path: PathBuf, detail: String },
    #[error("plugin `{adapter}` ({}): {op} failed: {message}", path.display())]
    Failed {
        adapter: String,
        path: PathBuf,
        op: &'static str,
        message: String,
    },
    #[error(
        "plugin `{adapter}` ({}) panicked in {op}: {message} (the panic was caught in the plugin; this policy can no longer be used)",
        path.display()
    )]
    Panicked {
        adapter: String,
        path: PathBuf,
        op: &'static str,
        message: String,
    },
    #[error(
        "plugin `{adapter}` ({}): {op} refused: the policy panicked earlier and can no longer be used",
        path.display()
    )]
    Poisoned {
        adapter: String,
        path: PathBuf,
        op: &'static str,
    },
    #[error("plugin `{adapter}` ({}): malformed reply to {op}: {detail}", path.display())]
    Protocol {
        adapter: String,
        path: PathBuf,
        op: &'static str,
        detail: String,
    },
    #[error("config for plugin `{adapter}` cannot be passed on: {detail}")]
    Config { adapter: String, detail: String },
}

impl From<PluginError> for EngineError {
    /// A plugin policy's failure, as every [`Policy`] method answers it.
    fn from(e: PluginError) -> Self {
        EngineError::Plugin(Box::new(e))
    }
}

/// A loaded library. Never unloaded (see the module docs of [`super`]).
struct Loaded {
    _library: ManuallyDrop<libloading::Library>,
    vtable: *const PluginVTable,
    path: PathBuf,
    adapter: AdapterWire,
}

// SAFETY: `vtable` points to immutable static data of a library that is never unloaded;
// the functions behind it are safe to call from any thread (each policy handle is used by
// one thread at a time, see `PluginPolicy`).
unsafe impl Send for Loaded {}
unsafe impl Sync for Loaded {}

impl Loaded {
    fn vt(&self) -> &PluginVTable {
        // SAFETY: checked non-null at load; static data of a library that stays loaded.
        unsafe { &*self.vtable }
    }

    /// Copies plugin-owned bytes and gives them back to the plugin.
    fn take(&self, b: OwnedBytes) -> Vec<u8> {
        if b.ptr.is_null() {
            return Vec::new();
        }
        // SAFETY: the plugin handed over `len` initialized bytes at `ptr`.
        let v = unsafe { std::slice::from_raw_parts(b.ptr, b.len) }.to_vec();
        unsafe { (self.vt().free_bytes)(b) };
        v
    }

    /// Turns a status and its error slot into a result.
    fn check(&self, op: &'static str, status: Status, err: OwnedBytes) -> Result<(), PluginError> {
        let message = String::from_utf8_lossy(&self.take(err)).into_owned();
        let adapter = self.adapter.name.clone();
        let path = self.path.clone();
        match status {
            STATUS_OK => Ok(()),
            STATUS_ERROR => Err(PluginError::Failed {
                adapter,
                path,
                op,
                message,
            }),
            STATUS_PANIC => Err(PluginError::Panicked {
                adapter,
                path,
                op,
                message,
            }),
            STATUS_POISONED => Err(PluginError::Poisoned { adapter, path, op }),
            other => Err(PluginError::Protocol {
                adapter,
                path,
                op,
                detail: format!("unknown status {other}"),
            }),
        }
    }

    fn protocol(&self, op: &'static str, detail: impl std::fmt::Display) -> PluginError {
        PluginError::Protocol {
            adapter: self.adapter.name.clone(),
            path: self.path.clone(),
            op,
            detail: detail.to_string(),
        }
    }

    /// Calls a vtable function that answers bytes.
    fn bytes_call(
        &self,
        op: &'static str,
        f: impl FnOnce(*mut OwnedBytes, *mut OwnedBytes) -> Status,
    ) -> Result<Vec<u8>, PluginError> {
        let mut out = OwnedBytes::EMPTY;
        let mut err = OwnedBytes::EMPTY;
        let status = f(&mut out, &mut err);
        let bytes = self.take(out);
        self.check(op, status, err)?;
        Ok(bytes)
    }

    fn json_call<T: serde::de::DeserializeOwned>(
        &self,
        op: &'static str,
        f: impl FnOnce(*mut OwnedBytes, *mut OwnedBytes) -> Status,
    ) -> Result<T, PluginError> {
        let bytes = self.bytes_call(op, f)?;
        serde_json::from_slice(&bytes).map_err(|e| self.protocol(op, e))
    }
}

/// A plugin library, loaded and checked. Cheap to clone; policies keep it alive.
#[derive(Clone)]
pub struct PluginLibrary {
    inner: Arc<Loaded>,
}

impl std::fmt::Debug for PluginLibrary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PluginLibrary")
            .field("path", &self.inner.path)
            .field("adapter", &self.inner.adapter.name)
            .finish()
    }
}

impl PluginLibrary {
    /// Loads `path`, checks the plugin ABI version and the ecovla version it was built
    /// against (before any other call into it), and reads the adapter it exports.
    pub fn load(path: &Path) -> Result<Self, PluginError> {
        let path = path.to_path_buf();
        if !path.exists() {
            return Err(PluginError::NotFound { path });
        }
        if path.is_dir() {
            return Err(PluginError::NotALibrary {
                path,
                reason: "is a directory".into(),
            });
        }
        // A bare file name would make dlopen search the library path instead.
        let open_path = if path.components().count() == 1 {
            Path::new(".").join(&path)
        } else {
            path.clone()
        };
        // SAFETY: loading runs the library's initializers; an ecovla plugin (a Rust cdylib)
        // has none beyond the platform's. The user chose to load this file.
        let library = unsafe { libloading::Library::new(&open_path) }.map_err(|e| {
            PluginError::NotALibrary {
                path: path.clone(),
                reason: e.to_string(),
            }
        })?;
        let header = {
            // SAFETY: the symbol's type is the ABI's entry type; a library that exports
            // the name with another type is not an ecovla plugin (documented contract).
            let entry: libloading::Symbol<'_, EntryFn> = unsafe {
                library.get(ENTRY_SYMBOL.as_bytes())
            }
            .map_err(|e| PluginError::EntryMissing {
                path: path.clone(),
                symbol: ENTRY_SYMBOL,
                reason: e.to_string(),
            })?;
            // SAFETY: the entry point only returns a pointer to static data.
            unsafe { entry() }
        };
        // SAFETY: what the library's entry point returned; the library is kept loaded.
        unsafe { Self::open(library, header, path) }
    }

    /// Checks the header `library`'s entry point returned — both versions before anything
    /// else, the vtable only when they match — and reads the adapter it exports.
    ///
    /// # Safety
    /// `header` is null or points to a header (of any ABI version: only its first two
    /// fields are read before the versions matched) in the static data of `library`.
    unsafe fn open(
        library: libloading::Library,
        header: *const PluginHeader,
        path: PathBuf,
    ) -> Result<Self, PluginError> {
        let bad = |detail: &str| PluginError::BadHeader {
            path: path.clone(),
            detail: detail.into(),
        };
        if header.is_null() {
            return Err(bad("the entry point returned a null header"));
        }
        // SAFETY: non-null; the first two fields have the same layout in every ABI version.
        let (abi, version_ptr) = unsafe { ((*header).abi_version, (*header).ecovla_version) };
        if abi != ECOVLA_PLUGIN_ABI_VERSION {
            return Err(PluginError::AbiMismatch {
                path,
                plugin: abi,
                host: ECOVLA_PLUGIN_ABI_VERSION,
                ecovla: ECOVLA_VERSION,
            });
        }
        if version_ptr.is_null() {
            return Err(bad("null ecovla version"));
        }
        // SAFETY: a NUL-terminated static string (ABI contract, same ABI version).
        let version = unsafe { CStr::from_ptr(version_ptr) }
            .to_string_lossy()
            .into_owned();
        if version != ECOVLA_VERSION {
            return Err(PluginError::VersionMismatch {
                path,
                plugin: version,
                host: ECOVLA_VERSION,
            });
        }
        // SAFETY: both versions match, so the header has this ABI's layout.
        let vtable = unsafe { (*header).vtable };
        if vtable.is_null() {
            return Err(bad("null vtable"));
        }
        let mut loaded = Loaded {
            _library: ManuallyDrop::new(library),
            vtable,
            path,
            adapter: AdapterWire {
                name: "?".into(),
                description: String::new(),
                info: AdapterInfo::default(),
            },
        };
        let describe = loaded.vt().describe;
        // SAFETY: vtable call with valid out/err slots.
        loaded.adapter = loaded.json_call("describe", |out, err| unsafe { describe(out, err) })?;
        Ok(Self {
            inner: Arc::new(loaded),
        })
    }

    pub fn path(&self) -> &Path {
        &self.inner.path
    }

    /// The exported adapter's name.
    pub fn adapter_name(&self) -> &str {
        &self.inner.adapter.name
    }

    /// The registry entry of the exported adapter (origin: this plugin; no static factory,
    /// policies are built with [`PluginLibrary::create`]).
    pub fn entry(&self) -> AdapterEntry {
        let a = &self.inner.adapter;
        AdapterEntry {
            descriptor: AdapterDescriptor {
                name: a.name.clone(),
                description: a.description.clone(),
                origin: AdapterOrigin::Plugin {
                    path: self.inner.path.clone(),
                },
                build: None,
            },
            info: a.info.clone(),
        }
    }

    /// Builds a policy from `config` inside the plugin (its own kernel context, with
    /// `model.threads` workers).
    pub fn create(&self, config: &Config) -> Result<PluginPolicy, PluginError> {
        let lib = &self.inner;
        let text = toml::to_string(config).map_err(|e| PluginError::Config {
            adapter: lib.adapter.name.clone(),
            detail: e.to_string(),
        })?;
        let mut handle: PolicyHandle = std::ptr::null_mut();
        let mut err = OwnedBytes::EMPTY;
        // SAFETY: vtable call; the config bytes outlive it.
        let status =
            unsafe { (lib.vt().create)(BytesRef::new(text.as_bytes()), &mut handle, &mut err) };
        lib.check("create", status, err)?;
        if handle.is_null() {
            return Err(lib.protocol("create", "null policy handle"));
        }
        let mut policy = PluginPolicy {
            lib: self.inner.clone(),
            handle,
            blocks: Vec::new(),
            pattern: PruningPattern::dense(&[]),
            summary: ModelSummary {
                adapter: String::new(),
                description: String::new(),
                dims: Vec::new(),
                prunable_blocks: 0,
                prunable_groups: 0,
            },
            deferred: None,
        };
        let vt = lib.vt();
        let (summary_fn, blocks_fn) = (vt.summary, vt.blocks);
        let s: SummaryWire =
            lib.json_call("summary", |o, e| unsafe { summary_fn(handle, o, e) })?;
        policy.summary = s.into();
        let blocks: Vec<BlockWire> =
            lib.json_call("blocks", |o, e| unsafe { blocks_fn(handle, o, e) })?;
        policy.blocks = blocks
            .into_iter()
            .map(BlockDescriptor::try_from)
            .collect::<Result<_, _>>()
            .map_err(|e| lib.protocol("blocks", e))?;
        policy.refresh_pattern()?;
        Ok(policy)
    }
}

#[cfg(test)]
impl PluginLibrary {
    /// An [`export_plugin!`](crate::export_plugin) entry point linked into this test
    /// binary, checked and driven exactly as [`PluginLibrary::load`] does a shared
    /// library's; the "library" it keeps is the running program.
    pub(crate) fn in_process(entry: EntryFn) -> Result<Self, PluginError> {
        #[cfg(unix)]
        let this: libloading::Library = libloading::os::unix::Library::this().into();
        #[cfg(windows)]
        let this: libloading::Library = libloading::os::windows::Library::this()
            .expect("a handle to the running program")
            .into();
        // SAFETY: the entry point returns a pointer to a static header of this program.
        unsafe { Self::open(this, entry(), PathBuf::from("<in-process>")) }
    }
}

/// A policy living inside a plugin, driven through the vtable. Holds its library loaded.
///
/// Summary and blocks are read once at creation (static facts); the pattern is re-read
/// whenever a step reports a new pattern generation and after `reset`. Errors of the
/// infallible trait methods (`reset`, `set_recording`) are returned by the next `step`.
pub struct PluginPolicy {
    lib: Arc<Loaded>,
    handle: PolicyHandle,
    blocks: Vec<BlockDescriptor>,
    pattern: PruningPattern,
    summary: ModelSummary,
    deferred: Option<PluginError>,
}

// SAFETY: the handle is the plugin's `Box<dyn Policy>` (a `Send` type) and is used through
// `&mut self` only, so moving the owner to another thread moves the policy.
unsafe impl Send for PluginPolicy {}

impl Drop for PluginPolicy {
    fn drop(&mut self) {
        // SAFETY: our handle, destroyed once.
        unsafe { (self.lib.vt().destroy)(self.handle) };
    }
}

/// An observation's borrowed C view; `images` keeps the image array alive.
fn observation_ref(o: &Observation, images: &mut Vec<ImageRef>) -> ObservationRef {
    images.clear();
    images.extend(o.images.iter().map(|i| ImageRef {
        width: i.width,
        height: i.height,
        data: BytesRef::new(&i.data),
    }));
    ObservationRef {
        images: images.as_ptr(),
        image_count: images.len(),
        state: o.state.as_ptr(),
        state_len: o.state.len(),
        prompt: BytesRef::new(o.prompt.as_bytes()),
    }
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect()
}

fn report_from(r: &StepReportC) -> Result<StepReport, String> {
    Ok(StepReport {
        step: r.step,
        similarity: (r.has_similarity != 0).then_some(r.similarity),
        threshold: (r.has_threshold != 0).then_some(r.threshold),
        triggered: r.triggered != 0,
        mode: match r.mode {
            0 => PassMode::Dense,
            1 => PassMode::Sparse,
            m => return Err(format!("unknown pass mode {m}")),
        },
        latency_ms: StepLatency {
            vision: r.latency_vision,
            backbone: r.latency_backbone,
            expert: r.latency_expert,
            prune: r.latency_prune,
            total: r.latency_total,
        },
        flops: r.flops,
        flops_detail: StepFlops {
            vision: r.flops_vision,
            llm: r.flops_llm,
            expert: r.flops_expert,
            dense_total: r.flops_dense_total,
        },
        kept_fraction: r.kept_fraction,
        pattern_generation: r.pattern_generation,
        tokens: None,
    })
}

/// The host's iterator behind [`NextObservationFn`].
struct HostIter<'a> {
    iter: &'a mut dyn Iterator<Item = Observation>,
    current: Option<Observation>,
    images: Vec<ImageRef>,
    panic: Option<Box<dyn Any + Send>>,
}

unsafe extern "C" fn next_observation(ctx: *mut c_void, out: *mut ObservationRef) -> u32 {
    // SAFETY: `ctx` is the `HostIter` of the running `calibrate` call, untouched by the
    // host while the plugin runs.
    let h = &mut *(ctx as *mut HostIter<'_>);
    match catch_unwind(AssertUnwindSafe(|| h.iter.next())) {
        Ok(Some(o)) => {
            let o = h.current.insert(o);
            let r = observation_ref(o, &mut h.images);
            if !out.is_null() {
                out.write(r);
            }
            NEXT_SOME
        }
        Ok(None) => NEXT_END,
        Err(p) => {
            h.panic = Some(p);
            NEXT_FAILED
        }
    }
}

impl PluginPolicy {
    /// The library this policy came from.
    pub fn library(&self) -> PluginLibrary {
        PluginLibrary {
            inner: self.lib.clone(),
        }
    }

    fn refresh_pattern(&mut self) -> Result<(), PluginError> {
        let (f, h) = (self.lib.vt().pattern, self.handle);
        let wire: PatternWire = self
            .lib
            .json_call("pattern", |o, e| unsafe { f(h, o, e) })?;
        self.pattern = wire
            .into_pattern(&self.blocks)
            .map_err(|e| self.lib.protocol("pattern", e))?;
        Ok(())
    }

    fn simple_call(
        &self,
        op: &'static str,
        f: impl FnOnce(*mut OwnedBytes) -> Status,
    ) -> Result<(), PluginError> {
        let mut err = OwnedBytes::EMPTY;
        let status = f(&mut err);
        self.lib.check(op, status, err)
    }
}

impl Policy for PluginPolicy {
    fn step(&mut self, obs: &Observation) -> Result<StepOutput, EngineError> {
        if let Some(e) = self.deferred.take() {
            return Err(e.into());
        }
        let mut images = Vec::new();
        let r = observation_ref(obs, &mut images);
        let mut out = StepResultC {
            report: StepReportC::default(),
            horizon: 0,
            dim: 0,
            actions: OwnedBytes::EMPTY,
            normalized: OwnedBytes::EMPTY,
            current_pattern_generation: 0,
            tokens: OwnedBytes::EMPTY,
        };
        let mut err = OwnedBytes::EMPTY;
        // SAFETY: vtable call; `r` borrows `obs` and `images`, both alive for the call.
        let status = unsafe { (self.lib.vt().step)(self.handle, &r, &mut out, &mut err) };
        let actions = self.lib.take(out.actions);
        let normalized = self.lib.take(out.normalized);
        let tokens = self.lib.take(out.tokens);
        self.lib.check("step", status, err)?;
        let mut report = report_from(&out.report).map_err(|e| self.lib.protocol("step", e))?;
        if !tokens.is_empty() {
            report.tokens =
                Some(serde_json::from_slice(&tokens).map_err(|e| self.lib.protocol("step", e))?);
        }
        // Whole f32s only: a byte count that is not 4 × horizon × dim is malformed (not
        // truncated to the floats it holds).
        let n = out
            .horizon
            .checked_mul(out.dim)
            .and_then(|n| n.checked_mul(4));
        if n != Some(actions.len()) || n != Some(normalized.len()) {
            return Err(self
                .lib
                .protocol(
                    "step",
                    format!(
                        "a {}×{} chunk with {} bytes of actions and {} of normalized values",
                        out.horizon,
                        out.dim,
                        actions.len(),
                        normalized.len()
                    ),
                )
                .into());
        }
        let (actions, normalized) = (f32s(&actions), f32s(&normalized));
        if out.current_pattern_generation != self.pattern.generation() {
            self.refresh_pattern()?;
        }
        Ok(StepOutput {
            actions: ActionChunk {
                horizon: out.horizon,
                dim: out.dim,
                actions,
                normalized,
            },
            report,
        })
    }

    fn reset(&mut self) {
        let (f, h) = (self.lib.vt().reset, self.handle);
        let r = self
            .simple_call("reset", |e| unsafe { f(h, e) })
            .and_then(|()| self.refresh_pattern());
        if let Err(e) = r {
            self.deferred.get_or_insert(e);
        }
    }

    fn summary(&self) -> ModelSummary {
        self.summary.clone()
    }

    fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), EngineError> {
        let bytes = encode_noise(noise).map_err(|e| PluginError::Failed {
            adapter: self.lib.adapter.name.clone(),
            path: self.lib.path.clone(),
            op: "set_initial_noise",
            message: format!("the noise cannot be sent: {e}"),
        })?;
        let (f, h) = (self.lib.vt().set_initial_noise, self.handle);
        // SAFETY: vtable call; `bytes` outlives it.
        Ok(self.simple_call("set_initial_noise", |e| unsafe {
            f(h, BytesRef::new(&bytes), e)
        })?)
    }

    fn inspect(&mut self, obs: &Observation) -> Result<Vec<(String, Tensor)>, EngineError> {
        let mut images = Vec::new();
        let r = observation_ref(obs, &mut images);
        let (f, h) = (self.lib.vt().inspect, self.handle);
        let bytes = self
            .lib
            .bytes_call("inspect", |o, e| unsafe { f(h, &r, o, e) })?;
        Ok(decode_tensors(&bytes).map_err(|e| self.lib.protocol("inspect", e))?)
    }

    fn blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn pattern(&self) -> &PruningPattern {
        &self.pattern
    }

    fn set_recording(&mut self, on: bool) {
        let (f, h) = (self.lib.vt().set_recording, self.handle);
        if let Err(e) = self.simple_call("set_recording", |e| unsafe { f(h, on as u8, e) }) {
            self.deferred.get_or_insert(e);
        }
    }

    fn write_pruning_dump(&self, path: &Path) -> Result<(), EngineError> {
        let text = path.to_str().ok_or_else(|| PluginError::Failed {
            adapter: self.lib.adapter.name.clone(),
            path: self.lib.path.clone(),
            op: "write_pruning_dump",
            message: format!("the path {} is not UTF-8", path.display()),
        })?;
        let (f, h) = (self.lib.vt().write_pruning_dump, self.handle);
        Ok(self.simple_call("write_pruning_dump", |e| unsafe {
            f(h, BytesRef::new(text.as_bytes()), e)
        })?)
    }

    fn calibrate(
        &mut self,
        observations: &mut dyn Iterator<Item = Observation>,
    ) -> Result<(EnergySet, usize), EngineError> {
        let mut it = HostIter {
            iter: observations,
            current: None,
            images: Vec::new(),
            panic: None,
        };
        let ctx = &mut it as *mut HostIter<'_> as *mut c_void;
        let (f, h) = (self.lib.vt().calibrate, self.handle);
        let result = self.lib.bytes_call("calibrate", |o, e| unsafe {
            f(h, next_observation, ctx, o, e)
        });
        if let Some(p) = it.panic.take() {
            resume_unwind(p);
        }
        let wire: EnergiesWire =
            serde_json::from_slice(&result?).map_err(|e| self.lib.protocol("calibrate", e))?;
        Ok(wire
            .into_energies(&self.blocks)
            .map_err(|e| self.lib.protocol("calibrate", e))?)
    }
}
