//! Model parameters on a device: [`Weight`] (one tensor of a checkpoint) and [`GateUp`] (a
//! gated MLP's gate and up projections, which the CPU can pack as one operand).
//!
//! A parameter is loaded once, as the checkpoint stores it (memory-mapped where possible, a
//! bf16 checkpoint stays bf16), and then **prepared** once for the device that runs it
//! ([`Param::prepare`]). What preparing means is the backend's business:
//!
//! | role | CPU, [`Packing::InPlace`] | CPU, [`Packing::Pack`] (and [`Packing::PackIfNoLarger`] where that is no larger) |
//! | --- | --- | --- |
//! | [`Role::Linear`], [`Role::LinearTransposed`] | read in place; kept rows / channels gathered while each call packs | packed once into the microkernel's f32 panels (twice a bf16 weight's size); calls with kept rows or channels still gather in place |
//! | [`Role::Values`] | converted to f32 once | the same |
//! | [`Role::Table`] | read in place; gathered rows converted per call | the same |
//!
//! The GPU backend uploads every parameter once: GEMM weights and tables in their stored
//! dtype (a bf16 weight stays 2 bytes an element in GPU memory), values as f32; both
//! packings mean the same there, since its kernels read the stored layout. An op refuses a
//! parameter that was not prepared for its device, naming it: a model that forgets a
//! parameter fails on the CPU already, not first on a GPU.

use std::sync::Arc;

use crate::cpu::gemm::microkernel::MicroKernel;
use crate::cpu::gemm::{transpose, PackedWeight, WeightOperand};
use crate::cpu::Cpu;
use crate::device::{Backend, Device};
use crate::tensor::Tensor;
use crate::wgpu::{Gpu, GpuWeight};
use crate::{FloatDType, KernelError, MatRef, WeightView};

/// How a backend may prepare a GEMM weight (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Packing {
    /// Read the weight as stored on every call: what a prunable layer needs, since each
    /// call gathers its kept rows or channels while packing.
    #[default]
    InPlace,
    /// Pack it once for the device's microkernel: for layers that always run dense and run
    /// many times per step (an action expert's Euler steps).
    Pack,
    /// [`Pack`](Packing::Pack) where the packed panels take no more memory than the stored
    /// weight (f32 weights on an f32 context; any weights on a context computing in bf16,
    /// whose panels are bf16 pairs), else [`InPlace`](Packing::InPlace): for layers that
    /// always run dense but once per step (vision towers, projectors). Packing spares them
    /// the per-call packing (2–3 % of OFT-mini's towers inside a step, in
    /// `docs/performance.md`), which is not worth doubling a bf16 checkpoint's footprint on
    /// an f32 context.
    PackIfNoLarger,
}

impl Packing {
    /// Whether `cpu` packs a weight stored as `stored`: for `PackIfNoLarger`, whether its
    /// microkernel's panels hold an element in no more bytes than the stored dtype.
    pub fn packs(self, stored: FloatDType, cpu: &Cpu) -> bool {
        match self {
            Packing::InPlace => false,
            Packing::Pack => true,
            Packing::PackIfNoLarger => {
                MicroKernel::for_cpu(cpu).packed_element_bytes() <= stored.size_bytes()
            }
        }
    }
}

/// How an op reads a [`Weight`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A GEMM operand as `nn.Linear` stores it, `[out, in]`; ops may keep output rows.
    Linear,
    /// A GEMM operand stored transposed, `[in, out]` (made when the weight is built, in
    /// the stored dtype), so kept *input* channels are contiguous rows: the final
    /// projection of a prunable block (down_proj, o_proj).
    LinearTransposed,
    /// Values an op reads as f32: biases, norm gains, scales, learned tokens, position
    /// embeddings.
    Values,
    /// A table whose rows are gathered by index (token embeddings), kept in its stored
    /// dtype.
    Table,
}

#[derive(Clone, Debug)]
enum CpuForm {
    InPlace,
    Packed(Arc<PackedWeight>),
    F32(Arc<[f32]>),
}

/// Something a model owns that must be prepared for its device before ops read it.
pub trait Param {
    /// The checkpoint tensor name(s), for errors.
    fn name(&self) -> &str;
    /// Prepares it for `device` (see the module docs).
    fn prepare(&mut self, device: &Device, packing: Packing) -> Result<(), KernelError>;
    /// Bytes the preparation holds beyond the stored tensor (packed panels, f32 copies).
    fn prepared_bytes(&self) -> usize;
}

