//! The loaders against files written by real `torch.save` and the real safetensors library
//! (`tools/make_checkpoint_fixtures.py`; values in `expected.json`).

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use ecovla_checkpoint::{Checkpoint, CheckpointError, NameRemap};
use ecovla_checkpoint::{DTypePolicy, LoadOptions};
use ecovla_kernels::{DType, Tensor};
use serde::Deserialize;

#[derive(Deserialize)]
struct Expected {
    dtype: String,
    shape: Vec<usize>,
    values: Vec<f64>,
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/checkpoint")
}

fn expected(fixture: &str) -> BTreeMap<String, Expected> {
    let text = std::fs::read_to_string(fixtures().join("expected.json")).unwrap();
    let mut all: BTreeMap<String, BTreeMap<String, Expected>> =
        serde_json::from_str(&text).unwrap();
    all.remove(fixture).unwrap()
}

fn assert_tensor(name: &str, t: &Tensor, want: &Expected) {
    assert_eq!(t.dtype().name(), want.dtype, "{name}");
    assert_eq!(t.shape(), &want.shape[..], "{name}");
    if t.dtype() == DType::I64 {
        let got = t.to_i64_vec().unwrap();
        let want: Vec<i64> = want.values.iter().map(|&v| v as i64).collect();
        assert_eq!(got, want, "{name}");
    } else {
        let got: Vec<f64> = t
            .to_f32_vec()
            .unwrap()
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        assert_eq!(got, want.values, "{name}");
    }
}

/// Every tensor of the fixture, names as stored, dtypes, shapes and values exact.
fn assert_matches_expected(ckpt: &Checkpoint, fixture: &str) {
    let want = expected(fixture);
    let names: Vec<&str> = ckpt.names().collect();
    let want_names: Vec<&str> = want.keys().map(String::as_str).collect();
    assert_eq!(names, want_names, "{fixture}");
    for (name, w) in &want {
        assert_tensor(name, ckpt.get(name).unwrap(), w);
    }
}

#[test]
fn checkpoints_and_tensors_can_cross_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Checkpoint>();
    assert_send_sync::<Tensor>();
    assert_send_sync::<CheckpointError>();
}

#[test]
fn nested_torch_state_dict_matches_torch() {
    let ckpt = Checkpoint::open(fixtures().join("nested_state.pt")).unwrap();
    assert_matches_expected(&ckpt, "nested_state.pt");
    // The non-tensor leaf `step` is skipped; nested dicts are `.`-joined.
    assert!(!ckpt.contains("step"));
    assert!(ckpt.contains("model.action_model.module.net.norm.weight"));
}

#[test]
fn torch_tensors_point_into_the_map_and_share_storage() {
    let ckpt = Checkpoint::open(fixtures().join("nested_state.pt")).unwrap();
    let base = ckpt.get("model.llm_backbone.module.base").unwrap();
    let rows = ckpt.get("model.llm_backbone.module.rows").unwrap();
    let again = ckpt.get("model.llm_backbone.module.base_again").unwrap();
    let transposed = ckpt.get("model.llm_backbone.module.transposed").unwrap();
    assert!(base.is_mapped() && rows.is_mapped() && again.is_mapped());
    // `rows` is base[1:3]: storage offset 6 elements = 24 bytes into the same record.
    assert_eq!(
        rows.bytes().unwrap().as_ptr(),
        base.bytes().unwrap()[24..].as_ptr()
    );
    assert_eq!(
        again.bytes().unwrap().as_ptr(),
        base.bytes().unwrap().as_ptr()
    );
    // The transpose is non-contiguous in the file, so it was copied.
    assert!(!transposed.is_mapped());
    let b = base.to_f32_vec().unwrap();
    let t = transposed.to_f32_vec().unwrap();
    for i in 0..4 {
        for j in 0..6 {
            assert_eq!(t[j * 4 + i], b[i * 6 + j]);
        }
    }
    let bf16 = ckpt
        .get("model.action_model.module.net.norm.weight")
        .unwrap();
    assert_eq!(bf16.dtype(), DType::BF16);
    assert!(bf16.is_mapped());
    assert_eq!(bf16.weight_view().unwrap().bytes().len(), 10);
    let scalar = ckpt.get("model.action_model.module.net.scale").unwrap();
    assert_eq!(
        (scalar.rank(), scalar.to_f32_vec().unwrap()),
        (0, vec![1.5])
    );
}

