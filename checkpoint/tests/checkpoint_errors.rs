//! Every loader error, each from a crafted bad file: the variant, and a message that
//! names the file, the tensor and what was expected and found.

mod checkpoint_support;

use std::path::Path;

use checkpoint_support::{
    fixtures, read_torch_zip, write_safetensors, write_torch_zip, PickleWriter,
};
use ecovla_checkpoint::LoadOptions;
use ecovla_checkpoint::{Checkpoint, CheckpointError, NameRemap};

fn open_err(path: &Path) -> CheckpointError {
    match Checkpoint::open(path) {
        Ok(c) => panic!("{} opened: {c:?}", path.display()),
        Err(e) => e,
    }
}

fn assert_mentions(err: &CheckpointError, parts: &[&str]) {
    let text = err.to_string();
    for part in parts {
        assert!(text.contains(part), "`{part}` not in: {text}");
    }
}

const GOOD_HEADER: &str =
    r#"{"__metadata__":{"format":"pt"},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;

#[test]
fn a_good_crafted_safetensors_loads() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ok.safetensors");
    let data: Vec<u8> = [1.0f32, -2.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    write_safetensors(&path, GOOD_HEADER, &data);
    let ckpt = Checkpoint::open(&path).unwrap();
    assert_eq!(
        ckpt.get("a").unwrap().to_f32_vec().unwrap(),
        vec![1.0, -2.0]
    );
}

#[test]
fn io_error_names_the_path() {
    let err = open_err(Path::new("/nonexistent/ecovla/model.safetensors"));
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
    assert_mentions(&err, &["/nonexistent/ecovla/model.safetensors"]);
}

#[test]
fn truncated_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    // The data section stops 3 bytes short of tensor `a`.
    let path = dir.path().join("short.safetensors");
    write_safetensors(&path, GOOD_HEADER, &[0u8; 5]);
    let err = open_err(&path);
    assert!(
        matches!(err, CheckpointError::Truncated { expected, found, .. } if found + 3 == expected),
        "{err}"
    );
    assert_mentions(&err, &["short.safetensors", "tensor `a`"]);

    // Shorter than the 8-byte length prefix.
    let tiny = dir.path().join("tiny.safetensors");
    std::fs::write(&tiny, [1u8, 2, 3]).unwrap();
    let err = open_err(&tiny);
    assert!(
        matches!(
            err,
            CheckpointError::Truncated {
                expected: 8,
                found: 3,
                ..
            }
        ),
        "{err}"
    );

    // A real fixture cut in half.
    let real = std::fs::read(fixtures().join("single/model.safetensors")).unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &real[..real.len() / 2 + 100]).unwrap();
    assert!(matches!(open_err(&cut), CheckpointError::Truncated { .. }));
}

#[test]
fn corrupt_safetensors_headers() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");

    // Header length larger than the file.
    let mut bytes = 1_000u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    std::fs::write(&path, &bytes).unwrap();
    let err = open_err(&path);
    assert!(
        matches!(err, CheckpointError::CorruptHeader { .. }),
        "{err}"
    );
    assert_mentions(&err, &["bad.safetensors", "1000", "larger than the file"]);

    // Absurd header length.
    std::fs::write(&path, u64::MAX.to_le_bytes()).unwrap();
    assert!(matches!(
        open_err(&path),
        CheckpointError::CorruptHeader { .. }
    ));

    // Not JSON.
    write_safetensors(&path, "{not json", &[]);
    let err = open_err(&path);
    assert!(
        matches!(err, CheckpointError::CorruptHeader { .. }),
        "{err}"
    );
    assert_mentions(&err, &["JSON"]);

    // Offsets that do not fit the shape.
    write_safetensors(
        &path,
        r#"{"w":{"dtype":"BF16","shape":[2,2],"data_offsets":[0,6]}}"#,
        &[0u8; 8],
    );
    let err = open_err(&path);
    assert!(
        matches!(err, CheckpointError::CorruptHeader { .. }),
        "{err}"
    );
    assert_mentions(&err, &["tensor `w`", "6 bytes", "needs 8"]);

    // A tensor entry without data_offsets.
    write_safetensors(&path, r#"{"w":{"dtype":"F32","shape":[1]}}"#, &[0u8; 4]);
    assert_mentions(&open_err(&path), &["tensor `w`"]);
}

#[test]
fn unsupported_safetensors_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fp8.safetensors");
    write_safetensors(
        &path,
        r#"{"q":{"dtype":"F8_E4M3","shape":[4],"data_offsets":[0,4]}}"#,
        &[0u8; 4],
    );
    let err = open_err(&path);
    assert!(
        matches!(&err, CheckpointError::UnsupportedDType { tensor, dtype, .. }
            if tensor == "q" && dtype == "F8_E4M3"),
        "{err}"
    );
    assert_mentions(&err, &["fp8.safetensors"]);
}

