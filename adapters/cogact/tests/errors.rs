//! Bad releases: each gets an error naming the file and the entry (or key), never a panic.
//! The malformed `.pt` files come from `tools/make_cogact_bad_checkpoints.py`.

mod common;

use std::path::{Path, PathBuf};

use ecovla_cogact::CogactCheckpoint;

use common::*;

/// A release directory in `tmp` with the tiny release's small files and `pt` as its
/// checkpoint (`config` replaces `config.json` when given).
fn release_with(tmp: &Path, pt: &Path, config: Option<&str>) -> PathBuf {
    let dir = tmp.join("release");
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    for f in ["config.json", "dataset_statistics.json"] {
        std::fs::copy(release().join(f), dir.join(f)).unwrap();
    }
    if let Some(text) = config {
        std::fs::write(dir.join("config.json"), text).unwrap();
    }
    std::fs::copy(pt, dir.join("checkpoints").join(pt.file_name().unwrap())).unwrap();
    dir
}

fn build_error(dir: &Path) -> String {
    let cfg = config(Some(dir), "", "");
    match ecovla_cogact::build_policy(&cfg, cpu()) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn bad(name: &str) -> PathBuf {
    fixtures().join("bad").join(name)
}

#[test]
fn a_list_in_a_state_dict_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(tmp.path(), &bad("list-entry.pt"), None));
    assert!(
        e.contains("list-entry.pt") && e.contains("model.projector.projector.extra"),
        "{e}"
    );
    assert!(e.contains("a list") && e.contains("only tensors"), "{e}");
}

#[test]
fn a_foreign_class_is_refused_without_running_it() {
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(tmp.path(), &bad("foreign-object.pt"), None));
    assert!(
        e.contains("foreign-object.pt") && e.contains("argparse"),
        "{e}"
    );
}

#[test]
fn a_missing_module_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(
        tmp.path(),
        &bad("missing-action-model.pt"),
        None,
    ));
    assert!(
        e.contains("missing-action-model.pt") && e.contains("model.action_model"),
        "{e}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(tmp.path(), &bad("no-model-key.pt"), None));
    assert!(
        e.contains("no-model-key.pt") && e.contains("entry `model`"),
        "{e}"
    );
}

#[test]
fn dit_shapes_that_disagree_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(tmp.path(), &bad("dit-shapes.pt"), None));
    assert!(
        e.contains("dit-shapes.pt") && e.contains("action_model.net.positional_embedding"),
        "{e}"
    );
    assert!(e.contains("[17, 30]"), "{e}");
}

#[test]
fn a_dit_that_disagrees_with_config_json_is_named() {
    let pt = release().join("checkpoints/CogACT-Tiny.pt");
    let text = std::fs::read_to_string(release().join("config.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["future_action_window_size"] = 7.into();
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(tmp.path(), &pt, Some(&v.to_string())));
    assert!(
        e.contains("CogACT-Tiny.pt") && e.contains("future_action_window_size 7"),
        "{e}"
    );
    // An unknown DiT size without its head count.
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v.as_object_mut().unwrap().remove("action_model_args");
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&release_with(tmp.path(), &pt, Some(&v.to_string())));
    assert!(
        e.contains("config.json") && e.contains("action_model_args.num_heads"),
        "{e}"
    );
}

#[test]
fn a_truncated_pt_names_the_file() {
    let pt = release().join("checkpoints/CogACT-Tiny.pt");
    let bytes = std::fs::read(&pt).unwrap();
    for keep in [bytes.len() / 2, bytes.len() - 100, 200] {
        let tmp = tempfile::tempdir().unwrap();
        let short = tmp.path().join("CogACT-Tiny.pt");
        std::fs::write(&short, &bytes[..keep]).unwrap();
        let e = build_error(&release_with(tmp.path(), &short, None));
        assert!(e.contains("CogACT-Tiny.pt"), "{keep} bytes: {e}");
    }
}

#[test]
fn a_missing_vision_backbone_asks_for_vision_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = release_with(tmp.path(), &bad("no-vision.pt"), None);
    let e = match CogactCheckpoint::open(&dir, Some(&tokenizer()), None) {
        Ok(_) => panic!("loaded without towers"),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("no-vision.pt") && e.contains("model.vision_backbone"),
        "{e}"
    );
    assert!(e.contains("[model] vision_checkpoint"), "{e}");
    // With the towers of another checkpoint (here the tiny release's, native names).
    let full = release().join("checkpoints/CogACT-Tiny.pt");
    let ckpt = CogactCheckpoint::open(&dir, Some(&tokenizer()), Some(&full)).unwrap();
    let towers = ckpt.vision.checkpoint.as_ref().expect("a separate file");
    assert_eq!(towers.path(), full);
    assert_eq!(ckpt.vision.dino_prefix, "vision_backbone.dino_featurizer");
    // A release that has its own towers refuses a second source rather than ignore it.
    let e = match CogactCheckpoint::open(&full, Some(&tokenizer()), Some(&full)) {
        Ok(_) => panic!("loaded"),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("model.vision_checkpoint") && e.contains("own vision_backbone"),
        "{e}"
    );
    // A vision checkpoint without towers.
    let e = match CogactCheckpoint::open(&dir, Some(&tokenizer()), Some(&bad("no-vision.pt"))) {
        Ok(_) => panic!("loaded"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("dino_featurizer.patch_embed.proj.weight"), "{e}");
}

#[test]
fn an_ema_copy_is_recognised_and_not_loaded() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = release_with(tmp.path(), &bad("with-ema.pt"), None);
    let ckpt = CogactCheckpoint::open(&dir, Some(&tokenizer()), None).unwrap();
    assert!(ckpt.has_ema);
    let ckpt = CogactCheckpoint::open(&release(), Some(&tokenizer()), None).unwrap();
    assert!(!ckpt.has_ema);
}

#[test]
fn missing_files_and_paths_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let e = build_error(&tmp.path().join("nowhere"));
    assert!(e.contains("nowhere"), "{e}");
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = build_error(&empty);
    assert!(e.contains("checkpoints/*.pt"), "{e}");
    let dir = release_with(
        tmp.path(),
        &release().join("checkpoints/CogACT-Tiny.pt"),
        None,
    );
    std::fs::remove_file(dir.join("dataset_statistics.json")).unwrap();
    let e = build_error(&dir);
    assert!(e.contains("dataset_statistics.json"), "{e}");
    // Two checkpoints: ambiguous.
    let dir = release_with(
        tmp.path(),
        &release().join("checkpoints/CogACT-Tiny.pt"),
        None,
    );
    std::fs::copy(bad("dit-shapes.pt"), dir.join("checkpoints/other.pt")).unwrap();
    std::fs::copy(
        release().join("dataset_statistics.json"),
        dir.join("dataset_statistics.json"),
    )
    .unwrap();
    let e = build_error(&dir);
    assert!(e.contains("exactly one") && e.contains("found 2"), "{e}");
}

#[test]
fn an_unknown_unnorm_key_lists_the_keys() {
    let text = format!(
        "[model]\nadapter = \"cogact\"\npath = {:?}\ntokenizer = {:?}\nunnorm_key = \"libero\"\n",
        release().display().to_string(),
        tokenizer().display().to_string()
    );
    let cfg = ecovla_core::config::Config::parse(&text, Path::new("/t.toml")).unwrap();
    let e = ecovla_cogact::build_policy(&cfg, cpu())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("libero") && e.contains("bridge_orig") && e.contains("fractal20220817_data"),
        "{e}"
    );
}
