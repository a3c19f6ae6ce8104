//! Every seed adapter's built-in demo model on a GPU (`device = "wgpu"`) against the CPU:
//! the same config, the same synthetic episode, with EAP pruning — the same dense/sparse
//! step sequence and pruning patterns, actions within 1e-4, no read-back to the host
//! between layers on a step that does not trigger, and no buffer created once a kind of
//! step has run twice (the buffer pool serves them all).
//!
//! With VLA-Cache on top the reused tokens must be the same too, and
//! a step reads back one more thing: the text rows' attention maps. Its sequences change
//! length from step to step (the cuts follow the frames), so a repeated kind of step may
//! meet a new buffer size class: there a few buffers per step are allowed.
//!
//! They run on the adapter wgpu picks (lavapipe on a machine without a GPU). Where wgpu
//! finds none the tests say so on stderr and return, unless `ECOVLA_REQUIRE_WGPU` is set
//! (as CI sets it), where that is a failure.

use std::path::Path;

use ecovla_core::config::Config;
use ecovla_core::engine::EngineError;
use ecovla_core::model::Policy;
use ecovla_core::report::PassMode;
use ecovla_episode::{SyntheticConfig, SyntheticEpisode};
use ecovla_kernels::Device;

type Build = fn(&Config, Device) -> Result<Box<dyn Policy>, EngineError>;

fn config(adapter: &str, device: &str, extra: &str) -> Config {
    let text = format!(
        "[model]\nadapter = \"{adapter}\"\nseed = 3\nthreads = 2\ndevice = \"{device}\"\n\
         [pruning]\nmethod = \"eap\"\nratio = 0.25\nchannel_multiple = 1\n\
         [pruning.eap]\nsensitivity = 20\nwindow = 8\n{extra}"
    );
    Config::parse(&text, Path::new("parity.toml")).unwrap()
}

/// Opens the GPU of `config`, or `None` where this machine has none.
fn gpu(config: &Config) -> Option<Device> {
    ecovla_kernels::wgpu::testing::device_or_skip("the wgpu parity tests")?;
    Some(config.model.open_device().unwrap())
}

/// Two scene phases of four steps, with the cameras the model reads.
fn episode(cameras: usize) -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(5);
    c.cameras = cameras;
    c.phases.truncate(2);
    for p in &mut c.phases {
        p.steps = 4;
    }
    SyntheticEpisode::new(c)
}