fn write_index(dir: &Path, weight_map: &str) -> std::path::PathBuf {
    let path = dir.join("model.safetensors.index.json");
    std::fs::write(
        &path,
        format!(r#"{{"metadata":{{"total_size":8}},"weight_map":{weight_map}}}"#),
    )
    .unwrap();
    path
}

#[test]
fn index_naming_a_missing_shard() {
    let dir = tempfile::tempdir().unwrap();
    write_safetensors(
        &dir.path().join("model-00001-of-00002.safetensors"),
        GOOD_HEADER,
        &[0u8; 8],
    );
    write_index(
        dir.path(),
        r#"{"a":"model-00001-of-00002.safetensors","b":"model-00002-of-00002.safetensors"}"#,
    );
    let err = open_err(dir.path());
    assert!(
        matches!(&err, CheckpointError::MissingShard { tensor, shard, .. }
            if tensor == "b" && shard.ends_with("model-00002-of-00002.safetensors")),
        "{err}"
    );
    assert_mentions(&err, &["model.safetensors.index.json", "`b`"]);
}

#[test]
fn index_naming_a_tensor_its_shard_lacks() {
    let dir = tempfile::tempdir().unwrap();
    write_safetensors(&dir.path().join("s.safetensors"), GOOD_HEADER, &[0u8; 8]);
    write_index(dir.path(), r#"{"a":"s.safetensors","zz":"s.safetensors"}"#);
    let err = open_err(dir.path());
    assert!(
        matches!(&err, CheckpointError::TensorNotInShard { tensor, .. } if tensor == "zz"),
        "{err}"
    );
}

#[test]
fn corrupt_indices() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_index(dir.path(), r#"["not a map"]"#);
    assert!(matches!(
        open_err(&path),
        CheckpointError::CorruptIndex { .. }
    ));
    let path = write_index(dir.path(), r#"{"a":"../outside.safetensors"}"#);
    let err = open_err(&path);
    assert!(matches!(err, CheckpointError::CorruptIndex { .. }), "{err}");
    assert_mentions(&err, &["`a`", "../outside.safetensors"]);
}

#[test]
fn empty_directory_has_no_checkpoint_files() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.json"), "{}").unwrap();
    assert!(matches!(
        open_err(dir.path()),
        CheckpointError::NoCheckpointFiles { .. }
    ));
}

#[test]
fn remapped_names_that_collide_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dup.safetensors");
    write_safetensors(
        &path,
        r#"{"module.w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},
            "w":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
        &[0u8; 8],
    );
    assert!(Checkpoint::open(&path).is_ok());
    let options = LoadOptions::default().remap(NameRemap::new().strip_prefix("module."));
    let err = Checkpoint::open_with(&path, &options).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::DuplicateTensor { name, .. } if name == "w"),
        "{err}"
    );
    assert_mentions(&err, &["`module.w`", "dup.safetensors"]);
}

fn pt_with_pickle(dir: &Path, pickle: &[u8], records: &[(&str, &[u8])]) -> std::path::PathBuf {
    let path = dir.join("crafted.pt");
    let mut all: Vec<(&str, &[u8])> = vec![("data.pkl", pickle), ("byteorder", b"little")];
    all.extend_from_slice(records);
    write_torch_zip(&path, "crafted", &all);
    path
}

const FOUR_F32: [u8; 16] = [0, 0, 128, 63, 0, 0, 0, 64, 0, 0, 64, 64, 0, 0, 128, 64];

#[test]
fn a_good_crafted_pt_loads() {
    let dir = tempfile::tempdir().unwrap();
    let pickle = PickleWriter::state_dict_with_one_tensor("FloatStorage", 4, 1, &[3], &[1]);
    let path = pt_with_pickle(dir.path(), &pickle, &[("data/0", &FOUR_F32)]);
    let ckpt = Checkpoint::open(&path).unwrap();
    assert_eq!(
        ckpt.get("w").unwrap().to_f32_vec().unwrap(),
        vec![2.0, 3.0, 4.0]
    );
}

