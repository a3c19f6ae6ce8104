//! The GPUs wgpu sees ([`AdapterEntry`]) and how one is chosen ([`AdapterRequest`]).

use serde::Serialize;

use crate::KernelError;

/// One adapter as `ecovla devices` lists it: what it is, which API reaches it, and the
/// limits and features the kernels depend on.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct AdapterEntry {
    pub name: String,
    /// `vulkan`, `metal`, `dx12`.
    pub backend: String,
    /// `discrete`, `integrated`, `virtual`, `cpu` (a software rasterizer such as lavapipe),
    /// `other`.
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub vendor_id: u32,
    pub device_id: u32,
    /// Largest storage buffer one binding may cover, in bytes: bounds the largest weight.
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroup_storage_size: u32,
    pub max_compute_invocations_per_workgroup: u32,
    /// Subgroup operations (the GEMM's subgroup path), with the subgroup sizes.
    pub subgroups: bool,
    pub subgroup_min_size: u32,
    pub subgroup_max_size: u32,
    /// `f16` arithmetic in shaders.
    pub shader_f16: bool,
    pub timestamp_query: bool,
}

impl AdapterEntry {
    pub(crate) fn new(adapter: &wgpu::Adapter) -> AdapterEntry {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let features = adapter.features();
        AdapterEntry {
            name: info.name,
            backend: info.backend.to_str().to_string(),
            device_type: match info.device_type {
                wgpu::DeviceType::DiscreteGpu => "discrete",
                wgpu::DeviceType::IntegratedGpu => "integrated",
                wgpu::DeviceType::VirtualGpu => "virtual",
                wgpu::DeviceType::Cpu => "cpu",
                wgpu::DeviceType::Other => "other",
            }
            .to_string(),
            driver: info.driver,
            driver_info: info.driver_info,
            vendor_id: info.vendor,
            device_id: info.device,
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            subgroups: features.contains(wgpu::Features::SUBGROUP),
            subgroup_min_size: info.subgroup_min_size,
            subgroup_max_size: info.subgroup_max_size,
            shader_f16: features.contains(wgpu::Features::SHADER_F16),
            timestamp_query: features.contains(wgpu::Features::TIMESTAMP_QUERY),
        }
    }

    /// One line: `llvmpipe (LLVM 15.0.6, 256 bits) — vulkan, cpu, driver llvmpipe`.
    pub fn summary(&self) -> String {
        let mut features = Vec::new();
        if self.subgroups {
            features.push(format!(
                "subgroups {}–{}",
                self.subgroup_min_size, self.subgroup_max_size
            ));
        }
        if self.shader_f16 {
            features.push("shader-f16".to_string());
        }
        format!(
            "{} — {}, {}, driver {} {}; storage binding ≤ {} MiB{}{}",
            self.name,
            self.backend,
            self.device_type,
            self.driver,
            self.driver_info,
            self.max_storage_buffer_binding_size >> 20,
            if features.is_empty() { "" } else { "; " },
            features.join(", ")
        )
    }
}

/// Which power class to prefer when several adapters match.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PowerPreference {
    /// Prefer a discrete GPU, then integrated, then anything else.
    #[default]
    High,
    /// Prefer an integrated GPU.
    Low,
}

/// How [`crate::Device::wgpu`] picks its adapter.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AdapterRequest {
    /// Only adapters whose name contains this (case-insensitive).
    pub name_contains: Option<String>,
    pub power: PowerPreference,
}

/// The native backends this build compiles in.
pub(crate) fn backends() -> wgpu::Backends {
    wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12
}

pub(crate) fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends();
    wgpu::Instance::new(desc)
}

/// Every adapter wgpu finds on this machine (an empty list where there is none: no Vulkan
/// loader, no driver).
pub fn adapters() -> Vec<AdapterEntry> {
    enumerate(&instance())
        .iter()
        .map(AdapterEntry::new)
        .collect()
}

pub(crate) fn enumerate(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance.enumerate_adapters(backends()))
}

fn rank(entry: &AdapterEntry, power: PowerPreference) -> u8 {
    match (power, entry.device_type.as_str()) {
        (PowerPreference::High, "discrete") | (PowerPreference::Low, "integrated") => 0,
        (PowerPreference::High, "integrated") | (PowerPreference::Low, "discrete") => 1,
        (_, "virtual") => 2,
        (_, "cpu") => 3,
        _ => 4,
    }
}

/// The adapter `request` asks for among `adapters`; the error lists what was found.
pub(crate) fn select(
    adapters: Vec<wgpu::Adapter>,
    request: &AdapterRequest,
) -> Result<wgpu::Adapter, KernelError> {
    let entries: Vec<AdapterEntry> = adapters.iter().map(AdapterEntry::new).collect();
    let wanted = request.name_contains.as_deref().map(str::to_lowercase);
    let best = entries
        .iter()
        .enumerate()
        .filter(|(_, e)| {
            wanted
                .as_deref()
                .is_none_or(|w| e.name.to_lowercase().contains(w))
        })
        .min_by_key(|(_, e)| rank(e, request.power))
        .map(|(i, _)| i);
    match best {
        Some(i) => Ok(adapters.into_iter().nth(i).expect("index of an entry")),
        None => Err(KernelError::NoAdapter {
            wanted: match &request.name_contains {
                Some(n) => format!("a wgpu adapter whose name contains {n:?}"),
                None => "a wgpu adapter (Vulkan, Metal or DX12)".to_string(),
            },
            found: if entries.is_empty() {
                "none (no Vulkan/Metal/DX12 driver answered; on Linux install a Vulkan \
                 driver, e.g. Debian's mesa-vulkan-drivers for the lavapipe software device)"
                    .to_string()
            } else {
                entries
                    .iter()
                    .map(|e| format!("{:?} ({}, {})", e.name, e.backend, e.device_type))
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        }),
    }
}
