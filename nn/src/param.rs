//! Parameters from a checkpoint: a named tensor, checked against the shape the model
//! expects (the checkpoint's error names the file, the tensor and both shapes), as a
//! [`Weight`] of the role the op that reads it needs.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::ModelError;
use ecovla_kernels::{Role, Tensor, Weight};

/// `name`, a float tensor of `shape`, as a weight of `role` (for
/// [`Role::LinearTransposed`], `shape` is the stored `[out, in]`).
pub fn load(
    ckpt: &Checkpoint,
    name: &str,
    shape: &[usize],
    role: Role,
) -> Result<Weight, ModelError> {
    ckpt.weight(name, shape)?;
    from_tensor(name, ckpt.get(name)?.clone(), role)
}

/// A tensor already in hand (a row range of a fused weight, a reshaped conv kernel) as a
/// weight of `role`.
pub fn from_tensor(name: &str, tensor: Tensor, role: Role) -> Result<Weight, ModelError> {
    let weight = match role {
        Role::Linear => Weight::linear(name, tensor),
        Role::LinearTransposed => Weight::linear_transposed(name, tensor),
        Role::Values => Weight::values(name, tensor),
        Role::Table => Weight::table(name, tensor),
    };
    weight.map_err(ModelError::kernel(format!("loading `{name}`")))
}