#[test]
fn oft_action_head_with_module_prefix_stripped() {
    let path = fixtures().join("action_head--10_checkpoint.pt");
    let raw = Checkpoint::open(&path).unwrap();
    assert_matches_expected(&raw, "action_head--10_checkpoint.pt");

    let options = LoadOptions::default().remap(NameRemap::new().strip_prefix("module."));
    let head = Checkpoint::open_with(&path, &options).unwrap();
    assert_eq!(head.len(), raw.len());
    head.require_all([
        "model.layer_norm1.weight",
        "model.fc1.weight",
        "model.mlp_resnet_blocks.1.ffn.1.weight",
        "model.fc2.bias",
    ])
    .unwrap();
    let w = head.weight("model.fc1.weight", &[8, 24]).unwrap();
    assert_eq!(w.dtype(), ecovla_kernels::FloatDType::BF16);
    let origin = head.origin("model.fc1.weight").unwrap();
    assert_eq!(origin.stored_name, "module.model.fc1.weight");
    assert_eq!(origin.file, path);
}

#[test]
fn oft_proprio_projector_is_f32() {
    let path = fixtures().join("proprio_projector--10_checkpoint.pt");
    let ckpt = Checkpoint::open(&path).unwrap();
    assert_matches_expected(&ckpt, "proprio_projector--10_checkpoint.pt");
    assert_eq!(ckpt.get("module.fc1.weight").unwrap().dtype(), DType::F32);
}

#[test]
fn sharded_safetensors_by_directory_and_by_index() {
    let dir = fixtures().join("sharded");
    let by_dir = Checkpoint::open(&dir).unwrap();
    assert_matches_expected(&by_dir, "sharded");
    assert_eq!(
        by_dir.files(),
        &[
            dir.join("model.safetensors.index.json"),
            dir.join("model-00001-of-00002.safetensors"),
            dir.join("model-00002-of-00002.safetensors"),
        ]
    );
    let by_index = Checkpoint::open(dir.join("model.safetensors.index.json")).unwrap();
    assert_eq!(by_index.len(), by_dir.len());
    let down = by_dir
        .get("language_model.model.layers.0.mlp.down_proj.weight")
        .unwrap();
    assert_eq!(down.dtype(), DType::BF16);
    assert!(down.is_mapped());
    assert_eq!(
        by_dir
            .origin("language_model.model.norm.weight")
            .unwrap()
            .file,
        dir.join("model-00002-of-00002.safetensors")
    );
}

#[test]
fn single_safetensors_with_optional_model_prefix() {
    let dir = fixtures().join("single");
    let raw = Checkpoint::open(&dir).unwrap();
    assert_matches_expected(&raw, "single/model.safetensors");
    let options = LoadOptions::default().remap(
        NameRemap::new()
            .strip_prefix("model.")
            .rename_prefix("vision.", "vision_tower."),
    );
    let ckpt = Checkpoint::open_with(dir.join("model.safetensors"), &options).unwrap();
    let names: Vec<&str> = ckpt.names().collect();
    assert_eq!(
        names,
        [
            "lm_head.weight",
            "vision_tower.patch_embed.bias",
            "vision_tower.patch_embed.weight"
        ]
    );
}