#[test]
fn pickle_with_os_system_global_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = PickleWriter::new();
    p.global("os", "system")
        .str("echo pwned")
        .op(0x85)
        .op(b'R')
        .op(b'.');
    let path = pt_with_pickle(dir.path(), &p.0, &[]);
    let err = open_err(&path);
    assert!(
        matches!(&err, CheckpointError::DisallowedPickleGlobal { module, name, offset: 2, entry, .. }
            if module == "os" && name == "system" && entry == "crafted/data.pkl"),
        "{err}"
    );
    assert_mentions(&err, &["crafted.pt", "os.system", "byte 2"]);

    // A lookalike of an allowed global is still refused.
    let mut p = PickleWriter::new();
    p.global("torch._utils", "_rebuild_tensor_v3").op(b'.');
    let path = pt_with_pickle(dir.path(), &p.0, &[]);
    assert!(matches!(
        open_err(&path),
        CheckpointError::DisallowedPickleGlobal { .. }
    ));
}

#[test]
fn unsupported_pickle_opcodes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    for (stream, name) in [
        (&b"\x80\x02\x82\x07."[..], "EXT1"),
        (&b"\x80\x02(ios\nsystem\n."[..], "INST"),
        (&b"\x80\x02\x8f."[..], "EMPTY_SET"),
    ] {
        let path = pt_with_pickle(dir.path(), stream, &[]);
        let err = open_err(&path);
        assert!(
            matches!(&err, CheckpointError::UnsupportedPickleOpcode { name: n, .. } if *n == name),
            "{err}"
        );
        assert_mentions(&err, &["crafted.pt", name]);
    }
}

#[test]
fn malformed_pickles() {
    let dir = tempfile::tempdir().unwrap();
    let good = PickleWriter::state_dict_with_one_tensor("FloatStorage", 4, 0, &[4], &[1]);
    for stream in [&good[..good.len() - 1], &good[..20], &b"\x80\x02}s."[..]] {
        let path = pt_with_pickle(dir.path(), stream, &[("data/0", &FOUR_F32)]);
        let err = open_err(&path);
        assert!(
            matches!(err, CheckpointError::MalformedPickle { .. }),
            "{err}"
        );
    }
}

#[test]
fn tensor_view_outside_its_storage() {
    let dir = tempfile::tempdir().unwrap();
    // Offset 2 + 3 elements on a 4-element storage.
    let pickle = PickleWriter::state_dict_with_one_tensor("FloatStorage", 4, 2, &[3], &[1]);
    let path = pt_with_pickle(dir.path(), &pickle, &[("data/0", &FOUR_F32)]);
    let err = open_err(&path);
    assert!(
        matches!(&err, CheckpointError::DataOutOfRange { tensor, start: 8, end: 20, limit: 16, .. }
            if tensor == "w"),
        "{err}"
    );
    assert_mentions(&err, &["crafted.pt", "tensor `w`"]);
}

