//! Shared building blocks of the VLA architectures: what two adapters share lives here, so an
//! adapter never depends on another adapter.
//!
//! - transformer parts over checkpoint weights: [`linear`], [`layer_norm`], the prunable
//!   [`attention`] and [`mlp`] halves, the Llama/Gemma [`decoder`] layer, the whole
//!   [`llama`] (bidirectional or causal);
//! - [`vision`] towers: timm ViT / DINOv2, HF SigLIP, the Prismatic fused backbone;
//! - image [`preprocess`]ing exactly as the original processors do it;
//! - the OpenVLA family's prompt and dataset statistics ([`openvla`]);
//! - the checkpoint directory's small files and their errors ([`files`]), and parameters
//!   from a checkpoint ([`param`]).
//!
//! Everything computes through the device-neutral ops of `ecovla-kernels`, on the
//! `Device` it is given, and implements `Module` so a model is prepared for its device and
//! its prunable blocks are listed by walking it.

pub mod attention;
pub mod decoder;
pub mod demo;
pub mod files;
pub mod layer_norm;
pub mod linear;
pub mod llama;
pub mod mlp;
pub mod openvla;
pub mod param;
pub mod preprocess;
pub mod reuse;
pub mod sampling;
pub mod vision;

pub use attention::{
    AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace, QueryRows, WholeSequence,
};
pub use decoder::{
    keep_tokens, DecoderLayer, DecoderLayerConfig, LayerOutputs, LayerWorkspace, RmsGain,
};
pub use files::LoadError;
pub use layer_norm::LayerNorm;
pub use linear::{Linear, TransposedLinear};
pub use llama::{Attention, Llama, LlamaConfig, LlamaShape};
pub use mlp::GatedMlpBlock;
pub use vision::prismatic::{PrismaticVision, PrismaticVisionConfig, PrismaticWorkspace};
pub use vision::siglip::{SiglipVision, SiglipVisionConfig};
pub use vision::vit::{GeluKind, VitBlock, VitConfig, VitEncoder, VitWorkspace};

#[cfg(test)]
mod tests;
