//! Shared building blocks of the VLA architectures: what two adapters share lives here, so an
//! adapter never depends on another adapter.
//!
//! - transformer parts over checkpoint weights: [`linear`], [`layer_norm`], the prunable
//!   [`attention`] and [`mlp`] halves, the Llama/Gemma [`decoder`] layer;
//! - [`vision`] towers: timm ViT / DINOv2, HF SigLIP, the Prismatic fused backbone;
//! - image [`preprocess`]ing exactly as the original processors do it.

pub mod attention;
pub mod decoder;
pub mod layer_norm;
pub mod linear;
pub mod mlp;
pub mod preprocess;
pub mod vision;

pub use attention::{AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace};
pub use decoder::{DecoderLayer, DecoderLayerConfig, LayerWorkspace, RmsGain};
pub use layer_norm::LayerNorm;
pub use linear::{Linear, TransposedLinear};
pub use mlp::GatedMlpBlock;
pub use vision::prismatic::{PrismaticVision, PrismaticVisionConfig};
pub use vision::siglip::{SiglipVision, SiglipVisionConfig};
pub use vision::vit::{GeluKind, VitBlock, VitConfig, VitEncoder, VitWorkspace};

#[cfg(test)]
mod tests;
