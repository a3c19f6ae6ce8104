//! Adapters loaded from shared libraries: every load/call failure is a clear error (never a
//! crash), and a policy runs identically through the static path and the plugin path.
//!
//! The plugins are built by `ecovla_tests::plugin_dir()` (a nested `cargo build --lib`).

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;
use ecovla_core::config::Config;
use ecovla_core::model::{ActionChunk, Policy};
use ecovla_core::registry::{AdapterOrigin, AdapterRegistry, RegistryError};
use ecovla_core::report::StepReport;
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_example_vit_llama_mlp as example;
use ecovla_kernels::Device;
use ecovla_plugin::{PluginError, PluginLibrary, ECOVLA_PLUGIN_ABI_VERSION, ECOVLA_VERSION};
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
    (0..e.len())
        .map(|t| {
            let out = p.step(&e.frame(t)).unwrap();
            (out.actions, untimed(&out.report))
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

#[test]
fn static_and_plugin_paths_give_identical_actions_and_reports() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let e = episode(2);
    for (method, mode) in [
        ("eap", "interleaved"),
        ("eap", "sync"),
        ("wanda", "sync"),
        ("none", "sync"),
    ] {
        let cfg = config("", method, mode);
        let mut stat = example::build_policy(&cfg, Device::cpu(Some(2))).unwrap();
        let mut plug = plugin.create(&cfg).unwrap();
        assert_eq!(stat.summary(), plug.summary());
        assert_eq!(stat.blocks(), plug.blocks());
        stat.set_recording(true);
        plug.set_recording(true);
        let a = run(stat.as_mut(), &e);
        let b = run(&mut plug, &e);
        assert_eq!(a.len(), b.len());
        for (t, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.0, y.0, "{method}/{mode}: actions differ at step {t}");
            assert_eq!(x.1, y.1, "{method}/{mode}: reports differ at step {t}");
        }
        assert_eq!(stat.pattern(), plug.pattern(), "{method}/{mode}");
        if method == "eap" {
            assert!(a.iter().filter(|s| s.1.triggered).count() >= 2, "re-prunes");
            assert!(a
                .iter()
                .any(|s| s.1.mode == ecovla_core::report::PassMode::Sparse));
            let dir = tempfile::tempdir().unwrap();
            let (pa, pb) = (
                dir.path().join("a.safetensors"),
                dir.path().join("b.safetensors"),
            );
            stat.write_pruning_dump(&pa).unwrap();
            plug.write_pruning_dump(&pb).unwrap();
            let (da, db) = (
                Checkpoint::open(&pa).unwrap(),
                Checkpoint::open(&pb).unwrap(),
            );
            let names: Vec<&str> = da.names().collect();
            assert_eq!(names, db.names().collect::<Vec<_>>());
            for n in names {
                let (x, y) = (da.get(n).unwrap(), db.get(n).unwrap());
                assert!(
                    x.shape() == y.shape() && x.bytes().unwrap() == y.bytes().unwrap(),
                    "pruning dump tensor {n} differs"
                );
            }
        }
        // reset() replays the episode identically on both sides.
        stat.reset();
        plug.reset();
        assert_eq!(stat.pattern(), plug.pattern());
        assert_eq!(run(stat.as_mut(), &e)[..3], run(&mut plug, &e)[..3]);
    }
}

#[test]
fn inspect_and_calibrate_cross_the_boundary_bit_exactly() {
    let plugin = PluginLibrary::load(&example_lib()).unwrap();
    let cfg = config("", "none", "sync");
    let mut stat = example::build_policy(&cfg, Device::cpu(Some(2))).unwrap();
    let mut plug = plugin.create(&cfg).unwrap();
    let e = episode(4);
    let ta = stat.inspect(&e.frame(0)).unwrap();
    let tb = plug.inspect(&e.frame(0)).unwrap();
    assert_eq!(ta.len(), tb.len());
    for ((na, a), (nb, b)) in ta.iter().zip(&tb) {
        assert_eq!(na, nb);
        assert_eq!(
            (a.dtype(), a.shape(), a.bytes().unwrap()),
            (b.dtype(), b.shape(), b.bytes().unwrap()),
            "{na}"
        );
    }
    assert!(ta.iter().any(|(n, _)| n == "actions"));
    let frames = |n| (0..n).map(|t| e.frame(t)).collect::<Vec<_>>();
    let (ea, na) = stat.calibrate(&mut frames(5).into_iter()).unwrap();
    let (eb, nb) = plug.calibrate(&mut frames(5).into_iter()).unwrap();
    assert_eq!((na, nb), (5, 5));
    assert_eq!(ea, eb);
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
    assert!(a
        .iter()
        .any(|s| s.1.mode == ecovla_core::report::PassMode::Sparse));
    assert_eq!(stat.pattern(), plug.pattern());
}
