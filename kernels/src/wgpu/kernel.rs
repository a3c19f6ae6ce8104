//! A WGSL compute kernel: its source and bindings ([`KernelSpec`], static), compiled once per
//! variant into a pipeline ([`Kernel`]), and dispatched into the current batch.
//!
//! Binding layout, the same for every kernel: `@binding(0)` is the dispatch's parameters
//! (a uniform struct of 32-bit scalars, at a dynamic offset in the batch's arena), then one
//! storage buffer per operand in [`KernelSpec::buffers`] order. A *variant* is WGSL text
//! prepended to the source (`const W_DTYPE = 1u;`), so a dtype or a mask is a constant the
//! compiler folds, not a branch per element.

use crate::KernelError;

/// Bytes of one dispatch's parameter slot (the uniform-offset alignment every adapter
/// accepts).
pub(crate) const PARAM_SLOT: usize = 256;

/// How a kernel reads a storage operand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Access {
    Read,
    ReadWrite,
}

/// The stored-dtype decoding every kernel may call (`shaders/stored.wgsl`), prepended to
/// each source.
const STORED: &str = include_str!("shaders/stored.wgsl");

pub(crate) struct KernelSpec {
    pub(crate) name: &'static str,
    pub(crate) source: &'static str,
    pub(crate) buffers: &'static [Access],
}

pub(crate) struct Kernel {
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) layout: wgpu::BindGroupLayout,
    pub(crate) name: &'static str,
}

impl Kernel {
    pub(crate) fn compile(
        device: &wgpu::Device,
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
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(spec.name),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(spec.name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let source = format!("{variant}\n{STORED}\n{}", spec.source);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(spec.name),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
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

    pub(crate) fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.0)
    }
}

/// Workgroups of `size` threads covering `n` items.
pub(crate) fn groups_for(n: usize, size: usize) -> u32 {
    n.div_ceil(size) as u32
}
