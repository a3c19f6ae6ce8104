//! Loader errors name the file and what is wrong: unsupported variants (FiLM, diffusion),
//! a missing action head, an unknown or ambiguous `unnorm_key`, a missing tensor.

mod common;

use std::path::Path;

use ecovla_nn::openvla::DatasetStatistics;
use ecovla_openvla_oft::{OftError, OftFiles};

use common::*;

/// A directory with the file names of the layout (empty files: discovery only reads names).
fn layout(extra: &[&str], with_head: bool) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut names = vec![
        "config.json",
        "preprocessor_config.json",
        "tokenizer.json",
        "dataset_statistics.json",
        "model.safetensors.index.json",
        "proprio_projector--150000_checkpoint.pt",
    ];
    if with_head {
        names.push("action_head--150000_checkpoint.pt");
    }
    names.extend_from_slice(extra);
    for n in names {
        std::fs::write(dir.path().join(n), b"").unwrap();
    }
    dir
}

fn build_error(dir: &Path, unnorm_key: Option<&str>) -> String {
    let mut cfg = config(Some(dir), "");
    cfg.model.unnorm_key = unnorm_key.map(String::from);
    match ecovla_openvla_oft::build_policy(&cfg, cpu()) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn film_checkpoint_is_refused_naming_the_file() {
    let dir = layout(&["vision_backbone--150000_checkpoint.pt"], true);
    let err = OftFiles::discover(dir.path()).unwrap_err();
    assert!(
        matches!(err, OftError::UnsupportedVariant { .. }),
        "{err:?}"
    );
    let msg = build_error(dir.path(), None);
    assert!(
        msg.contains("vision_backbone--150000_checkpoint.pt") && msg.contains("FiLM"),
        "{msg}"
    );
}

#[test]
fn diffusion_checkpoint_is_refused_naming_the_file() {
    let dir = layout(&["noisy_action_projector--150000_checkpoint.pt"], true);
    let msg = build_error(dir.path(), None);
    assert!(
        msg.contains("noisy_action_projector--150000_checkpoint.pt") && msg.contains("diffusion"),
        "{msg}"
    );
}

#[test]
fn missing_action_head_names_the_expected_pattern() {
    let dir = layout(&[], false);
    let msg = build_error(dir.path(), None);
    assert!(msg.contains("action_head--*.pt"), "{msg}");
}

#[test]
fn two_action_heads_are_ambiguous() {
    let dir = layout(&["action_head--50000_checkpoint.pt"], true);
    let msg = OftFiles::discover(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("action_head--50000_checkpoint.pt")
            && msg.contains("action_head--150000_checkpoint.pt"),
        "{msg}"
    );
}

const TWO_KEYS: &str = r#"{
  "libero_spatial_no_noops": {"action": {"q01": [0], "q99": [1]}},
  "libero_object_no_noops": {"action": {"q01": [0], "q99": [1]}}
}"#;

#[test]
fn unknown_unnorm_key_lists_the_available_keys() {
    let stats = DatasetStatistics::parse(TWO_KEYS, Path::new("dataset_statistics.json")).unwrap();
    let msg = stats
        .select(Some("libero_goal_no_noops"))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("libero_goal_no_noops")
            && msg.contains("libero_object_no_noops, libero_spatial_no_noops")
            && msg.contains("dataset_statistics.json"),
        "{msg}"
    );
    // Not set and ambiguous: also listed.
    let msg = stats.select(None).unwrap_err().to_string();
    assert!(msg.contains("unnorm_key is not set"), "{msg}");
    assert!(
        msg.contains("libero_object_no_noops, libero_spatial_no_noops"),
        "{msg}"
    );
    // One key: it is used.
    let one = DatasetStatistics::parse(
        r#"{"bridge_orig": {"action": {"q01": [0], "q99": [1]}}}"#,
        Path::new("d.json"),
    )
    .unwrap();
    assert_eq!(one.select(None).unwrap().0, "bridge_orig");
}

#[test]
fn unknown_unnorm_key_on_the_fixture() {
    let dir = fixtures().join("tiny-oft");
    let msg = build_error(&dir, Some("no_such_key"));
    assert!(
        msg.contains("no_such_key") && msg.contains("available keys:"),
        "{msg}"
    );
}

/// Copies a fixture directory (flat) into a temporary one.
fn copy_fixture(name: &str) -> tempfile::TempDir {
    let src = fixtures().join(name);
    let dst = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, dst.path().join(p.file_name().unwrap())).unwrap();
        }
    }
    dst
}

#[test]
fn missing_tensor_is_named() {
    let dir = copy_fixture("tiny-oft");
    let index = dir.path().join("model.safetensors.index.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&index).unwrap()).unwrap();
    let name = "language_model.model.layers.0.mlp.down_proj.weight";
    assert!(v["weight_map"]
        .as_object_mut()
        .unwrap()
        .remove(name)
        .is_some());
    std::fs::write(&index, serde_json::to_string(&v).unwrap()).unwrap();
    let msg = build_error(dir.path(), None);
    assert!(msg.contains(name), "{msg}");
}

#[test]
fn film_next_to_a_real_layout_is_refused() {
    let dir = copy_fixture("tiny-oft");
    std::fs::write(
        dir.path().join("vision_backbone--150000_checkpoint.pt"),
        b"PK",
    )
    .unwrap();
    let msg = build_error(dir.path(), None);
    assert!(
        msg.contains("vision_backbone--150000_checkpoint.pt"),
        "{msg}"
    );
}
