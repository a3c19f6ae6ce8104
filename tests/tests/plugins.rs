//! Adapters loaded from shared libraries: every load/call failure is a clear error (never a
//! crash), and a policy runs identically through the static path and the plugin path —
//! every `Policy` method (ecovla-core/src/model/mod.rs) has a test here comparing the
//! example adapter built statically with the same config through its plugin; the seed
//! adapters' plugins (adapters/openvla-oft-plugin, adapters/pi05-plugin) are compared the
//! same way, π0.5's with a fixed initial noise as `ecovla forward --noise` sends it.
//!
//! The plugins are built by `ecovla_tests::plugin_dir()` (a nested `cargo build --lib`).

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;
use ecovla_core::config::Config;
use ecovla_core::eap::{BlockDescriptor, EnergySet};
use ecovla_core::engine::EngineError;
use ecovla_core::model::{ActionChunk, Policy};
use ecovla_core::registry::{AdapterOrigin, AdapterRegistry, RegistryError};
use ecovla_core::report::{PassMode, StepReport};
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_example_vit_llama_mlp as example;
use ecovla_kernels::{Device, Tensor};
use ecovla_plugin::export::error_chain;
use ecovla_plugin::{
    PluginError, PluginLibrary, PluginPolicy, ECOVLA_PLUGIN_ABI_VERSION, ECOVLA_VERSION,
};
use ecovla_tests::{library_path, plugin_dir};

fn lib(package: &str) -> PathBuf {
    library_path(plugin_dir(Path::new(env!("CARGO_TARGET_TMPDIR"))), package)
}

fn example_lib() -> PathBuf {
    lib("ecovla-example-vit-llama-mlp")
}

fn load_err(path: &Path) -> PluginError {
    PluginLibrary::load(path).expect_err("the load must fail")
}

fn config(extra_model: &str, method: &str, mode: &str) -> Config {
    let text = format!(
        "[model]\nadapter = \"vit-llama-mlp\"\nseed = 7\nthreads = 2\n{extra_model}\n\
         [pruning]\nmethod = \"{method}\"\nratio = 0.25\n\
         [pruning.eap]\nsensitivity = 20\nwindow = 8\n\
         [orchestration]\nmode = \"{mode}\"\n"
    );
    Config::parse(&text, Path::new("test.toml")).unwrap()
}

fn episode(steps_scale: usize) -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(3);
    c.width = 64;
    c.height = 64;
    for p in &mut c.phases {
        p.steps = (p.steps / steps_scale).max(2);
    }
    SyntheticEpisode::new(c)
}

fn untimed(r: &StepReport) -> StepReport {
    let mut r = r.clone();
    r.latency_ms = Default::default();
    r
}

fn run(p: &mut dyn Policy, e: &SyntheticEpisode) -> Vec<(ActionChunk, StepReport)> {
    run_range(p, e, 0..e.len())
}

fn run_range(
    p: &mut dyn Policy,
    e: &SyntheticEpisode,
    steps: std::ops::Range<usize>,
) -> Vec<(ActionChunk, StepReport)> {
    steps
        .map(|t| {
            let out = p.step(&e.frame(t)).unwrap();
            (out.actions, untimed(&out.report))
        })
        .collect()
}

/// The example adapter built statically and through its plugin, from one config.
fn example_pair(cfg: &Config) -> (Box<dyn Policy>, PluginPolicy) {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let stat = example::build_policy(cfg, Device::cpu(Some(2))).unwrap();
    let plug = plugin.create(cfg).unwrap();
    (stat, plug)
}

/// The method/mode pairs the static ≡ plugin comparisons run.
const METHODS: [(&str, &str); 4] = [
    ("eap", "interleaved"),
    ("eap", "sync"),
    ("wanda", "sync"),
    ("none", "sync"),
];

/// Two lists of named tensors are identical: names in order, dtype, shape, bytes.
fn assert_same_tensors(a: &[(String, Tensor)], b: &[(String, Tensor)], what: &str) {
    let names = |t: &[(String, Tensor)]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "{what}: tensor names");
    for ((n, x), (_, y)) in a.iter().zip(b) {
        assert_eq!(
            (x.dtype(), x.shape(), x.bytes().unwrap()),
            (y.dtype(), y.shape(), y.bytes().unwrap()),
            "{what}: tensor {n}"
        );
    }
}

