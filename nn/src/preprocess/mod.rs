//! Image preprocessing exactly as the original processors do it (`docs/architectures.md`): Pillow's
//! bicubic resize, torchvision's to-tensor + normalize, and the Prismatic channel stacking.

pub mod normalize;
pub mod pad_resize;
pub mod prismatic;
pub mod resize;

pub use normalize::to_tensor_normalized;
pub use pad_resize::resize_with_pad_signed;
pub use prismatic::PrismaticImageTransform;
pub use resize::resize_bicubic;

#[cfg(test)]
mod tests;
