//! Shared helpers of the integration tests: fixture paths, observation files, configs.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use ecovla_core::config::Config;
use ecovla_core::observation::Observation;
use ecovla_kernels::Device;

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub fn cpu() -> Device {
    Device::cpu(Some(2))
}

/// The portable kernels at 2 threads: for snapshots of rounded numbers, which must not depend
/// on the SIMD path of the machine (AVX2 and AVX-512 sum in different orders, so a value near
/// a rounding boundary can flip its last digit).
pub fn portable_cpu() -> Device {
    Device::cpu_with_isa(ecovla_kernels::Isa::Portable, Some(2))
        .expect("portable is always supported")
}

/// An observation file of the fixtures (the format `ecovla forward --obs` reads).
pub fn read_observation(path: &Path) -> Observation {
    ecovla_episode::read_observation(path).unwrap_or_else(|e| panic!("{e}"))
}

/// The `obs*.json` files of a fixture directory, sorted.
pub fn observations(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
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

/// A config for the checkpoint at `path` (`None`: the demo) with `[pruning]` text.
pub fn config(path: Option<&Path>, pruning: &str) -> Config {
    let path_line = path
        .map(|p| format!("path = {:?}\n", p.display().to_string()))
        .unwrap_or_default();
    let text = format!("[model]\nadapter = \"openvla-oft\"\n{path_line}seed = 7\n{pruning}\n");
    Config::parse(&text, Path::new("/test.toml")).unwrap()
}