/// Two safetensors files hold the same tensors (tensor by tensor: name, dtype, shape,
/// bytes) and the same metadata; returns the tensor names.
fn assert_same_safetensors(a: &Path, b: &Path, what: &str) -> Vec<String> {
    let all = |p: &Path| {
        let d = Checkpoint::open(p).unwrap();
        d.names()
            .map(|n| (n.to_string(), d.get(n).unwrap().clone()))
            .collect::<Vec<_>>()
    };
    let (ta, tb) = (all(a), all(b));
    assert_same_tensors(&ta, &tb, what);
    let metadata = |p: &Path| {
        let bytes = std::fs::read(p).unwrap();
        let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        m.metadata().clone()
    };
    assert_eq!(metadata(a), metadata(b), "{what}: metadata");
    ta.into_iter().map(|(n, _)| n).collect()
}

/// The op and message of a plugin policy's `PluginError::Failed`.
fn plugin_failure(e: &EngineError) -> (&'static str, String) {
    match e {
        EngineError::Plugin(inner) => match inner.downcast_ref::<PluginError>() {
            Some(PluginError::Failed { op, message, .. }) => (op, message.clone()),
            other => panic!("not a plugin failure: {other:?}"),
        },
        other => panic!("not a plugin error: {other:?}"),
    }
}