/// One parameter: its name, its role, the tensor as stored, and its preparation.
#[derive(Clone)]
pub struct Weight {
    name: Arc<str>,
    role: Role,
    stored: Tensor,
    cpu: Option<CpuForm>,
    gpu: Option<GpuWeight>,
}

impl std::fmt::Debug for Weight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weight")
            .field("name", &self.name)
            .field("role", &self.role)
            .field("shape", &self.stored.shape())
            .field("dtype", &self.stored.dtype())
            .field("prepared", &(self.cpu.is_some() || self.gpu.is_some()))
            .finish()
    }
}

fn operand_error(name: &str, detail: String) -> KernelError {
    KernelError::Weight {
        name: name.to_string(),
        detail,
    }
}

fn float_2d(name: &str, t: &Tensor, what: &str) -> Result<(usize, usize), KernelError> {
    if t.dtype().to_float().is_none() {
        return Err(operand_error(
            name,
            format!("dtype {} (a {what} needs F32, BF16 or F16)", t.dtype()),
        ));
    }
    match *t.shape() {
        [rows, cols] => Ok((rows, cols)),
        ref s => Err(operand_error(
            name,
            format!("shape {s:?} (a {what} is a matrix)"),
        )),
    }
}

impl Weight {
    /// A GEMM weight `[out, in]` as `nn.Linear` stores it.
    pub fn linear(name: impl Into<String>, stored: Tensor) -> Result<Weight, KernelError> {
        let name = name.into();
        float_2d(&name, &stored, "linear weight")?;
        Ok(Self::new(name, Role::Linear, stored))
    }

    /// The final projection of a prunable block: `stored` is `[out, in]` as `nn.Linear`
    /// stores it; it is transposed once here into an owned `[in, out]` copy of the same
    /// dtype (see [`Role::LinearTransposed`]).
    pub fn linear_transposed(
        name: impl Into<String>,
        stored: Tensor,
    ) -> Result<Weight, KernelError> {
        let name = name.into();
        let (rows, cols) = float_2d(&name, &stored, "linear weight")?;
        let view = stored.weight_view()?;
        let t = transpose(MatRef::new(view, rows, cols)?)?;
        let tensor = Tensor::from_bytes(vec![cols, rows], t.dtype.into(), t.bytes)?;
        Ok(Self::new(name, Role::LinearTransposed, tensor))
    }

    /// Values an op reads as f32 (any shape, any float dtype).
    pub fn values(name: impl Into<String>, stored: Tensor) -> Result<Weight, KernelError> {
        let name = name.into();
        if !stored.dtype().is_float() {
            return Err(operand_error(
                &name,
                format!("dtype {} (needs a float dtype)", stored.dtype()),
            ));
        }
        Ok(Self::new(name, Role::Values, stored))
    }

    /// A row-gathered table `[rows, cols]` (token embeddings).
    pub fn table(name: impl Into<String>, stored: Tensor) -> Result<Weight, KernelError> {
        let name = name.into();
        float_2d(&name, &stored, "table")?;
        Ok(Self::new(name, Role::Table, stored))
    }

    fn new(name: String, role: Role, stored: Tensor) -> Weight {
        Weight {
            name: name.into(),
            role,
            stored,
            cpu: None,
            gpu: None,
        }
    }

    pub fn role(&self) -> Role {
        self.role
    }

    /// The tensor as stored (for [`Role::LinearTransposed`], the transposed copy).
    pub fn stored(&self) -> &Tensor {
        &self.stored
    }

    pub fn shape(&self) -> &[usize] {
        self.stored.shape()
    }

    /// Elements.
    pub fn numel(&self) -> usize {
        self.stored.numel()
    }

    /// `(rows, cols)` of a matrix weight as stored (`[out, in]` for [`Role::Linear`],
    /// `[in, out]` for [`Role::LinearTransposed`]); `(1, n)` for a vector.
    pub fn dims(&self) -> (usize, usize) {
        match *self.stored.shape() {
            [r, c] => (r, c),
            _ => (1, self.stored.numel()),
        }
    }

