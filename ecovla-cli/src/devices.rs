//! `ecovla devices`: what this build can compute on — the CPU, named as `lscpu` names it so
//! that benchmark figures can quote it, and every GPU adapter wgpu finds (name, backend,
//! driver, the limits and features the kernels use).

use std::path::PathBuf;

use ecovla_core::config::IsaKind;
use ecovla_kernels::cpu::{Cpu, CpuInfo};
use ecovla_kernels::wgpu::{adapters, AdapterEntry};
use ecovla_kernels::{Compute, Isa};
use serde::Serialize;

#[derive(clap::Args, Debug)]
pub struct DevicesArgs {
    /// Worker threads the kernels would use (default: ECOVLA_THREADS, else one per logical
    /// CPU).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Also write the list as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// The CPU as the kernels see it: [`CpuInfo`], the instruction set and worker threads the
/// kernels run with, and the `[model] compute` precisions this CPU can run.
#[derive(Serialize, Debug, Clone)]
pub struct CpuEntry {
    #[serde(flatten)]
    info: CpuInfo,
    isa: String,
    threads: usize,
    /// The `[model] isa` values this CPU runs, best first (`auto` picks the first).
    isas: Vec<&'static str>,
    compute: Vec<&'static str>,
}

impl CpuEntry {
    pub fn new(info: &CpuInfo, cpu: &Cpu) -> Self {
        Self {
            info: info.clone(),
            isa: cpu.isa().to_string(),
            threads: cpu.threads(),
            isas: isa_settings(),
            compute: Compute::available()
                .into_iter()
                .map(Compute::name)
                .collect(),
        }
    }
}

#[derive(Serialize)]
struct Devices {
    cpu: CpuEntry,
    /// What `device = "wgpu"` can open, in the order wgpu lists them.
    gpus: Vec<AdapterEntry>,
}

/// The `[model] isa` values this CPU runs, best first.
fn isa_settings() -> Vec<&'static str> {
    Isa::available()
        .into_iter()
        .rev()
        .map(|isa| IsaKind::forcing(isa).name())
        .collect()
}

pub fn run(args: &DevicesArgs) -> anyhow::Result<()> {
    let info = CpuInfo::detect();
    let cpu = Cpu::new(args.threads);
    println!("cpu: {}", info.summary());
    println!(
        "     kernels run {} on {} thread(s)",
        cpu.isa(),
        cpu.threads()
    );
    println!(
        "     [model] isa: auto ({}), {}",
        Isa::detect(),
        isa_settings().join(", ")
    );
    let missing = Compute::Bf16.missing_features();
    println!(
        "     [model] compute: f32{}",
        if missing.is_empty() {
            ", bf16 (AVX-512-BF16 vdpbf16ps)".to_string()
        } else {
            format!("; not bf16 (no {})", missing.join(", "))
        }
    );
    let gpus = adapters();
    if gpus.is_empty() {
        println!("wgpu: no adapter (no Vulkan, Metal or DX12 driver answered)");
    }
    for (i, g) in gpus.iter().enumerate() {
        println!("wgpu {i}: {}", g.summary());
    }
    if let Some(path) = &args.json {
        let devices = Devices {
            cpu: CpuEntry::new(&info, &cpu),
            gpus,
        };
        let text = serde_json::to_string_pretty(&devices)?;
        std::fs::write(path, text + "\n")
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_json_names_the_cpu_its_features_and_the_kernels_isa() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("devices.json");
        run(&DevicesArgs {
            threads: Some(2),
            json: Some(path.clone()),
        })
        .unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let cpu = &v["cpu"];
        assert!(!cpu["model_name"].as_str().unwrap().is_empty());
        assert_eq!(cpu["threads"], 2);
        assert_eq!(cpu["isa"], ecovla_kernels::Isa::detect().name());
        assert!(cpu["features"].is_array());
        // Every listed setting opens where it is listed, best first, ending with portable.
        let isas: Vec<&str> = cpu["isas"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap())
            .collect();
        assert_eq!(isas.last(), Some(&"portable"), "{isas:?}");
        assert_eq!(
            isas[0],
            IsaKind::forcing(ecovla_kernels::Isa::detect()).name()
        );
        let compute: Vec<&str> = cpu["compute"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap())
            .collect();
        let bf16 = cpu["features"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f == "avx512bf16");
        assert_eq!(
            compute,
            if bf16 {
                vec!["f32", "bf16"]
            } else {
                vec!["f32"]
            }
        );
        // Every adapter wgpu sees, each with the fields the kernels depend on.
        let gpus = v["gpus"].as_array().unwrap();
        assert_eq!(gpus.len(), adapters().len());
        for g in gpus {
            for key in [
                "name",
                "backend",
                "driver",
                "max_storage_buffer_binding_size",
                "subgroups",
                "shader_f16",
            ] {
                assert!(!g[key].is_null(), "{key} in {g}");
            }
        }
        for c in cpu["caches"].as_array().unwrap() {
            for key in ["level", "kind", "size_bytes", "shared_by"] {
                assert!(!c[key].is_null(), "{key} in {c}");
            }
        }
    }
}
