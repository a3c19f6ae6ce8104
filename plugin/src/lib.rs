//! Adapters as shared libraries: an adapter crate built as a `cdylib` exports one entry
//! point, `ecovla_plugin_entry_v1`; an unmodified `ecovla` loads it with
//! [`PluginLibrary::load`] (`[plugin] path` or `--plugin PATH`) and runs its policies as
//! [`PluginPolicy`], an ordinary [`Policy`](ecovla_core::model::Policy).
//!
//! ```text
//! host (ecovla)                                   plugin (cdylib)
//! PluginLibrary::load ─ dlopen ────────────────►  ecovla_plugin_entry_v1() → &HEADER
//!   check HEADER.abi_version == ECOVLA_PLUGIN_ABI_VERSION        (static data only)
//!   check HEADER.ecovla_version == ECOVLA_VERSION
//!   HEADER.vtable->describe ───────────────────►  AdapterWire as JSON
//! PluginLibrary::create(config) ── TOML text ──►  Config::parse → descriptor.build
//! PluginPolicy::step(obs) ── ObservationRef ───►  Policy::step → StepResultC
//! PluginPolicy::set_initial_noise(noise)
//!   ── tensor container (BytesRef) ────────────►  decode_noise → Policy::set_initial_noise
//! ```
//!
//! Every [`Policy`](ecovla_core::model::Policy) method crosses: `step`, `reset`,
//! `set_initial_noise`, `inspect`, `set_recording`, `write_pruning_dump` and `calibrate`
//! call their vtable entry ([`abi::PluginVTable`]); `summary` and `blocks` (static facts)
//! are read through theirs once at creation and `pattern` whenever the plugin's pattern
//! generation changed.
//!
//! # Why this is sound (Rust has no stable ABI)
//!
//! Two separately compiled Rust programs — possibly with different compilers, flags or
//! allocators — share only what the platform C ABI fixes. So:
//!
//! - **Only `#[repr(C)]` structs of integers, `f64`, raw pointers and `extern "C"` function
//!   pointers cross** ([`abi`]). No `Box<dyn Policy>`, no `Vec`, `String`, `Result`,
//!   `Option`, enum, slice or reference crosses: their layouts (and vtable layouts of trait
//!   objects) are unspecified and may differ between the two builds. Status codes and
//!   flags are plain integers checked against known values (an unknown status is a
//!   protocol error, never transmuted into an enum).
//! - **Borrowed data is a pointer + length** ([`abi::BytesRef`], [`abi::ImageRef`],
//!   [`abi::ObservationRef`]) valid only for the duration of the call; the callee copies
//!   what it keeps.
//! - **Owned data is freed by the side that allocated it.** The plugin hands results out
//!   as [`abi::OwnedBytes`] (pointer, length, capacity of a plugin `Vec<u8>`); the host
//!   copies and gives each back through `free_bytes`. The host never frees plugin memory
//!   and the plugin never frees host memory.
//! - **Structured values travel as bytes with a schema**: the config as TOML text (parsed
//!   by the plugin's `Config::parse`, the same validation as a file), summaries, blocks,
//!   patterns and energies as JSON ([`wire`]; floats as IEEE bit patterns so they arrive
//!   bit-identical), tensors (`inspect`'s, the initial noise) in a length-prefixed
//!   container. The schema is the serde types
//!   of one ecovla version, which is why the ecovla version is compared exactly.
//! - **Policies are opaque handles** (`*mut c_void` to a plugin-side `Box`), used by one
//!   thread at a time (`&mut self`), destroyed exactly once by `Drop`.
//! - **No unwinding crosses the boundary.** Every plugin function runs the adapter inside
//!   `catch_unwind`; a panic becomes [`abi::STATUS_PANIC`] with its message and poisons
//!   that policy. The host's calibration callback also catches the host iterator's panics
//!   and re-raises them on the host side after the plugin returned. (A plugin compiled
//!   with `panic = "abort"` aborts the process on a panic; that cannot be caught.)
//! - **Versions are checked before anything else is called.** The header's first two
//!   fields (`abi_version: u32`, `ecovla_version: *const c_char`) keep their place in every
//!   ABI version; the loader reads them first and only dereferences the vtable when both
//!   match exactly. The only plugin code that runs before the check is the entry function,
//!   which returns the address of a `static` and does nothing else.
//! - **The library stays loaded while anything from it lives**: every [`PluginPolicy`]
//!   holds an `Arc` of the library, and the library is in fact never unloaded (as in
//!   ggml's backend loader): a plugin's kernel worker threads and thread-local destructors
//!   may still run plugin code after its last policy is dropped, and unmapping that code
//!   would be a use-after-free.

