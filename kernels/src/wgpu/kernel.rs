//! A WGSL compute kernel: its source and bindings ([`KernelSpec`], static), compiled once per
//! variant into a pipeline ([`Kernel`]), and dispatched into the current batch.
//!
//! Binding layout, the same for every kernel: `@binding(0)` is the dispatch's parameters
//! (a uniform struct of 32-bit scalars, at a dynamic offset in the batch's arena), then one
//! storage buffer per operand in [`KernelSpec::buffers`] order. A *variant* is WGSL text
//! prepended to the source (`const W_DTYPE = 1u;`), so a dtype or a mask is a constant the
//! compiler folds, not a branch per element.

use super::context::{Gpu, PARAM_SLOT};
use crate::KernelError;

/// How a kernel reads a storage operand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Access {
    Read,
    ReadWrite,
}

pub(crate) struct KernelSpec {
    pub(crate) name: &'static str,
    pub(crate) source: &'static str,
    pub(crate) buffers: &'static [Access],
}

pub(crate) struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    name: &'static str,
}

impl Kernel {
    pub(crate) fn compile(
        gpu: &Gpu,
        spec: &KernelSpec,
        variant: &str,
    ) -> Result<Kernel, KernelError> {
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: None,
            },
            count: None,
        }];
        for (i, access) in spec.buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *access == Access::Read,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = gpu
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(spec.name),
                entries: &entries,
            });
        let pipeline_layout = gpu
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(spec.name),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let source = format!("{variant}\n{}", spec.source);
        let module = gpu
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(spec.name),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        let pipeline = gpu
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(spec.name),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(KernelError::Gpu {
                op: spec.name,
                detail: format!("compiling the kernel ({variant:?}): {e}"),
            });
        }
        Ok(Kernel {
            pipeline,
            layout,
            name: spec.name,
        })
    }
}

/// Parameters of one dispatch: 32-bit scalars in the order of the kernel's `Params` struct.
#[derive(Default)]
pub(crate) struct Params(Vec<u32>);

impl Params {
    pub(crate) fn new() -> Params {
        Params(Vec::with_capacity(16))
    }

    pub(crate) fn u(mut self, v: usize) -> Result<Params, KernelError> {
        let v = u32::try_from(v).map_err(|_| KernelError::Gpu {
            op: "dispatch",
            detail: format!("{v} does not fit the kernels' 32-bit indices"),
        })?;
        self.0.push(v);
        Ok(self)
    }

    pub(crate) fn f(mut self, v: f32) -> Params {
        self.0.push(v.to_bits());
        self
    }

    fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.0)
    }
}

impl Gpu {
    /// Records one dispatch of `kernel` over `groups` workgroups, with `buffers` bound in
    /// the kernel's order.
    pub(crate) fn dispatch(
        &self,
        kernel: &Kernel,
        params: &Params,
        buffers: &[&wgpu::Buffer],
        groups: [u32; 3],
    ) -> Result<(), KernelError> {
        if params.bytes().len() > PARAM_SLOT {
            return Err(KernelError::Gpu {
                op: kernel.name,
                detail: format!("{} parameter bytes exceed a slot", params.bytes().len()),
            });
        }
        let max = self.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(KernelError::Gpu {
                op: kernel.name,
                detail: format!(
                    "a grid of {groups:?} workgroups exceeds the adapter's {max} per dimension"
                ),
            });
        }
        if groups.contains(&0) {
            return Ok(());
        }
        self.record(Some(params.bytes()), |encoder, arena, offset| {
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: arena,
                    offset: 0,
                    size: wgpu::BufferSize::new(PARAM_SLOT as u64),
                }),
            }];
            for (i, b) in buffers.iter().enumerate() {
                entries.push(wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: b.as_entire_binding(),
                });
            }
            let group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.name),
                layout: &kernel.layout,
                entries: &entries,
            });
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(kernel.name),
                timestamp_writes: None,
            });
            pass.set_pipeline(&kernel.pipeline);
            pass.set_bind_group(0, &group, &[offset]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        })
    }
}

/// Workgroups of `size` threads covering `n` items.
pub(crate) fn groups_for(n: usize, size: usize) -> u32 {
    n.div_ceil(size) as u32
}
