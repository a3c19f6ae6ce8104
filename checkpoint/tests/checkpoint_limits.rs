//! Crafted files that declare more than they hold, each against the limit that stops it:
//! the error names the file and the limit, and the load's peak memory stays small. Every
//! case runs in a child process (this test binary again, running [`child`]) whose peak
//! resident set (`VmHWM`) it reports, so the measurement is the load's alone.

mod checkpoint_support;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use checkpoint_support::{write_safetensors, write_torch_zip, PickleWriter};
use ecovla_checkpoint::{Checkpoint, LoadOptions};

/// The bound every crafted load must stay under: the test binary itself takes ~10 MiB.
const PEAK_RSS_BOUND_KIB: u64 = 96 << 10;
/// The memory cap the loads run with (the default is the physical memory).
const CAP: u64 = 32 << 20;

const CASE_ENV: &str = "ECOVLA_LIMIT_CASE";

fn peak_rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// Not a test on its own: loads the file `ECOVLA_LIMIT_CASE` names under the cap and prints
/// the error and its peak memory, for [`load_in_child`].
#[test]
#[ignore = "run by the limit tests, one process per crafted file"]
fn child() {
    let Some(path) = std::env::var_os(CASE_ENV) else {
        return;
    };
    let options = LoadOptions::default().memory_cap(CAP);
    match Checkpoint::open_with(Path::new(&path), &options) {
        Ok(c) => println!("LOADED {} tensors", c.len()),
        Err(e) => println!("ERROR {e}"),
    }
    println!("PEAK_RSS_KIB {}", peak_rss_kib());
}

/// Loads `path` in a child process: (what it said, its peak RSS in KiB).
fn load_in_child(path: &Path) -> (String, u64) {
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child", "--ignored", "--nocapture"])
        .env(CASE_ENV, path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "the child failed: {stdout}");
    let said = stdout
        .lines()
        .find(|l| l.starts_with("ERROR ") || l.starts_with("LOADED "))
        .unwrap_or_else(|| panic!("no result in {stdout}"))
        .to_string();
    let peak = stdout
        .lines()
        .find_map(|l| l.strip_prefix("PEAK_RSS_KIB "))
        .unwrap()
        .parse()
        .unwrap();
    (said, peak)
}

fn assert_refused(path: &Path, wanted: &[&str]) {
    let (said, peak) = load_in_child(path);
    assert!(said.starts_with("ERROR "), "{said}");
    let name = path.file_name().unwrap().to_string_lossy();
    assert!(said.contains(&*name), "the error names the file: {said}");
    for w in wanted {
        assert!(said.contains(w), "the error says `{w}`: {said}");
    }
    assert!(
        peak < PEAK_RSS_BOUND_KIB,
        "peak RSS {peak} KiB over the {PEAK_RSS_BOUND_KIB} KiB bound: {said}"
    );
}

/// A pickle int of any size below 2³¹ (BININT).
fn int(p: &mut PickleWriter, v: u32) {
    p.op(b'J');
    p.0.extend(v.to_le_bytes());
}

/// `{name_i: storage "0" viewed as size with stride}` for `count` names.
fn views_of_one_storage(numel: u32, count: usize, size: [u32; 2], stride: [u32; 2]) -> Vec<u8> {
    let mut p = PickleWriter::new();
    p.op(b'}').op(b'(');
    for i in 0..count {
        p.str(&format!("w{i}"));
        p.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
        p.op(b'(').str("storage").global("torch", "FloatStorage");
        p.str("0").str("cpu");
        int(&mut p, numel);
        p.op(b't').op(b'Q');
        int(&mut p, 0);
        p.op(b'(');
        int(&mut p, size[0]);
        int(&mut p, size[1]);
        p.op(b't').op(b'(');
        int(&mut p, stride[0]);
        int(&mut p, stride[1]);
        p.op(b't').op(0x89);
        p.global("collections", "OrderedDict").op(b')').op(b'R');
        p.op(b't').op(b'R');
    }
    p.op(b'u').op(b'.');
    p.0
}