/// `read_backs`: the GPU → host reads a step that does not trigger may make: the trigger's
/// token similarity and the action chunk, in the adapter's few reads (CogACT also reads its
/// sampling trajectory, which `ecovla forward` dumps) — none between layers. A step that
/// triggers reads once more: every block's channel energies, accumulated on the device, in
/// one read. The bounds are what the adapters do today; a new read-back in a step fails
/// here.
///
/// `new_buffers`: the buffers a kind of step run twice before may still create.
fn assert_parity(adapter: &str, build: Build, read_backs: u64, new_buffers: u64, extra: &str) {
    let on_gpu = config(adapter, "wgpu", extra);
    let Some(device) = gpu(&on_gpu) else { return };
    let mut cpu = build(&config(adapter, "cpu", extra), Device::cpu(Some(2))).unwrap();
    let mut gpu = build(&on_gpu, device.clone()).unwrap();
    assert_eq!(cpu.summary(), gpu.summary());
    let e = episode(cpu.summary().dim("cameras").unwrap_or(2));
    let mut worst = 0.0f32;
    let mut sparse = 0;
    let mut seen: Vec<(PassMode, bool)> = Vec::new();
    for t in 0..e.len() {
        let frame = e.frame(t);
        let a = cpu.step(&frame).unwrap();
        let before = device.transfer_counts().unwrap();
        let b = gpu.step(&frame).unwrap();
        let after = device.transfer_counts().unwrap();
        eprintln!(
            "{adapter} step {t} ({:?}{}): {} dispatches, {} submissions, {} uploads ({} B), {} downloads ({} B), {} buffers and {} bind groups created",
            b.report.mode,
            if b.report.triggered { ", triggered" } else { "" },
            after.dispatches - before.dispatches,
            after.submissions - before.submissions,
            after.uploads - before.uploads,
            after.upload_bytes - before.upload_bytes,
            after.downloads - before.downloads,
            after.download_bytes - before.download_bytes,
            after.buffers_created - before.buffers_created,
            after.bind_groups_created - before.bind_groups_created,
        );
        let kind = (b.report.mode, b.report.triggered);
        if seen.iter().filter(|&&k| k == kind).count() >= 2 {
            let created = after.buffers_created - before.buffers_created;
            assert!(
                created <= new_buffers,
                "{adapter}: step {t} ({kind:?}, run twice before) created {created} GPU buffers"
            );
        }
        seen.push(kind);
        let allowed = read_backs + u64::from(b.report.triggered);
        assert!(
            after.downloads - before.downloads <= allowed,
            "{adapter}: step {t} read back {} times (at most {allowed})",
            after.downloads - before.downloads
        );
        assert_eq!(
            a.report.mode, b.report.mode,
            "{adapter}: pass mode at step {t}"
        );
        assert_eq!(
            a.report.triggered, b.report.triggered,
            "{adapter}: trigger at step {t}"
        );
        assert_eq!(
            cpu.pattern(),
            gpu.pattern(),
            "{adapter}: pattern after step {t}"
        );
        assert_eq!(
            a.report.tokens, b.report.tokens,
            "{adapter}: kept tokens at step {t}"
        );
        sparse += usize::from(a.report.mode == PassMode::Sparse);
        let (x, y) = (&a.actions.actions, &b.actions.actions);
        assert_eq!(x.len(), y.len());
        for (i, (p, q)) in x.iter().zip(y).enumerate() {
            let d = (p - q).abs();
            worst = worst.max(d);
            assert!(
                d <= 1e-4 * (1.0 + p.abs()),
                "{adapter}: step {t} action {i}: cpu {p}, gpu {q}"
            );
        }
    }
    // The pruned path ran, not only the dense one.
    assert!(sparse > 0, "{adapter}: no sparse step in {} steps", e.len());
    eprintln!(
        "{adapter}: {} steps ({sparse} sparse) on wgpu, largest action difference {worst:e}",
        e.len()
    );
}

#[test]
fn openvla_oft_on_wgpu_matches_the_cpu() {
    assert_parity("openvla-oft", ecovla_openvla_oft::build_policy, 2, 0, "");
}

#[test]
fn pi05_on_wgpu_matches_the_cpu() {
    assert_parity("pi05", ecovla_pi05::build_policy, 3, 0, "");
}

#[test]
fn cogact_on_wgpu_matches_the_cpu() {
    assert_parity("cogact", ecovla_cogact::build_policy, 4, 0, "");
}

/// VLA-Cache reusing from layer 1 of the demo models' LLM (4 layers; π0.5's prefix: 2).
fn vla_cache(locations: &str, attention_layer: usize) -> String {
    format!(
        "[tokens]\nmethod = \"vla-cache\"\n[tokens.vla-cache]\nlocations = {locations}\n\
         attention_layer = {attention_layer}\nsimilarity = 0.99\n"
    )
}

#[test]
fn openvla_oft_with_vla_cache_on_wgpu_matches_the_cpu() {
    let tokens = vla_cache("[1, 2]", 2);
    assert_parity(
        "openvla-oft",
        ecovla_openvla_oft::build_policy,
        3,
        4,
        &tokens,
    );
}

#[test]
fn pi05_with_vla_cache_on_wgpu_matches_the_cpu() {
    assert_parity(
        "pi05",
        ecovla_pi05::build_policy,
        4,
        4,
        &vla_cache("[1]", 1),
    );
}

#[test]
fn cogact_with_vla_cache_on_wgpu_matches_the_cpu() {
    let tokens = vla_cache("[1, 2]", 2);
    assert_parity("cogact", ecovla_cogact::build_policy, 5, 4, &tokens);
}