/// `text` with the random part of each temporary file name (`.tmpAbC123`, as the
/// safetensors writer and `tempfile` make them) replaced by `*`.
fn without_temp_names(text: &str) -> String {
    let mut out = String::new();
    let mut rest = text;
    while let Some(i) = rest.find(".tmp") {
        out.push_str(&rest[..i + 4]);
        rest = rest[i + 4..].trim_start_matches(|c: char| c.is_ascii_alphanumeric());
        out.push('*');
    }
    out.push_str(rest);
    out
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn energy_bits(e: &EnergySet) -> Vec<Vec<u32>> {
    (0..e.blocks()).map(|b| bits(e.block(b))).collect()
}

/// Each block's layout and its weight statistics as bits.
fn block_bits(blocks: &[BlockDescriptor]) -> Vec<(String, Vec<u32>, Vec<u32>)> {
    blocks
        .iter()
        .map(|b| {
            (
                format!("{} {:?} {:?}", b.layer, b.kind, b.structure),
                bits(&b.weight_stats.l4_squared),
                bits(&b.weight_stats.mean_abs),
            )
        })
        .collect()
}

#[test]
fn a_missing_file_is_named() {
    let path = Path::new("/definitely/not/here/libnothing.so");
    let err = load_err(path);
    assert!(matches!(err, PluginError::NotFound { .. }), "{err:?}");
    assert_eq!(
        err.to_string(),
        "plugin /definitely/not/here/libnothing.so: no such file"
    );
}

#[test]
fn a_text_file_is_not_a_shared_library() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("libfake.so");
    std::fs::write(&path, "this is not an ELF file\n").unwrap();
    let err = load_err(&path);
    assert!(matches!(err, PluginError::NotALibrary { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.starts_with(&format!(
            "plugin {}: not a loadable shared library: ",
            path.display()
        )),
        "{msg}"
    );
    let err = load_err(dir.path());
    assert!(err.to_string().ends_with("is a directory"), "{err}");
}

#[test]
fn a_library_without_the_entry_point_is_refused() {
    let path = lib("ecovla-test-plugin-no-entry");
    let err = load_err(&path);
    assert!(matches!(err, PluginError::EntryMissing { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains("entry point `ecovla_plugin_entry_v1` not found")
            && msg.contains("ecovla_plugin::export_plugin!"),
        "{msg}"
    );
}

#[test]
fn an_abi_version_mismatch_names_both_versions() {
    // The plugin's vtable pointer is null: reaching it would crash, so this also shows the
    // version is checked before anything else is touched.
    let path = lib("ecovla-test-plugin-bad-abi");
    let err = load_err(&path);
    match &err {
        PluginError::AbiMismatch { plugin, host, .. } => {
            assert_eq!(
                (*plugin, *host),
                (ECOVLA_PLUGIN_ABI_VERSION + 1, ECOVLA_PLUGIN_ABI_VERSION)
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        err.to_string(),
        format!(
            "plugin {}: plugin ABI version {} does not match this host's plugin ABI version {}; rebuild the plugin against ecovla {}",
            path.display(),
            ECOVLA_PLUGIN_ABI_VERSION + 1,
            ECOVLA_PLUGIN_ABI_VERSION,
            ECOVLA_VERSION
        )
    );
}

#[test]
fn an_ecovla_version_mismatch_names_both_versions() {
    let path = lib("ecovla-test-plugin-bad-version");
    let err = load_err(&path);
    assert!(
        matches!(err, PluginError::VersionMismatch { .. }),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        format!(
            "plugin {}: built against ecovla 0.0.0-other, but this host is ecovla {ECOVLA_VERSION}; rebuild the plugin against ecovla {ECOVLA_VERSION}",
            path.display()
        )
    );
}

#[test]
fn the_example_plugin_describes_itself_for_the_registry() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    assert_eq!(plugin.adapter_name(), example::ADAPTER_NAME);
    let entry = plugin.entry();
    assert_eq!(
        entry.descriptor.origin,
        AdapterOrigin::Plugin {
            path: example_lib()
        }
    );
    assert!(entry.descriptor.build.is_none());
    assert_eq!(
        entry.info,
        example::entry().info,
        "config defaults and loads cross intact"
    );
    // The same name from a static registration and a plugin is refused.
    let mut r = AdapterRegistry::new();
    r.register(example::entry()).unwrap();
    let err = r.register(entry).unwrap_err();
    assert!(matches!(err, RegistryError::Duplicate { .. }));
    assert!(err.to_string().contains("static and plugin"), "{err}");
}

#[test]
fn a_creation_error_in_the_plugin_is_an_error_naming_the_bad_path() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("no-such-checkpoint");
    let cfg = config(&format!("path = \"{}\"", bad.display()), "none", "sync");
    let err = match plugin.create(&cfg) {
        Err(e) => e,
        Ok(_) => panic!("a missing checkpoint must fail"),
    };
    assert!(
        matches!(err, PluginError::Failed { op: "create", .. }),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(
        msg.starts_with(&format!(
            "plugin `vit-llama-mlp` ({}): create failed: ",
            example_lib().display()
        )) && msg.contains(&bad.display().to_string()),
        "{msg}"
    );
}

#[test]
fn a_panic_in_a_step_is_an_error_and_poisons_only_that_policy() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let mut policy = plugin.create(&config("", "eap", "interleaved")).unwrap();
    let e = episode(4);
    policy.step(&e.frame(0)).unwrap();
    let mut obs = e.frame(1);
    obs.prompt = example::PANIC_PROMPT.into();
    let err = policy.step(&obs).unwrap_err().to_string();
    assert!(
        err.starts_with("plugin `vit-llama-mlp` (")
            && err.contains("panicked in step: deliberate panic: the prompt is PANIC_PROMPT")
            && err.contains("can no longer be used"),
        "{err}"
    );
    let err = policy.step(&e.frame(2)).unwrap_err().to_string();
    assert!(
        err.contains("step refused: the policy panicked earlier"),
        "{err}"
    );
    drop(policy);
    // The library and its other policies are unaffected.
    let mut fresh = plugin.create(&config("", "eap", "interleaved")).unwrap();
    fresh.step(&e.frame(0)).unwrap();
}

/// `Policy::step`: every action (bit for bit) and report (minus wall times) of an episode is
/// the same through the plugin, for every method and orchestration mode.
#[test]
fn static_and_plugin_paths_give_identical_actions_and_reports() {
    let e = episode(2);
    for (method, mode) in METHODS {
        let (mut stat, mut plug) = example_pair(&config("", method, mode));
        let a = run(stat.as_mut(), &e);
        let b = run(&mut plug, &e);
        assert_eq!(a.len(), b.len());
        for (t, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.0, y.0, "{method}/{mode}: actions differ at step {t}");
            assert_eq!(
                (bits(&x.0.actions), bits(&x.0.normalized)),
                (bits(&y.0.actions), bits(&y.0.normalized)),
                "{method}/{mode}: action bits differ at step {t}"
            );
            assert_eq!(x.1, y.1, "{method}/{mode}: reports differ at step {t}");
        }
        if method == "eap" {
            assert!(a.iter().filter(|s| s.1.triggered).count() >= 2, "re-prunes");
            assert!(a.iter().any(|s| s.1.mode == PassMode::Sparse));
        }
    }
}

/// `Policy::reset`, after a whole episode and halfway through one (a pruned pattern in
/// place): right after it the plugin policy's pattern is the static one's (dense again, or
/// Wanda's one-shot pattern, which survives a reset), and the episode replays identically
/// on both sides — for EAP and `none` exactly as it ran the first time.
#[test]
fn reset_crosses_and_both_sides_replay_the_episode_identically() {
    let e = episode(4);
    let half = e.len() / 2;
    for (method, mode) in METHODS {
        let (mut stat, mut plug) = example_pair(&config("", method, mode));
        let first = run(stat.as_mut(), &e);
        assert_eq!(first, run(&mut plug, &e), "{method}/{mode}: first run");
        for round in 0..2 {
            if method == "eap" {
                assert!(plug.pattern().generation() > 0, "{method}/{mode}: pruned");
            }
            stat.reset();
            plug.reset();
            assert_eq!(
                stat.pattern(),
                plug.pattern(),
                "{method}/{mode}: after reset"
            );
            if method != "wanda" {
                assert_eq!(plug.pattern().generation(), 0);
                assert!(!plug.pattern().is_sparse());
            }
            let steps = if round == 0 { 0..half } else { 0..e.len() };
            let a = run_range(stat.as_mut(), &e, steps.clone());
            let b = run_range(&mut plug, &e, steps.clone());
            assert_eq!(a, b, "{method}/{mode}: replay {round} after reset");
            if method != "wanda" {
                assert_eq!(
                    a, first[steps],
                    "{method}/{mode}: reset replays the episode"
                );
            }
        }
    }
}

/// `Policy::summary`: the plugin's summary is the static one's, for configs that change it.
#[test]
fn summary_crosses_intact() {
    for extra in ["", "[pruning]\nmethod = \"eap\"\nskip_layers = [0]\n"] {
        let text = format!("[model]\nadapter = \"vit-llama-mlp\"\nseed = 3\nthreads = 2\n{extra}");
        let cfg = Config::parse(&text, Path::new("s.toml")).unwrap();
        let (stat, plug) = example_pair(&cfg);
        let s = stat.summary();
        assert_eq!(s, plug.summary(), "{extra}");
        assert_eq!(s.adapter, example::ADAPTER_NAME);
        assert!(!s.dims.is_empty() && s.prunable_blocks > 0 && s.prunable_groups > 0);
    }
}

/// `Policy::blocks`: the same blocks in the same order, weight statistics bit for bit.
#[test]
fn blocks_cross_bit_exactly() {
    for method in ["eap", "none"] {
        let (stat, plug) = example_pair(&config("", method, "sync"));
        assert!(!stat.blocks().is_empty());
        assert_eq!(stat.blocks(), plug.blocks(), "{method}");
        assert_eq!(
            block_bits(stat.blocks()),
            block_bits(plug.blocks()),
            "{method}"
        );
    }
}

/// `Policy::pattern`: at creation and after every step (the host re-reads it when the
/// plugin's pattern generation moves), the plugin policy's pattern is the static one's.
#[test]
fn the_pattern_is_the_static_one_after_every_step() {
    let e = episode(2);
    for (method, mode) in METHODS {
        let (mut stat, mut plug) = example_pair(&config("", method, mode));
        assert_eq!(
            stat.pattern(),
            plug.pattern(),
            "{method}/{mode}: at creation"
        );
        let mut generations = std::collections::BTreeSet::new();
        for t in 0..e.len() {
            stat.step(&e.frame(t)).unwrap();
            plug.step(&e.frame(t)).unwrap();
            assert_eq!(stat.pattern(), plug.pattern(), "{method}/{mode}: step {t}");
            assert_eq!(
                stat.pattern().generation(),
                plug.pattern().generation(),
                "{method}/{mode}: step {t}"
            );
            generations.insert(plug.pattern().generation());
        }
        if method == "eap" {
            assert!(generations.len() >= 2, "{method}/{mode}: {generations:?}");
        }
        if method != "none" {
            assert!(plug.pattern().is_sparse(), "{method}/{mode}");
        }
    }
}

/// `Policy::set_recording` and `Policy::write_pruning_dump`: recording switched on and
/// off mid-episode records the same updates on both sides (the dumps agree tensor by
/// tensor, metadata included), never switched on records none, and a dump that cannot be
/// written is the static policy's error, arriving as the plugin's message.
#[test]
fn recording_and_the_pruning_dump_cross_tensor_by_tensor() {
    let e = episode(2);
    let dir = tempfile::tempdir().unwrap();
    let (on, off) = (e.len() / 4, 3 * e.len() / 4);
    for mode in ["interleaved", "sync"] {
        let cfg = config("", "eap", mode);
        for recorded in [false, true] {
            let (mut stat, mut plug) = example_pair(&cfg);
            for t in 0..e.len() {
                if recorded && (t == on || t == off) {
                    stat.set_recording(t == on);
                    plug.set_recording(t == on);
                }
                stat.step(&e.frame(t)).unwrap();
                plug.step(&e.frame(t)).unwrap();
            }
            let (pa, pb) = (
                dir.path().join(format!("{mode}-{recorded}-a.safetensors")),
                dir.path().join(format!("{mode}-{recorded}-b.safetensors")),
            );
            stat.write_pruning_dump(&pa).unwrap();
            plug.write_pruning_dump(&pb).unwrap();
            let what = format!("{mode}, recording {recorded}");
            let names = assert_same_safetensors(&pa, &pb, &what);
            assert!(names.iter().any(|n| n.ends_with(".weight_norm")), "{what}");
            let updates = names.iter().filter(|n| n.starts_with("step")).count();
            assert_eq!(updates > 0, recorded, "{what}: {names:?}");
        }
        let (stat, plug) = example_pair(&cfg);
        let nowhere = dir.path().join("no/such/dir/dump.safetensors");
        let want = error_chain(&stat.write_pruning_dump(&nowhere).unwrap_err());
        let got = plug.write_pruning_dump(&nowhere).unwrap_err();
        let (op, message) = plugin_failure(&got);
        assert_eq!(
            (op, without_temp_names(&message)),
            ("write_pruning_dump", without_temp_names(&want))
        );
        assert!(
            message.starts_with(&format!("{}: ", nowhere.display())),
            "{message}"
        );
    }
}

/// `Policy::inspect`: the same named tensors bit for bit, also on an EAP policy
/// mid-episode, after which the episode goes on identically on both sides.
#[test]
fn inspect_crosses_bit_exactly_and_leaves_the_episode_alone() {
    let e = episode(4);
    let half = e.len() / 2;
    for (method, mode) in [("none", "sync"), ("eap", "interleaved")] {
        let (mut stat, mut plug) = example_pair(&config("", method, mode));
        assert_eq!(
            run_range(stat.as_mut(), &e, 0..half),
            run_range(&mut plug, &e, 0..half)
        );
        let ta = stat.inspect(&e.frame(half)).unwrap();
        let tb = plug.inspect(&e.frame(half)).unwrap();
        assert_same_tensors(&ta, &tb, &format!("{method}/{mode}: inspect"));
        assert!(ta.iter().any(|(n, _)| n == "actions"));
        assert!(ta.iter().any(|(n, _)| n == "actions.normalized"));
        assert_eq!(stat.pattern(), plug.pattern());
        assert_eq!(
            run_range(stat.as_mut(), &e, half..e.len()),
            run_range(&mut plug, &e, half..e.len()),
            "{method}/{mode}: after inspect"
        );
    }
}

/// `Policy::calibrate`: `E^(0)` bit for bit and the frame count, over five frames and over
/// none; the episode afterwards is the same on both sides.
#[test]
fn calibration_energies_cross_bit_for_bit() {
    let e = episode(4);
    let frames = |n| (0..n).map(|t| e.frame(t)).collect::<Vec<_>>();
    for (method, mode) in [("none", "sync"), ("eap", "interleaved")] {
        let (mut stat, mut plug) = example_pair(&config("", method, mode));
        for n in [5, 0] {
            let (ea, na) = stat.calibrate(&mut frames(n).into_iter()).unwrap();
            let (eb, nb) = plug.calibrate(&mut frames(n).into_iter()).unwrap();
            let what = format!("{method}/{mode}: {n} frames");
            assert_eq!((na, nb), (n, n), "{what}");
            assert_eq!(energy_bits(&ea), energy_bits(&eb), "{what}");
            assert_eq!(ea.blocks(), stat.blocks().len(), "{what}");
            let nonzero = energy_bits(&ea).iter().flatten().any(|&b| b != 0);
            assert_eq!(nonzero, n > 0, "{what}");
        }
        assert_eq!(
            run(stat.as_mut(), &e),
            run(&mut plug, &e),
            "{method}/{mode}"
        );
    }
}

/// `Policy::set_initial_noise`: the example's MLP head is deterministic, so the static
/// policy refuses an initial noise; through the plugin the call reaches that same refusal
/// (not the trait's default answer on the host side) and it arrives as the plugin's
/// `set_initial_noise` failure carrying the static error's message; the refusal changes
/// nothing on either side. (A sampling policy accepting a noise through the vtable is
/// tested in process in plugin/src/lib.rs; no sampling expert is built as a plugin here.)
#[test]
fn set_initial_noise_reaches_the_plugins_policy_and_its_refusal_crosses() {
    let e = episode(4);
    let (mut stat, mut plug) = example_pair(&config("", "eap", "interleaved"));
    let first = run_range(stat.as_mut(), &e, 0..1);
    assert_eq!(first, run_range(&mut plug, &e, 0..1));
    let chunk = &first[0].0;
    let n = chunk.horizon * chunk.dim;
    for noise in [
        Tensor::from_f32(vec![chunk.horizon, chunk.dim], &vec![0.25; n]).unwrap(),
        Tensor::from_i64(vec![n], &vec![1; n]).unwrap(),
    ] {
        let want = stat.set_initial_noise(&noise).unwrap_err();
        assert_eq!(
            want.to_string(),
            "unsupported initial noise: this action expert is deterministic and draws no noise"
        );
        let got = plug.set_initial_noise(&noise).unwrap_err();
        assert_eq!(
            plugin_failure(&got),
            ("set_initial_noise", error_chain(&want))
        );
        assert_eq!(
            got.to_string(),
            format!(
                "plugin `vit-llama-mlp` ({}): set_initial_noise failed: {want}",
                example_lib().display()
            )
        );
    }
    assert_eq!(
        run_range(stat.as_mut(), &e, 1..e.len()),
        run_range(&mut plug, &e, 1..e.len())
    );
}

#[test]
fn a_panicking_host_iterator_is_re_raised_on_the_host_side() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let mut plug = plugin.create(&config("", "none", "sync")).unwrap();
    let e = episode(4);
    let mut n = 0;
    let mut it = std::iter::from_fn(|| {
        n += 1;
        if n == 3 {
            panic!("host iterator gave up");
        }
        Some(e.frame(n))
    });
    let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let _ = plug.calibrate(&mut it);
    }))
    .unwrap_err();
    assert_eq!(
        caught.downcast_ref::<&str>(),
        Some(&"host iterator gave up")
    );
    // The plugin's policy was not poisoned by the host's panic.
    plug.step(&e.frame(0)).unwrap();
}