fn crafted_pt(dir: &Path, name: &str, pickle: &[u8], records: &[(&str, &[u8])]) -> PathBuf {
    let path = dir.join(name);
    let mut all: Vec<(&str, &[u8])> = vec![("data.pkl", pickle), ("byteorder", b"little")];
    all.extend_from_slice(records);
    write_torch_zip(&path, "crafted", &all);
    path
}

#[test]
fn many_transposed_views_of_one_storage_stop_at_the_memory_cap() {
    // One 4 MiB storage, 64 transposed (non-contiguous) views of it: 256 MiB of copies.
    let dir = tempfile::tempdir().unwrap();
    let n = 1024u32;
    let storage = vec![0u8; (n * n * 4) as usize];
    let pickle = views_of_one_storage(n * n, 64, [n, n], [1, n]);
    let path = crafted_pt(dir.path(), "views.pt", &pickle, &[("data/0", &storage)]);
    assert_refused(
        &path,
        &[
            "row-major copy of `w",
            "33554432-byte cap",
            "ECOVLA_MEMORY_CAP",
        ],
    );
    // Contiguous views of the same storage are ranges of the map: they load, for free.
    let pickle = views_of_one_storage(n * n, 64, [n, n], [n, 1]);
    let path = crafted_pt(dir.path(), "ranges.pt", &pickle, &[("data/0", &storage)]);
    let (said, peak) = load_in_child(&path);
    assert_eq!(said, "LOADED 64 tensors");
    assert!(peak < PEAK_RSS_BOUND_KIB, "{peak} KiB");
}

#[test]
fn a_compressed_record_that_inflates_past_the_cap_is_refused_before_inflating() {
    // A deflated 256 MiB storage record of zeros: a few hundred KiB on disk.
    let dir = tempfile::tempdir().unwrap();
    let numel = 64u32 << 20;
    let pickle = views_of_one_storage(numel, 1, [numel, 1], [1, 1]);
    let path = dir.path().join("bomb.pt");
    let mut out = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let deflated = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(true);
    out.start_file("crafted/data.pkl", stored).unwrap();
    out.write_all(&pickle).unwrap();
    out.start_file("crafted/data/0", deflated).unwrap();
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..(numel as usize * 4) >> 20 {
        out.write_all(&zeros).unwrap();
    }
    out.finish().unwrap();
    assert!(std::fs::metadata(&path).unwrap().len() < 4 << 20);
    assert_refused(
        &path,
        &[
            "record crafted/data/0",
            "268435456 bytes",
            "33554432-byte cap",
        ],
    );
}

#[test]
fn a_safetensors_header_declaring_a_huge_tensor_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.safetensors");
    let tb = 1u64 << 40;
    write_safetensors(
        &path,
        &format!(
            r#"{{"w":{{"dtype":"F32","shape":[{tb}],"data_offsets":[0,{}]}}}}"#,
            4 * tb
        ),
        &[0u8; 64],
    );
    assert_refused(&path, &["`w`"]);
}

#[test]
fn dicts_nested_past_the_depth_bound_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let depth = 200;
    let mut p = PickleWriter::new();
    for _ in 0..depth {
        p.op(b'}').str("a");
    }
    p.op(b'}');
    for _ in 0..depth {
        p.op(b's');
    }
    p.op(b'.');
    let path = crafted_pt(dir.path(), "deep.pt", &p.0, &[]);
    assert_refused(&path, &["nested more than 64 deep"]);
}

#[test]
fn a_memo_reference_never_stored_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = PickleWriter::new();
    p.op(b'}').op(b'h').op(7).op(b'.');
    let path = crafted_pt(dir.path(), "memo.pt", &p.0, &[]);
    assert_refused(
        &path,
        &["memo entry 7 was never stored", "crafted/data.pkl"],
    );
}