#[test]
fn dtype_policy_upcasts_only_small_float_tensors() {
    let dir = fixtures().join("sharded");
    let options = LoadOptions::default().dtype_policy(DTypePolicy::UpcastSmall { max_numel: 80 });
    let ckpt = Checkpoint::open_with(&dir, &options).unwrap();
    let stored = Checkpoint::open(&dir).unwrap();
    // embed_tokens: 10×8 = 80 elements, bf16 → f32; gate_proj: 96 elements, stays bf16.
    let embed = ckpt
        .get("language_model.model.embed_tokens.weight")
        .unwrap();
    assert_eq!(embed.dtype(), DType::F32);
    assert!(!embed.is_mapped());
    assert_eq!(
        embed.to_f32_vec().unwrap(),
        stored
            .get("language_model.model.embed_tokens.weight")
            .unwrap()
            .to_f32_vec()
            .unwrap()
    );
    let gate = ckpt
        .get("language_model.model.layers.0.mlp.gate_proj.weight")
        .unwrap();
    assert_eq!(gate.dtype(), DType::BF16);
}

#[test]
fn missing_tensors_are_all_listed() {
    let ckpt = Checkpoint::open(fixtures().join("sharded")).unwrap();
    let err = ckpt
        .require_all([
            "language_model.model.norm.weight",
            "language_model.lm_head.weight",
            "language_model.model.layers.1.mlp.up_proj.weight",
        ])
        .unwrap_err();
    match &err {
        CheckpointError::MissingTensors { names, file } => {
            assert_eq!(
                names,
                &[
                    "language_model.lm_head.weight",
                    "language_model.model.layers.1.mlp.up_proj.weight"
                ]
            );
            assert_eq!(file, &fixtures().join("sharded"));
        }
        other => panic!("{other}"),
    }
    let text = err.to_string();
    assert!(text.contains("2 tensor(s) missing"), "{text}");
    assert!(text.contains("language_model.lm_head.weight"), "{text}");
}

#[test]
fn shape_and_dtype_mismatches_name_file_tensor_expected_found() {
    let ckpt = Checkpoint::open(fixtures().join("nested_state.pt")).unwrap();
    let name = "model.action_model.module.net.x_embedder.weight";
    let err = ckpt.get_with_shape(name, &[4, 3]).unwrap_err();
    let text = err.to_string();
    assert!(
        matches!(&err, CheckpointError::ShapeMismatch { expected, found, tensor, .. }
            if expected == &[4, 3] && found == &[3, 4] && tensor == name),
        "{text}"
    );
    assert!(
        text.contains("nested_state.pt") && text.contains(name),
        "{text}"
    );
    let err = ckpt
        .weight("model.action_model.module.net.steps", &[3])
        .unwrap_err();
    assert!(
        matches!(&err, CheckpointError::UnsupportedDType { dtype, .. } if dtype.starts_with("I64")),
        "{err}"
    );
}

/// Rewrites a zip with every record deflate-compressed.
fn recompress(src: &Path, dst: &Path) {
    let mut archive = zip::ZipArchive::new(std::fs::File::open(src).unwrap()).unwrap();
    let mut out = zip::ZipWriter::new(std::fs::File::create(dst).unwrap());
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for i in 0..archive.len() {
        let mut entry = archive.by_index(i).unwrap();
        let name = entry.name().unwrap().to_string();
        let mut data = Vec::new();
        entry.read_to_end(&mut data).unwrap();
        out.start_file(name, options).unwrap();
        out.write_all(&data).unwrap();
    }
    out.finish().unwrap();
}

#[test]
fn compressed_records_are_decompressed_once() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("compressed.pt");
    recompress(&fixtures().join("nested_state.pt"), &path);
    let ckpt = Checkpoint::open(&path).unwrap();
    assert_matches_expected(&ckpt, "nested_state.pt");
    let base = ckpt.get("model.llm_backbone.module.base").unwrap();
    let rows = ckpt.get("model.llm_backbone.module.rows").unwrap();
    assert!(!base.is_mapped());
    assert_eq!(
        rows.bytes().unwrap().as_ptr(),
        base.bytes().unwrap()[24..].as_ptr()
    );
}
