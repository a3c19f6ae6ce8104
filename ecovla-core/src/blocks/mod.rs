//! Shared transformer building blocks (DESIGN §2): what two adapters share lives here, so
//! an adapter never depends on another adapter.

pub mod attention;
pub mod decoder;
pub mod layer_norm;
pub mod linear;
pub mod mlp;
pub mod prismatic;
pub mod siglip;
pub mod vit;

pub use attention::{AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace};
pub use decoder::{DecoderLayer, DecoderLayerConfig, LayerWorkspace, RmsGain};
pub use layer_norm::LayerNorm;
pub use linear::{Linear, TransposedLinear};
pub use mlp::GatedMlpBlock;
pub use prismatic::{PrismaticVision, PrismaticVisionConfig};
pub use siglip::{SiglipVision, SiglipVisionConfig};
pub use vit::{GeluKind, VitBlock, VitConfig, VitEncoder, VitWorkspace};

#[cfg(test)]
mod tests;
#[cfg(test)]
mod vision_tests;
