//! Linear layers over checkpoint weights, in the two storage forms the sparse GEMM reads:
//! [`Linear`] keeps `[out, in]` as stored (output rows can be kept), [`TransposedLinear`]
//! holds `[in, out]`, transposed once at load, so kept *input* channels are contiguous rows
//! (the final projection of a prunable block: down_proj, o_proj).

use ecovla_checkpoint::Checkpoint;
use ecovla_core::model::{Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::{ops, Device, Indices, KernelError, Role, View, ViewMut, Weight};

use crate::param;

fn load_bias(
    ckpt: &Checkpoint,
    prefix: &str,
    n: usize,
    bias: bool,
) -> Result<Option<Weight>, ModelError> {
    bias.then(|| param::load(ckpt, &format!("{prefix}.bias"), &[n], Role::Values))
        .transpose()
}

/// `y = x·Wᵀ + b` with `W` as stored by `nn.Linear` (`[out, in]`, any float dtype, memory
/// mapped); output rows (channels) can be kept.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Weight,
    bias: Option<Weight>,
    out_features: usize,
    in_features: usize,
}

impl Linear {
    /// Loads `{prefix}.weight` (`[out, in]`) and, when `bias`, `{prefix}.bias`.
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        out_features: usize,
        in_features: usize,
        bias: bool,
    ) -> Result<Self, ModelError> {
        let name = format!("{prefix}.weight");
        Ok(Self {
            weight: param::load(ckpt, &name, &[out_features, in_features], Role::Linear)?,
            bias: load_bias(ckpt, prefix, out_features, bias)?,
            out_features,
            in_features,
        })
    }

    /// A patch-embedding convolution (stride = kernel = `patch`, RGB input) as the
    /// `[out, 3·patch²]` layer it is: `{prefix}.weight` (`[out, 3, patch, patch]`, read in
    /// its row-major order, so input feature `c·patch² + y·patch + x`) and `{prefix}.bias`.
    pub fn load_patch_embedding(
        ckpt: &Checkpoint,
        prefix: &str,
        out_features: usize,
        patch: usize,
    ) -> Result<Self, ModelError> {
        let name = format!("{prefix}.weight");
        ckpt.weight(&name, &[out_features, 3, patch, patch])?;
        let flat = ckpt
            .get(&name)?
            .reshape(vec![out_features, 3 * patch * patch])?;
        Ok(Self::from_weights(
            param::from_tensor(&name, flat, Role::Linear)?,
            load_bias(ckpt, prefix, out_features, true)?,
        ))
    }

    /// The three `d`-row thirds `[q | k | v]` of a fused `{prefix}.weight` (`[3d, d]`) and
    /// `{prefix}.bias` (`[3d]`), as timm's `Attention.qkv` stores them: zero-copy views of
    /// the stored tensors, so each projection is its own GEMM into a contiguous buffer.
    pub fn load_fused_qkv(
        ckpt: &Checkpoint,
        prefix: &str,
        d: usize,
    ) -> Result<[Self; 3], ModelError> {
        let (w_name, b_name) = (format!("{prefix}.weight"), format!("{prefix}.bias"));
        ckpt.weight(&w_name, &[3 * d, d])?;
        ckpt.weight(&b_name, &[3 * d])?;
        let (w, b) = (ckpt.get(&w_name)?, ckpt.get(&b_name)?);
        let third = |i: usize| -> Result<Self, ModelError> {
            let rows = i * d..(i + 1) * d;
            let wi = param::from_tensor(&w_name, w.narrow_rows(rows.clone())?, Role::Linear)?;
            let bi = param::from_tensor(&b_name, b.narrow_rows(rows)?, Role::Values)?;
            Ok(Self::from_weights(wi, Some(bi)))
        };
        Ok([third(0)?, third(1)?, third(2)?])
    }

    /// A layer from weights already in hand (`weight` a [`Role::Linear`] `[out, in]`).
    pub fn from_weights(weight: Weight, bias: Option<Weight>) -> Self {
        let (out_features, in_features) = weight.dims();
        Self {
            weight,
            bias,
            out_features,
            in_features,
        }
    }

    pub fn out_features(&self) -> usize {
        self.out_features
    }

    pub fn in_features(&self) -> usize {
        self.in_features
    }

    pub fn weight(&self) -> &Weight {
        &self.weight
    }

    /// The weight and the bias.
    pub fn weights(&self) -> (&Weight, Option<&Weight>) {
        (&self.weight, self.bias.as_ref())
    }

    /// `y[m × n'] = x[m × in] · W[kept]ᵀ + b[kept]`.
    pub fn forward(
        &self,
        device: &Device,
        x: View<'_>,
        kept_rows: Option<&Indices>,
        y: ViewMut<'_>,
    ) -> Result<(), KernelError> {
        ops::linear(device, x, &self.weight, self.bias.as_ref(), kept_rows, y)
    }
}

impl Module for Linear {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.weight.visit(v)?;
        self.bias.visit(v)
    }
}

/// `y = x·Wᵀ + b` with `W` stored transposed (`[in, out]`, made once at load in the stored
/// dtype) so that kept *input* channels are contiguous rows.
#[derive(Clone, Debug)]
pub struct TransposedLinear {
    weight_t: Weight,
    bias: Option<Weight>,
    out_features: usize,
    in_features: usize,
}

impl TransposedLinear {
    /// Loads `{prefix}.weight` (`[out, in]`), transposes it, and the bias when `bias`.
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        out_features: usize,
        in_features: usize,
        bias: bool,
    ) -> Result<Self, ModelError> {
        let name = format!("{prefix}.weight");
        Ok(Self {
            weight_t: param::load(
                ckpt,
                &name,
                &[out_features, in_features],
                Role::LinearTransposed,
            )?,
            bias: load_bias(ckpt, prefix, out_features, bias)?,
            out_features,
            in_features,
        })
    }

    pub fn out_features(&self) -> usize {
        self.out_features
    }

    pub fn in_features(&self) -> usize {
        self.in_features
    }

    /// `Wᵀ` converted to f32, `[in, out]` row-major (load-time statistics).
    pub fn weight_t_f32(&self) -> Result<Vec<f32>, ModelError> {
        Ok(self.weight_t.stored().to_f32_vec()?)
    }

    /// `y[m × out] = x[m × in'] · W[:, kept]ᵀ + b`; `x` holds only the kept input channels,
    /// in list order.
    pub fn forward(
        &self,
        device: &Device,
        x: View<'_>,
        kept_cols: Option<&Indices>,
        y: ViewMut<'_>,
    ) -> Result<(), KernelError> {
        ops::linear(device, x, &self.weight_t, self.bias.as_ref(), kept_cols, y)
    }
}

impl Module for TransposedLinear {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.weight_t.visit(v)?;
        self.bias.visit(v)
    }
}
