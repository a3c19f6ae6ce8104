//! Vision towers: timm `VisionTransformer` (DINOv2, SigLIP as Prismatic reads them), HF
//! `SiglipVisionModel` (PaliGemma / π0.5), and the Prismatic fused DINOv2 + SigLIP backbone
//! with its projector.

pub mod prismatic;
pub mod siglip;
pub mod vit;

#[cfg(test)]
mod tests;