#[test]
fn policies_keep_their_library_loaded() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let mut policy = plugin.create(&config("", "eap", "interleaved")).unwrap();
    drop(plugin);
    let e = episode(4);
    for t in 0..4 {
        policy.step(&e.frame(t)).unwrap();
    }
    assert_eq!(policy.library().adapter_name(), "vit-llama-mlp");
}

/// A seed adapter built as a shared library (adapters/openvla-oft-plugin) runs the same
/// config as the statically linked crate: identical reports (minus wall times) and actions.
#[test]
fn openvla_oft_static_and_plugin_paths_are_identical() {
    let path = lib("ecovla-openvla-oft-plugin");
    let plugin = PluginLibrary::load(&path).unwrap();
    assert_eq!(plugin.adapter_name(), ecovla_openvla_oft::ADAPTER_NAME);
    let text = "[model]\nadapter = \"openvla-oft\"\nseed = 1\nthreads = 2\n\
                [pruning]\nmethod = \"eap\"\nratio = 0.25\n\
                [pruning.eap]\nsensitivity = 20\nwindow = 8\n";
    let cfg = Config::parse(text, Path::new("oft.toml")).unwrap();
    let mut stat = ecovla_openvla_oft::build_policy(&cfg, Device::cpu(Some(2))).unwrap();
    let mut plug = plugin.create(&cfg).unwrap();
    assert_eq!(stat.summary(), plug.summary());
    assert_eq!(stat.blocks(), plug.blocks());
    let mut c = SyntheticConfig::standard(5);
    c.phases.truncate(2);
    for p in &mut c.phases {
        p.steps = 5;
    }
    let e = SyntheticEpisode::new(c);
    let a = run(stat.as_mut(), &e);
    let b = run(&mut plug, &e);
    for (t, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x.0, y.0, "actions differ at step {t}");
        assert_eq!(x.1, y.1, "reports differ at step {t}");
    }
    assert!(a.iter().any(|s| s.1.mode == PassMode::Sparse));
    assert_eq!(stat.pattern(), plug.pattern());
    // OFT's L1 regression head draws no noise: `ecovla forward --noise` with this plugin
    // gets the head's own refusal, not the host's default answer.
    let x = &a[0].0;
    let noise = Tensor::from_f32(vec![x.horizon, x.dim], &vec![0.5; x.horizon * x.dim]).unwrap();
    let want = stat.set_initial_noise(&noise).unwrap_err();
    assert!(
        want.to_string()
            .ends_with("initial noise: this action expert is deterministic and draws no noise"),
        "{want}"
    );
    let got = plug.set_initial_noise(&noise).unwrap_err();
    assert_eq!(
        plugin_failure(&got),
        ("set_initial_noise", error_chain(&want))
    );
}