pub mod abi;
pub mod export;
pub mod host;
pub mod wire;

pub use abi::{ECOVLA_PLUGIN_ABI_VERSION, ECOVLA_VERSION, ENTRY_SYMBOL};
/// What [`export_plugin!`] takes (re-exported so the macro names one crate).
pub use ecovla_core::registry::AdapterEntry;
pub use host::{PluginError, PluginLibrary, PluginPolicy};

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::wire::*;
    use ecovla_core::config::Config;
    use ecovla_core::eap::{
        BlockDescriptor, BlockKind, EnergySet, FinalWeightStats, GroupStructure, PruningPattern,
    };
    use ecovla_kernels::tensor::Tensor;

    #[test]
    fn a_config_survives_the_toml_round_trip_the_plugin_receives() {
        let text = r#"
[model]
adapter = "x"
path = "/ckpt"
seed = 9
threads = 3
[pruning]
method = "eap"
ratio = 0.30000000000000004
skip_layers = [0, 2]
channel_multiple = 8
[pruning.eap]
sensitivity = 7.25
window = 12
inertia = 0.1
momentum = 0.9
calibration = "/calib.safetensors"
[orchestration]
mode = "sync"
[plugin]
path = "/libx.so"
"#;
        let cfg = Config::parse(text, Path::new("a.toml")).unwrap();
        let sent = toml::to_string(&cfg).unwrap();
        assert_eq!(Config::parse(&sent, Path::new("b.toml")).unwrap(), cfg);
        let minimal = Config::parse("[model]\nadapter = \"x\"\n", Path::new("c.toml")).unwrap();
        let sent = toml::to_string(&minimal).unwrap();
        assert_eq!(Config::parse(&sent, Path::new("d.toml")).unwrap(), minimal);
    }

    fn blocks() -> Vec<BlockDescriptor> {
        let stats = |n: usize| FinalWeightStats {
            l4_squared: (0..n).map(|i| 0.1 + i as f32 / 3.0).collect(),
            mean_abs: (0..n)
                .map(|i| f32::from_bits(0x3f80_0001 + i as u32))
                .collect(),
        };
        vec![
            BlockDescriptor {
                layer: 0,
                kind: BlockKind::Attention,
                structure: GroupStructure::Heads {
                    heads: 2,
                    head_dim: 3,
                },
                weight_stats: stats(6),
            },
            BlockDescriptor {
                layer: 0,
                kind: BlockKind::Mlp,
                structure: GroupStructure::Channels { channels: 5 },
                weight_stats: stats(5),
            },
        ]
    }

    #[test]
    fn blocks_patterns_and_energies_round_trip_bit_exactly() {
        let b = blocks();
        let wire: Vec<BlockWire> = b.iter().map(BlockWire::from).collect();
        let json = serde_json::to_vec(&wire).unwrap();
        let back: Vec<BlockDescriptor> = serde_json::from_slice::<Vec<BlockWire>>(&json)
            .unwrap()
            .into_iter()
            .map(|w| BlockDescriptor::try_from(w).unwrap())
            .collect();
        assert_eq!(back, b);

        let structures: Vec<GroupStructure> = b.iter().map(|b| b.structure).collect();
        let mut p = PruningPattern::dense(&structures);
        p.set_kept(1, &[0, 3, 4]);
        p.set_generation(4);
        let json = serde_json::to_vec(&PatternWire::from(&p)).unwrap();
        let w: PatternWire = serde_json::from_slice(&json).unwrap();
        assert_eq!(w.clone().into_pattern(&b).unwrap(), p);
        let mut bad = w;
        bad.kept[0] = Some(vec![2]);
        assert!(bad.into_pattern(&b).unwrap_err().contains("group index"));

        let mut e = EnergySet::new(&structures);
        e.block_mut(0)[1] = 1.0 / 3.0;
        e.block_mut(1)[4] = f32::MIN_POSITIVE;
        let json = serde_json::to_vec(&EnergiesWire::new(&e, 7)).unwrap();
        let w: EnergiesWire = serde_json::from_slice(&json).unwrap();
        assert_eq!(w.into_energies(&b).unwrap(), (e, 7));
    }

    #[test]
    fn tensors_round_trip_in_order_and_truncation_is_an_error() {
        let t = vec![
            (
                "z.first".to_string(),
                Tensor::from_f32(vec![2, 2], &[1.0, -0.0, 3.5, 1e-30]).unwrap(),
            ),
            (
                "a.second".to_string(),
                Tensor::from_i64(vec![3], &[1, -2, 3]).unwrap(),
            ),
        ];
        let bytes = encode_tensors(&t).unwrap();
        let back = decode_tensors(&bytes).unwrap();
        assert_eq!(back.len(), 2);
        for ((na, a), (nb, b)) in t.iter().zip(&back) {
            assert_eq!(na, nb);
            assert_eq!(
                (a.dtype(), a.shape(), a.bytes().unwrap()),
                (b.dtype(), b.shape(), b.bytes().unwrap())
            );
        }
        assert!(decode_tensors(&bytes[..bytes.len() - 1]).is_err());
        assert!(decode_tensors(&bytes[..4]).is_err());
    }

    fn bits_of(t: &Tensor) -> (ecovla_kernels::tensor::DType, Vec<usize>, Vec<u8>) {
        (t.dtype(), t.shape().to_vec(), t.bytes().unwrap().to_vec())
    }

    /// A container with a hand-written header (what a broken or hostile host could send).
    fn container(header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn the_noise_container_round_trips_and_names_what_is_wrong() {
        use ecovla_kernels::tensor::DType;
        let f32_noise = Tensor::from_f32(
            vec![1, 2, 3],
            &[
                1.0,
                -0.0,
                f32::MIN_POSITIVE,
                1e-30,
                f32::from_bits(0x7fc0_0001),
                -3.5,
            ],
        )
        .unwrap();
        let bf16_noise =
            Tensor::from_bytes(vec![2], DType::BF16, vec![0x80, 0x3f, 0x01, 0xc0]).unwrap();
        for noise in [&f32_noise, &bf16_noise] {
            let bytes = encode_noise(noise).unwrap();
            let named = decode_tensors(&bytes).unwrap();
            assert_eq!(named.len(), 1);
            assert_eq!(named[0].0, NOISE_TENSOR);
            assert_eq!(bits_of(&decode_noise(&bytes).unwrap()), bits_of(noise));
        }

        let bad = |bytes: &[u8], want: &str| {
            let e = decode_noise(bytes).unwrap_err();
            assert!(
                e.starts_with("initial noise container: ") && e.contains(want),
                "{e} (wanted: {want})"
            );
        };
        let good = encode_noise(&f32_noise).unwrap();
        bad(&[], "shorter than its header length");
        bad(
            &good[..good.len() - 1],
            "tensor noise past the end of the data",
        );
        bad(&good[..12], "header past the end");
        bad(&u64::MAX.to_le_bytes(), "header past the end");
        bad(&container("not json", &[]), "tensor header");
        bad(
            &encode_tensors(&[]).unwrap(),
            "exactly one tensor named `noise`, found 0 []",
        );
        let two = [
            ("noise".to_string(), f32_noise.clone()),
            ("extra".to_string(), bf16_noise.clone()),
        ];
        bad(&encode_tensors(&two).unwrap(), "found 2 [`noise`, `extra`]");
        bad(
            &encode_tensors(&[("eps".to_string(), f32_noise.clone())]).unwrap(),
            "found 1 [`eps`]",
        );
        bad(
            &container(
                r#"[{"name":"noise","dtype":"F4","shape":[1],"offset":0,"len":1}]"#,
                &[0],
            ),
            "tensor noise: unknown dtype F4",
        );
        bad(
            &container(
                r#"[{"name":"noise","dtype":"F32","shape":[2,3],"offset":0,"len":4}]"#,
                &[0; 4],
            ),
            "tensor noise: ",
        );
        bad(
            &container(
                r#"[{"name":"noise","dtype":"F32","shape":[18446744073709551615,2],"offset":0,"len":0}]"#,
                &[],
            ),
            "tensor noise: ",
        );
    }

    /// The guest shim and the host side of `set_initial_noise` together, in process: a
    /// miniature sampling policy exported with `export_plugin!` into this test binary and
    /// driven through its vtable exactly as a loaded library's (no sampling expert is built
    /// as a plugin cdylib; the example and OpenVLA-OFT plugins are deterministic, and their
    /// refusal is checked in tests/tests/plugins.rs).
    mod in_process {
        use std::path::Path;

        use crate::abi::*;
        use crate::wire::{encode_noise, encode_tensors};
        use crate::{PluginError, PluginLibrary};
        use ecovla_core::config::Config;
        use ecovla_core::eap::{BlockDescriptor, EnergySet, PruningPattern};
        use ecovla_core::engine::EngineError;
        use ecovla_core::model::{ActionChunk, ModelError, ModelSummary, Policy, StepOutput};
        use ecovla_core::observation::Observation;
        use ecovla_core::registry::{AdapterDescriptor, AdapterOrigin};
        use ecovla_core::report::{PassMode, StepReport, TokenReport};
        use ecovla_kernels::tensor::{DType, Tensor};
        use ecovla_kernels::Device;

        const HORIZON: usize = 2;
        const DIM: usize = 3;

        /// Takes a float `[HORIZON, DIM]` noise for its next prediction (what π0.5's flow
        /// expert takes, adapters/pi05/src/model.rs) and hands back exactly what it got:
        /// `step` as the actions, `inspect` as `expert.noise`.
        struct Sampler {
            noise: Option<Tensor>,
            blocks: Vec<BlockDescriptor>,
            pattern: PruningPattern,
        }

        impl Sampler {
            fn new() -> Self {
                Self {
                    noise: None,
                    blocks: Vec::new(),
                    pattern: PruningPattern::dense(&[]),
                }
            }
        }

        #[allow(clippy::result_large_err)] // EngineError is the registry's signature
        fn build(_: &Config, _: Device) -> Result<Box<dyn Policy>, EngineError> {
            Ok(Box::new(Sampler::new()))
        }

        fn descriptor() -> AdapterDescriptor {
            AdapterDescriptor {
                name: "sampler".into(),
                description: "a test sampling policy".into(),
                origin: AdapterOrigin::Static,
                build: Some(build),
            }
        }

        crate::export_plugin!(descriptor);

        impl Policy for Sampler {
            fn step(&mut self, _: &Observation) -> Result<StepOutput, EngineError> {
                // A token report on the steps that sample from a given noise, none after.
                let tokens = self.noise.is_some().then(|| TokenReport {
                    method: "fastv".into(),
                    layer: 1,
                    visual: 4,
                    kept: 2,
                    kept_per_camera: vec![2],
                    cameras: vec![[1, 5]],
                    kept_positions: vec![1, 3],
                });
                let noise = self
                    .noise
                    .take()
                    .map_or(Ok(vec![0.0; HORIZON * DIM]), |t| t.to_f32_vec())?;
                Ok(StepOutput {
                    actions: ActionChunk {
                        horizon: HORIZON,
                        dim: DIM,
                        actions: noise.clone(),
                        normalized: noise,
                    },
                    report: StepReport {
                        step: 0,
                        similarity: None,
                        threshold: None,
                        triggered: false,
                        mode: PassMode::Dense,
                        latency_ms: Default::default(),
                        flops: 0,
                        flops_detail: Default::default(),
                        kept_fraction: 1.0,
                        pattern_generation: 0,
                        tokens,
                    },
                })
            }

            fn reset(&mut self) {
                self.noise = None;
            }

            fn summary(&self) -> ModelSummary {
                ModelSummary {
                    adapter: "sampler".into(),
                    description: String::new(),
                    dims: vec![("horizon".into(), HORIZON), ("dim".into(), DIM)],
                    prunable_blocks: 0,
                    prunable_groups: 0,
                }
            }

            fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), EngineError> {
                if noise.shape() != [HORIZON, DIM] || !noise.dtype().is_float() {
                    return Err(ModelError::Input {
                        what: "initial noise".into(),
                        expected: format!("a float tensor of shape [{HORIZON}, {DIM}]"),
                        found: format!("{} {:?}", noise.dtype().name(), noise.shape()),
                    }
                    .into());
                }
                self.noise = Some(noise.clone());
                Ok(())
            }

            fn inspect(&mut self, _: &Observation) -> Result<Vec<(String, Tensor)>, EngineError> {
                Ok(self
                    .noise
                    .take()
                    .map(|t| ("expert.noise".to_string(), t))
                    .into_iter()
                    .collect())
            }

            fn blocks(&self) -> &[BlockDescriptor] {
                &self.blocks
            }

            fn pattern(&self) -> &PruningPattern {
                &self.pattern
            }

            fn set_recording(&mut self, _: bool) {}

            fn write_pruning_dump(&self, _: &Path) -> Result<(), EngineError> {
                Ok(())
            }

            fn calibrate(
                &mut self,
                observations: &mut dyn Iterator<Item = Observation>,
            ) -> Result<(EnergySet, usize), EngineError> {
                Ok((EnergySet::new(&[]), observations.count()))
            }
        }

        fn config() -> Config {
            Config::parse("[model]\nadapter = \"sampler\"\n", Path::new("t.toml")).unwrap()
        }

        fn obs() -> Observation {
            Observation {
                images: Vec::new(),
                state: Vec::new(),
                prompt: String::new(),
            }
        }

        fn noise() -> Tensor {
            Tensor::from_f32(
                vec![HORIZON, DIM],
                &[
                    0.5,
                    -0.0,
                    f32::MIN_POSITIVE,
                    1e-30,
                    f32::from_bits(0x7fc0_0001),
                    -2.25,
                ],
            )
            .unwrap()
        }

        fn bits(v: &[f32]) -> Vec<u32> {
            v.iter().map(|x| x.to_bits()).collect()
        }

        #[test]
        fn initial_noise_reaches_a_sampling_policy_bit_exactly() {
            let lib = PluginLibrary::in_process(ecovla_plugin_entry_v1).unwrap();
            assert_eq!(lib.adapter_name(), "sampler");
            let mut plug = lib.create(&config()).unwrap();
            let n = noise();

            // inspect hands back the tensor the policy received: dtype, shape, bytes.
            plug.set_initial_noise(&n).unwrap();
            let got = plug.inspect(&obs()).unwrap();
            assert_eq!(got.len(), 1);
            assert_eq!(got[0].0, "expert.noise");
            assert_eq!(
                (
                    got[0].1.dtype(),
                    got[0].1.shape(),
                    got[0].1.bytes().unwrap()
                ),
                (n.dtype(), n.shape(), n.bytes().unwrap())
            );
            let bf16 =
                Tensor::from_bytes(vec![HORIZON, DIM], DType::BF16, (0..12).collect()).unwrap();
            plug.set_initial_noise(&bf16).unwrap();
            let got = plug.inspect(&obs()).unwrap();
            assert_eq!(
                (
                    got[0].1.dtype(),
                    got[0].1.shape(),
                    got[0].1.bytes().unwrap()
                ),
                (DType::BF16, &[HORIZON, DIM][..], bf16.bytes().unwrap())
            );

            // And the next step samples from it, as the static policy does.
            plug.set_initial_noise(&n).unwrap();
            let mut stat = Sampler::new();
            stat.set_initial_noise(&n).unwrap();
            let (a, b) = (stat.step(&obs()).unwrap(), plug.step(&obs()).unwrap());
            assert_eq!(bits(&a.actions.actions), bits(&b.actions.actions));
            assert_eq!(bits(&b.actions.actions), bits(&n.to_f32_vec().unwrap()));
            // The whole report crosses, its token report included.
            assert!(b.report.tokens.is_some());
            assert_eq!(a.report, b.report);
            // Consumed: the step after draws its own (here: zeros), and reports no tokens.
            let after = plug.step(&obs()).unwrap();
            assert_eq!(after.actions.actions, vec![0.0; 6]);
            assert_eq!(after.report.tokens, None);
        }

        #[test]
        fn a_noise_the_policy_refuses_is_its_error_message_and_the_policy_lives_on() {
            let lib = PluginLibrary::in_process(ecovla_plugin_entry_v1).unwrap();
            let mut plug = lib.create(&config()).unwrap();
            let wrong = Tensor::from_f32(vec![DIM, HORIZON], &[0.0; 6]).unwrap();
            let want = Sampler::new()
                .set_initial_noise(&wrong)
                .unwrap_err()
                .to_string();
            let e = plug.set_initial_noise(&wrong).unwrap_err();
            let EngineError::Plugin(inner) = &e else {
                panic!("{e:?}")
            };
            match inner.downcast_ref::<PluginError>() {
                Some(PluginError::Failed { op, message, .. }) => {
                    assert_eq!(
                        (*op, message.as_str()),
                        ("set_initial_noise", want.as_str())
                    );
                }
                other => panic!("{other:?}"),
            }
            assert_eq!(
                e.to_string(),
                format!("plugin `sampler` (<in-process>): set_initial_noise failed: {want}")
            );
            let ints = Tensor::from_i64(vec![HORIZON, DIM], &[0; 6]).unwrap();
            assert!(plug
                .set_initial_noise(&ints)
                .unwrap_err()
                .to_string()
                .contains("I64"));
            // Not poisoned: an error is not a panic.
            plug.set_initial_noise(&noise()).unwrap();
            assert_eq!(plug.inspect(&obs()).unwrap().len(), 1);
        }

        /// Takes the plugin's bytes and gives them back through its `free_bytes`.
        fn take(vt: &PluginVTable, b: OwnedBytes) -> String {
            if b.ptr.is_null() {
                return String::new();
            }
            // SAFETY: the plugin handed over `len` initialized bytes at `ptr`.
            let s = String::from_utf8_lossy(unsafe { std::slice::from_raw_parts(b.ptr, b.len) })
                .into_owned();
            unsafe { (vt.free_bytes)(b) };
            s
        }

        /// Malformed containers straight into the guest shim (the host never sends them):
        /// each is `STATUS_ERROR` with a message naming what is wrong — never a panic, and
        /// the policy stays usable.
        #[test]
        fn a_malformed_noise_container_is_an_error_from_the_guest_shim_not_a_panic() {
            // SAFETY: this test binary's own entry point: a static header of this ABI.
            let vt = unsafe { &*(*ecovla_plugin_entry_v1()).vtable };
            let toml = toml::to_string(&config()).unwrap();
            let mut handle: PolicyHandle = std::ptr::null_mut();
            let mut err = OwnedBytes::EMPTY;
            let status =
                unsafe { (vt.create)(BytesRef::new(toml.as_bytes()), &mut handle, &mut err) };
            assert_eq!(status, STATUS_OK, "{}", take(vt, err));

            let call = |noise: BytesRef| {
                let mut err = OwnedBytes::EMPTY;
                // SAFETY: a live handle; `noise` borrows bytes alive for the call.
                let status = unsafe { (vt.set_initial_noise)(handle, noise, &mut err) };
                (status, take(vt, err))
            };
            let good = encode_noise(&noise()).unwrap();
            let two = encode_tensors(&[
                ("noise".to_string(), noise()),
                ("noise".to_string(), noise()),
            ])
            .unwrap();
            let null = BytesRef {
                ptr: std::ptr::null(),
                len: 4,
            };
            let cases: [(BytesRef, &str); 6] = [
                (BytesRef::new(&[]), "shorter than its header length"),
                (
                    BytesRef::new(&good[..good.len() - 3]),
                    "tensor noise past the end",
                ),
                (BytesRef::new(&good[..9]), "header past the end"),
                (BytesRef::new(&two), "found 2 [`noise`, `noise`]"),
                (BytesRef::new(&[0xff; 16]), "header past the end"),
                (null, "null pointer"),
            ];
            for (bytes, want) in cases {
                let (status, msg) = call(bytes);
                assert_eq!(status, STATUS_ERROR, "{msg}");
                assert!(
                    msg.starts_with("initial noise container: ") && msg.contains(want),
                    "{msg} (wanted: {want})"
                );
            }
            // The policy was not poisoned.
            assert_eq!(call(BytesRef::new(&good)), (STATUS_OK, String::new()));
            // SAFETY: our handle, destroyed once.
            unsafe { (vt.destroy)(handle) };
        }
    }
}
