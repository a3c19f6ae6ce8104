//! Shared helpers of the integration tests: fixture paths, observations, configs.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;
use ecovla_core::config::Config;
use ecovla_core::observation::Observation;
use ecovla_kernels::Device;

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The tiny release (`tools/make_cogact_fixture.py`).
pub fn release() -> PathBuf {
    fixtures().join("tiny-cogact")
}

/// The Llama-style tokenizer the release does not ship.
pub fn tokenizer() -> PathBuf {
    fixtures().join("tokenizer/tokenizer.json")
}

/// The statistics key the reference un-normalizes with.
pub const UNNORM_KEY: &str = "fractal20220817_data";

pub fn cpu() -> Device {
    Device::cpu(Some(2))
}

/// The portable kernels at 2 threads, for snapshots of rounded numbers (AVX2 and AVX-512
/// sum in different orders).
pub fn portable_cpu() -> Device {
    Device::cpu_with_isa(ecovla_kernels::Isa::Portable, Some(2))
        .expect("portable is always supported")
}

pub fn read_observation(path: &Path) -> Observation {
    ecovla_episode::read_observation(path).unwrap_or_else(|e| panic!("{e}"))
}

/// The `obs*.json` files of the fixtures, sorted.
pub fn observations() -> Vec<PathBuf> {
    let dir = fixtures().join("obs");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("obs") && n.ends_with(".json")
        })
        .collect();
    v.sort();
    v
}

/// The expected tensors of observation `stem` (`obs0` …).
pub fn expected(stem: &str) -> Checkpoint {
    Checkpoint::open(fixtures().join(format!("expected/tiny-cogact/{stem}.safetensors"))).unwrap()
}

/// A config for the release at `path` (`None`: the demo) with extra `[model]` lines and
/// further tables.
pub fn config(path: Option<&Path>, model_extra: &str, tables: &str) -> Config {
    let path_line = path
        .map(|p| {
            format!(
                "path = {:?}\ntokenizer = {:?}\nunnorm_key = {UNNORM_KEY:?}\n",
                p.display().to_string(),
                tokenizer().display().to_string()
            )
        })
        .unwrap_or_default();
    let text =
        format!("[model]\nadapter = \"cogact\"\n{path_line}seed = 7\n{model_extra}\n{tables}\n");
    Config::parse(&text, Path::new("/test.toml")).unwrap()
}
