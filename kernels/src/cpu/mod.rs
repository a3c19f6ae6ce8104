//! CPU kernels: runtime SIMD dispatch through [`Cpu::isa`], threads through [`Cpu`]'s team.
//!
//! Every kernel takes a `&Cpu` so that the instruction set and the thread count are chosen
//! once, by whoever builds the context (the runtime from config, a test forcing each ISA).

pub mod activation;
pub mod attention;
mod context;
mod disjoint;
pub mod elementwise;
pub mod gemm;
mod info;
pub mod norm;
pub mod patch_embed;
pub mod reduce;
pub mod rope;
pub mod sampler;
pub mod softmax;
pub mod team;
pub mod testing;

pub use context::Cpu;
pub use gemm::{
    gated_mlp, gated_mlp_packed, gemm, gemm_packed, gemm_shared_input, mlp_block, transpose,
    GateActivation, GemmProduct, MlpWeights, OwnedMat, PackedWeight, WeightOperand,
};
pub use info::{CacheLevel, CpuInfo};
pub use team::Team;
