//! Linear layers over checkpoint weights, in the two storage forms the sparse kernels read
//! (kernels/src/cpu/gemm): `[out, in]` as stored (rows can be kept), and `[in, out]`
//! transposed once at load (input channels can be kept).

use std::sync::Arc;

use ecovla_kernels::cpu::{
    gemm, gemm_packed, transpose, Cpu, OwnedMat, PackedWeight, WeightOperand,
};
use ecovla_kernels::{KernelError, MatRef};

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_kernels::tensor::Tensor;

/// Reads an optional f32 bias `[n]`.
fn load_bias(ckpt: &Checkpoint, name: &str, n: usize) -> Result<Vec<f32>, CheckpointError> {
    Ok(ckpt.get_with_shape(name, &[n])?.to_f32_vec())
}

/// `y = x·Wᵀ + b` with `W` as stored by `nn.Linear` (`[out, in]`, any float dtype, memory
/// mapped); output rows (channels) can be kept.
#[derive(Clone)]
pub struct Linear {
    weight: Tensor,
    out_features: usize,
    in_features: usize,
    bias: Option<Vec<f32>>,
    /// The weight packed once for dense calls ([`Linear::prepack`]).
    packed: Option<Arc<PackedWeight>>,
}

impl Linear {
    /// Loads `{prefix}.weight` (`[out, in]`) and, when `bias`, `{prefix}.bias`.
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        out_features: usize,
        in_features: usize,
        bias: bool,
    ) -> Result<Self, CheckpointError> {
        let name = format!("{prefix}.weight");
        ckpt.weight(&name, &[out_features, in_features])?;
        Ok(Self {
            weight: ckpt.get(&name)?.clone(),
            out_features,
            in_features,
            bias: if bias {
                Some(load_bias(ckpt, &format!("{prefix}.bias"), out_features)?)
            } else {
                None
            },
            packed: None,
        })
    }

    /// Packs the weight once for `cpu`'s microkernel (f32: twice a bf16 weight's size), so
    /// that dense calls on a context of that ISA skip packing; calls with kept rows still
    /// pack their rows. For layers that are never pruned (an action expert).
    pub fn prepack(&mut self, cpu: &Cpu) -> Result<(), KernelError> {
        let packed = PackedWeight::pack(cpu, WeightOperand::row_major(self.mat()))?;
        self.packed = Some(Arc::new(packed));
        Ok(())
    }

    pub fn out_features(&self) -> usize {
        self.out_features
    }

    pub fn in_features(&self) -> usize {
        self.in_features
    }

    /// The weight as the kernels read it.
    pub fn mat(&self) -> MatRef<'_> {
        let view = self
            .weight
            .weight_view()
            .expect("float dtype checked at load");
        MatRef {
            data: view,
            rows: self.out_features,
            cols: self.in_features,
        }
    }

    /// The weight tensor (stored dtype).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// `y[m × n'] = x[m × in] · W[kept]ᵀ + b[kept]`.
    pub fn forward(
        &self,
        cpu: &Cpu,
        x: &[f32],
        m: usize,
        kept_rows: Option<&[u32]>,
        y: &mut [f32],
    ) -> Result<(), KernelError> {
        if let (Some(p), None) = (&self.packed, kept_rows) {
            if p.isa() == cpu.isa() {
                return gemm_packed(cpu, x, m, p, self.bias.as_deref(), y);
            }
        }
        let op = WeightOperand::RowMajor {
            w: self.mat(),
            kept_rows,
        };
        // The kernel gathers the bias with the same kept rows.
        gemm(cpu, x, m, op, self.bias.as_deref(), y)
    }
}

/// `y = x·Wᵀ + b` with `W` stored transposed (`[in, out]`, made once at load in the stored
/// dtype) so the kept *input* channels are contiguous rows: the final projection of a
/// prunable block (down_proj, o_proj).
#[derive(Clone)]
pub struct TransposedLinear {
    weight_t: Arc<OwnedMat>,
    out_features: usize,
    in_features: usize,
    bias: Option<Vec<f32>>,
    /// `Wᵀ` packed once for dense calls ([`TransposedLinear::prepack`]).
    packed: Option<Arc<PackedWeight>>,
}

impl TransposedLinear {
    /// Loads `{prefix}.weight` (`[out, in]`), transposes it, and the bias when `bias`.
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        out_features: usize,
        in_features: usize,
        bias: bool,
    ) -> Result<Self, CheckpointError> {
        let name = format!("{prefix}.weight");
        let view = ckpt.weight(&name, &[out_features, in_features])?;
        let mat = MatRef {
            data: view,
            rows: out_features,
            cols: in_features,
        };
        let weight_t = transpose(mat).expect("shape checked against the checkpoint");
        Ok(Self {
            weight_t: Arc::new(weight_t),
            out_features,
            in_features,
            bias: if bias {
                Some(load_bias(ckpt, &format!("{prefix}.bias"), out_features)?)
            } else {
                None
            },
            packed: None,
        })
    }

    /// As [`Linear::prepack`]: dense calls (no kept channels) skip packing.
    pub fn prepack(&mut self, cpu: &Cpu) -> Result<(), KernelError> {
        let packed = PackedWeight::pack(cpu, WeightOperand::transposed(self.mat_t()))?;
        self.packed = Some(Arc::new(packed));
        Ok(())
    }

    pub fn out_features(&self) -> usize {
        self.out_features
    }

    pub fn in_features(&self) -> usize {
        self.in_features
    }

    /// `Wᵀ` as the kernels read it: `[in, out]`.
    pub fn mat_t(&self) -> MatRef<'_> {
        self.weight_t.as_mat()
    }

    /// `Wᵀ` converted to f32, `[in, out]` row-major (load-time statistics).
    pub fn weight_t_f32(&self) -> Vec<f32> {
        self.weight_t.as_mat().data.to_f32_vec()
    }

    /// `y[m × out] = x[m × in'] · W[:, kept]ᵀ + b`; `x` holds only the kept input channels,
    /// in list order.
    pub fn forward(
        &self,
        cpu: &Cpu,
        x: &[f32],
        m: usize,
        kept_cols: Option<&[u32]>,
        y: &mut [f32],
    ) -> Result<(), KernelError> {
        if let (Some(p), None) = (&self.packed, kept_cols) {
            if p.isa() == cpu.isa() {
                return gemm_packed(cpu, x, m, p, self.bias.as_deref(), y);
            }
        }
        let op = WeightOperand::Transposed {
            wt: self.mat_t(),
            kept_cols,
        };
        gemm(cpu, x, m, op, self.bias.as_deref(), y)
    }
}
