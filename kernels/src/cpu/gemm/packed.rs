//! Weights packed once, at load, into the micro-panels of one microkernel.
//!
//! [`gemm`](super::gemm) packs the B operand on every call: it converts the stored dtype
//! and gathers kept rows or channels, which is what lets a pruned layer run without a copy
//! of its weights. A layer that always runs dense (π0.5's action expert, 10 Euler steps ×
//! its layers per action chunk at M = 50 rows) pays that packing on every call for few rows.
//! A [`PackedWeight`] holds the panels of [`BSource::Packed`](super::driver::BSource) in
//! f32 — for bf16/f16 checkpoints twice their stored size — or, for a context computing in
//! bf16, in bf16 pairs (the stored size), for the microkernel of the context it was packed
//! with, and refuses any other.

use super::driver::{self, BSource, Epilogue, Problem};
use super::epilogue::GateActivation;
use super::microkernel::MicroKernel;
use super::{check_gated, checked_area, WeightOperand};
use crate::cpu::Cpu;
use crate::error::check_len;
use crate::{Compute, Isa, KernelError, MatRef};

/// A dense or gated B operand packed for one ISA's microkernel.
#[derive(Clone, Debug)]
pub struct PackedWeight {
    isa: Isa,
    compute: Compute,
    k: usize,
    n: usize,
    panels: usize,
    gated: bool,
    data: Vec<f32>,
}

impl PackedWeight {
    /// Packs `w` (either storage form, with or without a kept list) for `cpu`'s ISA.
    pub fn pack(cpu: &Cpu, w: WeightOperand<'_>) -> Result<Self, KernelError> {
        const OP: &str = "PackedWeight::pack";
        let b = w.source(OP)?;
        let (k, n) = w.dims();
        Ok(Self::build(cpu, b, k, n, false))
    }

    /// Packs a gated MLP's `gate` and `up` (`C × K`, nn.Linear layout) for
    /// [`gated_mlp_packed`](super::gated::gated_mlp_packed), on the channels in
    /// `kept` (all when `None`).
    pub fn pack_gated(
        cpu: &Cpu,
        gate: MatRef<'_>,
        up: MatRef<'_>,
        kept: Option<&[u32]>,
    ) -> Result<Self, KernelError> {
        const OP: &str = "PackedWeight::pack_gated";
        let (k, c) = check_gated(OP, &[], 0, &gate, &up, kept)?;
        Ok(Self::build(
            cpu,
            BSource::Gated { gate, up, kept },
            k,
            c,
            true,
        ))
    }

    fn build(cpu: &Cpu, b: BSource<'_>, k: usize, n: usize, gated: bool) -> Self {
        let (data, panels) = driver::pack_all(MicroKernel::for_cpu(cpu), b, k, n, gated);
        Self {
            isa: cpu.isa(),
            compute: cpu.compute(),
            k,
            n,
            panels,
            gated,
            data,
        }
    }

    /// Columns X must have.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Columns Y will have (channels for a gated operand).
    pub fn n(&self) -> usize {
        self.n
    }

    /// The ISA whose microkernel it is packed for.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The compute precision whose microkernel it is packed for.
    pub fn compute(&self) -> Compute {
        self.compute
    }

    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }

    /// The driver's view, after checking that `cpu` runs the microkernel it was packed for
    /// and that it is (or is not) a gated operand.
    pub(crate) fn source(
        &self,
        op: &'static str,
        cpu: &Cpu,
        gated: bool,
    ) -> Result<BSource<'_>, KernelError> {
        if (cpu.isa(), cpu.compute()) != (self.isa, self.compute) {
            return Err(KernelError::Shape {
                op,
                detail: format!(
                    "weight packed for {} with {} compute, but the context runs {} with {}",
                    self.isa.name(),
                    self.compute,
                    cpu.isa().name(),
                    cpu.compute()
                ),
            });
        }
        if gated != self.gated {
            return Err(KernelError::Shape {
                op,
                detail: if self.gated {
                    "a gated (gate/up) packed weight used as a plain one".into()
                } else {
                    "a plain packed weight used as a gated (gate/up) one".into()
                },
            });
        }
        Ok(BSource::Packed {
            data: &self.data,
            panels: self.panels,
            gated,
        })
    }
}

/// `y[m × n] = x[m × k] · Wᵀ (+ bias)` with `W` packed at load; `bias` has `n` entries
/// (already in the packed column order). Same results as [`gemm`](super::gemm) on the
/// weight it was packed from.
pub fn gemm_packed(
    cpu: &Cpu,
    x: &[f32],
    m: usize,
    w: &PackedWeight,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    super::GemmProduct::packed("gemm_packed", cpu, x, m, w, bias, y)?.run(cpu);
    Ok(())
}

impl<'a> super::GemmProduct<'a> {
    /// The product [`gemm_packed`] computes on `cpu`, checked.
    pub fn packed(
        op: &'static str,
        cpu: &Cpu,
        x: &'a [f32],
        m: usize,
        w: &'a PackedWeight,
        bias: Option<&'a [f32]>,
        y: &'a mut [f32],
    ) -> Result<Self, KernelError> {
        let b = w.source(op, cpu, false)?;
        let bias = bias.map(|values| super::ProductBias {
            values,
            entries: w.n,
            kept: None,
        });
        Self::checked(op, x, m, (w.k, w.n), b, bias, y)
    }
}

/// The gated product on a packed gate/up operand (see `gated_mlp_packed`).
pub(crate) fn gated_problem<'a>(
    op: &'static str,
    cpu: &Cpu,
    x: &'a [f32],
    m: usize,
    w: &'a PackedWeight,
    act: GateActivation,
) -> Result<Problem<'a>, KernelError> {
    let b = w.source(op, cpu, true)?;
    check_len(op, "x", checked_area(op, m, w.k)?, x.len())?;
    Ok(Problem {
        x,
        m,
        k: w.k,
        b,
        ncols: w.n,
        epi: Epilogue::Gated { act },
    })
}