/// `ecovla forward --noise` through a real sampling plugin (adapters/pi05-plugin): the
/// noise crosses `set_initial_noise` bit-exactly, so the plugin's dump equals the static
/// π0.5's tensor for tensor, and its actions are LeRobot's for that noise (the tolerance of
/// ecovla-cli's `forward_with_noise_on_the_pi05_fixture_matches_lerobot`). A noise of the
/// wrong shape is π0.5's own error, carried across.
#[test]
fn pi05_forward_with_noise_through_the_plugin_is_the_static_run_and_lerobots() {
    let path = lib("ecovla-pi05-plugin");
    let plugin = PluginLibrary::load(&path).unwrap();
    assert_eq!(plugin.adapter_name(), ecovla_pi05::ADAPTER_NAME);
    let fixtures = ecovla_tests::workspace_root().join("adapters/pi05/tests/fixtures");
    let text = format!(
        "[model]\nadapter = \"pi05\"\npath = \"{}\"\nthreads = 2\n",
        fixtures.join("tiny-pi05").display()
    );
    let cfg = Config::parse(&text, Path::new("pi05.toml")).unwrap();
    let obs = ecovla_episode::read_observation(&fixtures.join("obs/obs0.json")).unwrap();
    let noise = Checkpoint::open(fixtures.join("obs/noise0.safetensors"))
        .unwrap()
        .get("noise")
        .unwrap()
        .clone();

    let mut stat = ecovla_pi05::build_policy(&cfg, Device::cpu(Some(2))).unwrap();
    let mut plug = plugin.create(&cfg).unwrap();
    assert_eq!(stat.summary(), plug.summary());
    stat.set_initial_noise(&noise).unwrap();
    plug.set_initial_noise(&noise).unwrap();
    let want = stat.inspect(&obs).unwrap();
    let got = plug.inspect(&obs).unwrap();
    assert_same_tensors(&want, &got, "pi05 forward --noise");

    let expected = Checkpoint::open(fixtures.join("expected/obs0.safetensors")).unwrap();
    for name in ["actions.normalized", "actions"] {
        let g = &got.iter().find(|(n, _)| n == name).unwrap().1;
        let w = expected.get(name).unwrap();
        assert_eq!(g.shape(), w.shape(), "{name}");
        let err = g
            .to_f32_vec()
            .unwrap()
            .iter()
            .zip(w.to_f32_vec().unwrap())
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err <= 1e-4, "{name}: max abs error {err} > 1e-4");
    }

    // Without the noise the plugin draws its own (the fixed noise was used up by the
    // forward above), so the actions are not LeRobot's for noise0 any more.
    let drawn = plug.inspect(&obs).unwrap();
    let actions = |t: &[(String, Tensor)]| {
        let a = &t.iter().find(|(n, _)| n == "actions").unwrap().1;
        a.to_f32_vec().unwrap()
    };
    assert_ne!(actions(&drawn), actions(&got));

    let bad = Tensor::from_f32(vec![1, 10, 32], &[0.0; 320]).unwrap();
    let want = stat.set_initial_noise(&bad).unwrap_err();
    assert!(want.to_string().contains("[50, 32]"), "{want}");
    let got = plug.set_initial_noise(&bad).unwrap_err();
    assert_eq!(
        plugin_failure(&got),
        ("set_initial_noise", error_chain(&want))
    );
}
