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
//! ```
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
//!   bit-identical), tensors in a length-prefixed container. The schema is the serde types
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
}