#[test]
fn storage_record_shorter_than_its_storage() {
    let dir = tempfile::tempdir().unwrap();
    let pickle = PickleWriter::state_dict_with_one_tensor("FloatStorage", 8, 0, &[8], &[1]);
    let path = pt_with_pickle(dir.path(), &pickle, &[("data/0", &FOUR_F32)]);
    let err = open_err(&path);
    assert!(
        matches!(
            err,
            CheckpointError::Truncated {
                expected: 32,
                found: 16,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn broken_archives() {
    let dir = tempfile::tempdir().unwrap();
    // The storage record is missing.
    let pickle = PickleWriter::state_dict_with_one_tensor("HalfStorage", 4, 0, &[4], &[1]);
    let path = pt_with_pickle(dir.path(), &pickle, &[]);
    let err = open_err(&path);
    assert!(
        matches!(err, CheckpointError::CorruptArchive { .. }),
        "{err}"
    );
    assert_mentions(&err, &["crafted/data/0", "`w`"]);

    // No data.pkl.
    let path = dir.path().join("nopkl.pt");
    write_torch_zip(&path, "x", &[("version", b"3")]);
    assert_mentions(&open_err(&path), &["data.pkl"]);

    // A zip signature followed by junk.
    let path = dir.path().join("junk.pt");
    std::fs::write(&path, b"PK\x03\x04 this is not really a zip archive").unwrap();
    assert!(matches!(
        open_err(&path),
        CheckpointError::CorruptArchive { .. }
    ));

    // A real file whose end (the central directory) is cut off.
    let real = std::fs::read(fixtures().join("nested_state.pt")).unwrap();
    let path = dir.path().join("cut.pt");
    std::fs::write(&path, &real[..real.len() - 40]).unwrap();
    assert!(matches!(
        open_err(&path),
        CheckpointError::CorruptArchive { .. }
    ));
}

#[test]
fn unsupported_torch_formats() {
    let dir = tempfile::tempdir().unwrap();
    // Legacy (pre-zip) torch.save: a bare pickle.
    let path = dir.path().join("legacy.pt");
    std::fs::write(
        &path,
        b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19.",
    )
    .unwrap();
    let err = open_err(&path);
    assert!(
        matches!(err, CheckpointError::UnsupportedFormat { .. }),
        "{err}"
    );
    assert_mentions(&err, &["legacy"]);

    // Big-endian byte order.
    let path = dir.path().join("big.pt");
    let pickle = PickleWriter::state_dict_with_one_tensor("FloatStorage", 4, 0, &[4], &[1]);
    write_torch_zip(
        &path,
        "big",
        &[
            ("data.pkl", &pickle),
            ("byteorder", b"big"),
            ("data/0", &FOUR_F32),
        ],
    );
    assert_mentions(&open_err(&path), &["byteorder `big`"]);

    // A saved bare tensor, not a state dict.
    let mut p = PickleWriter::new();
    p.tensor("FloatStorage", "0", 4, 0, &[4], &[1]).op(b'.');
    let path = pt_with_pickle(dir.path(), &p.0, &[("data/0", &FOUR_F32)]);
    assert!(matches!(
        open_err(&path),
        CheckpointError::UnsupportedFormat { .. }
    ));

    // A broadcast view (stride 0) repeats storage elements.
    let pickle = PickleWriter::state_dict_with_one_tensor("FloatStorage", 4, 0, &[2, 4], &[0, 1]);
    let path = pt_with_pickle(dir.path(), &pickle, &[("data/0", &FOUR_F32)]);
    assert_mentions(&open_err(&path), &["broadcast"]);
}

#[test]
fn a_real_pt_with_its_pickle_replaced_by_a_malicious_one() {
    // The records of a real torch.save file, with `data.pkl` swapped for a GLOBAL
    // `builtins.exec`: the reader refuses before touching any storage.
    let dir = tempfile::tempdir().unwrap();
    let mut records = read_torch_zip(&fixtures().join("proprio_projector--10_checkpoint.pt"));
    let mut p = PickleWriter::new();
    p.global("builtins", "exec")
        .str("import os")
        .op(0x85)
        .op(b'R')
        .op(b'.');
    for (name, data) in &mut records {
        if name == "data.pkl" {
            *data = p.0.clone();
        }
    }
    let refs: Vec<(&str, &[u8])> = records
        .iter()
        .map(|(n, d)| (n.as_str(), d.as_slice()))
        .collect();
    let path = dir.path().join("evil.pt");
    write_torch_zip(&path, "evil", &refs);
    assert_mentions(&open_err(&path), &["builtins.exec", "evil/data.pkl"]);
}

/// Sets the declared sizes of the zip record `name` (local and central headers) to `size`.
fn patch_zip_record_size(bytes: &mut [u8], name: &str, size: u32) {
    let mut patched = 0;
    for (signature, name_len_at, sizes_at, name_at) in
        [(b"PK\x03\x04", 26, 18, 30), (b"PK\x01\x02", 28, 20, 46)]
    {
        let mut i = 0;
        while let Some(pos) = bytes[i..].windows(4).position(|w| w == signature) {
            let at = i + pos;
            let name_len =
                u16::from_le_bytes([bytes[at + name_len_at], bytes[at + name_len_at + 1]]) as usize;
            if bytes.get(at + name_at..at + name_at + name_len) == Some(name.as_bytes()) {
                bytes[at + sizes_at..at + sizes_at + 4].copy_from_slice(&size.to_le_bytes());
                bytes[at + sizes_at + 4..at + sizes_at + 8].copy_from_slice(&size.to_le_bytes());
                patched += 1;
            }
            i = at + 4;
        }
    }
    assert_eq!(patched, 2, "record {name} not found in both headers");
}

#[test]
fn stored_record_reaching_past_the_end_of_the_file() {
    let dir = tempfile::tempdir().unwrap();
    // A 255-element f64 storage (2040 bytes) whose record really holds 16 bytes but
    // whose zip headers claim 2040: the range would run past the end of the file.
    let pickle = PickleWriter::state_dict_with_one_tensor("DoubleStorage", 255, 0, &[2], &[1]);
    let path = pt_with_pickle(dir.path(), &pickle, &[("data/0", &FOUR_F32)]);
    let mut bytes = std::fs::read(&path).unwrap();
    patch_zip_record_size(&mut bytes, "crafted/data/0", 2040);
    std::fs::write(&path, &bytes).unwrap();
    let err = open_err(&path);
    assert!(
        matches!(&err, CheckpointError::DataOutOfRange { tensor, end, limit, .. }
            if tensor == "w" && *end > *limit && *limit == bytes.len() as u64),
        "{err}"
    );
    assert_mentions(&err, &["crafted.pt", "tensor `w`", "outside"]);
}