    /// Whether ops on `device` can read it.
    pub fn is_prepared_for(&self, device: &Device) -> bool {
        match device.backend() {
            Backend::Cpu(_) => self.cpu.is_some(),
            Backend::Wgpu(g) => self.gpu.as_ref().is_some_and(|w| Arc::ptr_eq(&w.gpu, g)),
        }
    }

    /// The parameter in `gpu`'s memory (prepared for it).
    pub(crate) fn gpu_form(
        &self,
        gpu: &Arc<Gpu>,
        op: &'static str,
    ) -> Result<&GpuWeight, KernelError> {
        match &self.gpu {
            Some(w) if Arc::ptr_eq(&w.gpu, gpu) => Ok(w),
            _ => Err(KernelError::NotPrepared {
                op,
                name: self.name.to_string(),
                device: format!("wgpu ({})", gpu.entry.name),
            }),
        }
    }

    fn cpu_form(&self, op: &'static str) -> Result<&CpuForm, KernelError> {
        self.cpu.as_ref().ok_or_else(|| KernelError::NotPrepared {
            op,
            name: self.name.to_string(),
            device: "cpu".into(),
        })
    }

    /// The stored matrix as the CPU kernels read it (prepared for the CPU).
    pub(crate) fn cpu_mat(&self, op: &'static str) -> Result<MatRef<'_>, KernelError> {
        self.cpu_form(op)?;
        let (rows, cols) = self.dims();
        MatRef::new(self.stored.weight_view()?, rows, cols)
    }

    /// Whether ops on `device` read this weight from panels packed once, so that a call
    /// packs none of it: prepared with a packing that packed it, for the device's ISA.
    /// False on a GPU, which reads the weight as uploaded.
    pub fn packed_for(&self, device: &Device) -> bool {
        device
            .as_cpu()
            .is_some_and(|cpu| self.cpu_packed(cpu).is_some())
    }

    /// The packed panels, when it was packed for the CPU and for `cpu`'s ISA (a context of
    /// another ISA reads the stored weight).
    pub(crate) fn cpu_packed(&self, cpu: &Cpu) -> Option<&PackedWeight> {
        match &self.cpu {
            Some(CpuForm::Packed(p)) if p.isa() == cpu.isa() => Some(p),
            _ => None,
        }
    }

    /// The values as f32 ([`Role::Values`], prepared for the CPU).
    pub(crate) fn cpu_f32(&self, op: &'static str) -> Result<&[f32], KernelError> {
        match self.cpu_form(op)? {
            CpuForm::F32(v) => Ok(v),
            _ => Err(operand_error(
                &self.name,
                format!(
                    "{op} reads it as values, but it is a {:?} weight",
                    self.role
                ),
            )),
        }
    }

    /// The values as f32 in `gpu`'s memory ([`Role::Values`], prepared for it): the GPU
    /// form of [`Weight::cpu_f32`].
    pub(crate) fn gpu_values(
        &self,
        gpu: &Arc<Gpu>,
        op: &'static str,
    ) -> Result<&GpuWeight, KernelError> {
        let w = self.gpu_form(gpu, op)?;
        if self.role != Role::Values {
            return Err(operand_error(
                &self.name,
                format!(
                    "{op} reads it as values, but it is a {:?} weight",
                    self.role
                ),
            ));
        }
        Ok(w)
    }

    /// The stored elements in their dtype (prepared for the CPU).
    pub(crate) fn cpu_view(&self, op: &'static str) -> Result<WeightView<'_>, KernelError> {
        match self.cpu_form(op)? {
            CpuForm::F32(v) => Ok(WeightView::from_f32(v)),
            _ => Ok(self.stored.weight_view()?),
        }
    }

    /// The stored dtype.
    pub fn dtype(&self) -> FloatDType {
        self.stored.dtype().to_float().unwrap_or(FloatDType::F32)
    }
}

impl Param for Weight {
    fn name(&self) -> &str {
        &self.name
    }

    fn prepare(&mut self, device: &Device, packing: Packing) -> Result<(), KernelError> {
        let form = match device.backend() {
            Backend::Wgpu(g) => {
                let w = match self.role {
                    Role::Values => {
                        let v = self.stored.to_f32_vec()?;
                        GpuWeight::upload(g, &self.name, bytemuck::cast_slice(&v), FloatDType::F32)?
                    }
                    _ => GpuWeight::upload(g, &self.name, self.stored.bytes()?, self.dtype())?,
                };
                self.gpu = Some(w);
                return Ok(());
            }
            Backend::Cpu(c) => match (self.role, packing.packs(self.dtype(), &c.cpu)) {
                (Role::Values, _) => CpuForm::F32(self.stored.to_f32_vec()?.into()),
                (Role::Table, _) | (_, false) => CpuForm::InPlace,
                (Role::Linear, true) => {
                    let (rows, cols) = self.dims();
                    let w = MatRef::new(self.stored.weight_view()?, rows, cols)?;
                    let p = PackedWeight::pack(&c.cpu, WeightOperand::row_major(w))?;
                    CpuForm::Packed(Arc::new(p))
                }
                (Role::LinearTransposed, true) => {
                    let (rows, cols) = self.dims();
                    let wt = MatRef::new(self.stored.weight_view()?, rows, cols)?;
                    let p = PackedWeight::pack(&c.cpu, WeightOperand::transposed(wt))?;
                    CpuForm::Packed(Arc::new(p))
                }
            },
        };
        self.cpu = Some(form);
        Ok(())
    }

    /// (GPU memory is not counted: it is the device's, not the process's.)
    fn prepared_bytes(&self) -> usize {
        match &self.cpu {
            None | Some(CpuForm::InPlace) => 0,
            Some(CpuForm::Packed(p)) => p.size_bytes(),
            Some(CpuForm::F32(v)) => 4 * v.len(),
        }
    }
}

/// The gate and up projections of a gated MLP (`[C, D]` each, `nn.Linear` layout), which a
/// fused gated-MLP op reads together; packing packs them as one interleaved operand.
#[derive(Clone, Debug)]
pub struct GateUp {
    gate: Weight,
    up: Weight,
    name: Arc<str>,
    packed: Option<Arc<PackedWeight>>,
}

impl GateUp {
    /// Two [`Role::Linear`] weights of one shape.
    pub fn new(gate: Weight, up: Weight) -> Result<GateUp, KernelError> {
        let name: Arc<str> = format!("{} + {}", gate.name, up.name).into();
        if gate.role != Role::Linear || up.role != Role::Linear || gate.dims() != up.dims() {
            return Err(operand_error(
                &name,
                format!(
                    "gate and up must be linear weights of one shape, found {:?} {:?} and {:?} {:?}",
                    gate.role,
                    gate.shape(),
                    up.role,
                    up.shape()
                ),
            ));
        }
        Ok(GateUp {
            gate,
            up,
            name,
            packed: None,
        })
    }

    pub fn gate(&self) -> &Weight {
        &self.gate
    }

    pub fn up(&self) -> &Weight {
        &self.up
    }

    /// `(channels, in_features)`.
    pub fn dims(&self) -> (usize, usize) {
        self.gate.dims()
    }

    /// The interleaved packed panels, when packed for `cpu`'s ISA (see
    /// [`Weight::cpu_packed`]).
    pub(crate) fn cpu_packed(&self, cpu: &Cpu) -> Option<&PackedWeight> {
        self.packed.as_deref().filter(|p| p.isa() == cpu.isa())
    }
}

impl Param for GateUp {
    fn name(&self) -> &str {
        &self.name
    }

    fn prepare(&mut self, device: &Device, packing: Packing) -> Result<(), KernelError> {
        self.gate.prepare(device, Packing::InPlace)?;
        self.up.prepare(device, Packing::InPlace)?;
        self.packed = match device.backend() {
            Backend::Cpu(c) if packing.packs(self.gate.dtype(), &c.cpu) => {
                let (gate, up) = (
                    self.gate.cpu_mat("GateUp::prepare")?,
                    self.up.cpu_mat("GateUp::prepare")?,
                );
                Some(Arc::new(PackedWeight::pack_gated(&c.cpu, gate, up, None)?))
            }
            Backend::Cpu(_) | Backend::Wgpu(_) => None,
        };
        Ok(())
    }

    fn prepared_bytes(&self) -> usize {
        self.packed.as_ref().map_or(0, |p| p.size_bytes())
    }
}
