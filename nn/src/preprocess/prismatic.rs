//! The Prismatic "resize-naive" image transform of the fused DINO+SigLIP backbone
//! (`docs/architectures.md#prismatic-vision`): Pillow bicubic resize to `size × size` (the center crop
//! that follows is then a no-op), to-tensor, and two normalized copies channel-stacked as
//! `[dino (3), siglip (3)]`. Several images stack per image: `[img0: dino, siglip, img1: …]`
//! (OFT concatenates the wrist image's 6 channels after the primary's).

use serde_json::Value;

use super::normalize::to_tensor_normalized;
use super::resize::resize_bicubic;
use ecovla_core::model::ModelError;
use ecovla_core::observation::RgbImage;

/// Resize target and the two normalizations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrismaticImageTransform {
    pub size: usize,
    pub dino_mean: [f32; 3],
    pub dino_std: [f32; 3],
    pub siglip_mean: [f32; 3],
    pub siglip_std: [f32; 3],
}

fn invalid(what: &str, expected: &str, found: impl std::fmt::Display) -> ModelError {
    ModelError::Input {
        what: format!("preprocessor_config.json: {what}"),
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

fn unsupported(what: &str, detail: impl Into<String>) -> ModelError {
    ModelError::Unsupported {
        what: format!("preprocessor_config.json: {what}"),
        detail: detail.into(),
    }
}

/// Three numbers.
fn triple(v: &Value, what: &str) -> Result<[f32; 3], ModelError> {
    let bad = || invalid(what, "three numbers", v);
    let a = v.as_array().filter(|a| a.len() == 3).ok_or_else(bad)?;
    let mut out = [0.0f32; 3];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64().ok_or_else(bad)? as f32;
    }
    Ok(out)
}

/// A square size given as `n` or `[n, n]`.
fn square_size(v: &Value, what: &str) -> Result<usize, ModelError> {
    let dims: Option<Vec<u64>> = match v {
        Value::Number(n) => n.as_u64().map(|n| vec![n]),
        Value::Array(a) => a.iter().map(Value::as_u64).collect(),
        _ => None,
    };
    match dims.as_deref() {
        Some([n]) => Ok(*n as usize),
        Some([h, w]) if h == w => Ok(*h as usize),
        _ => Err(invalid(what, "a square size (n or [n, n])", v)),
    }
}

impl PrismaticImageTransform {
    /// Full-precision timm constants (native Prismatic, e.g. CogACT;
    /// `docs/architectures.md#prismatic-vision`): DINO ImageNet mean/std, SigLIP 0.5/0.5.
    pub fn full_precision(size: usize) -> Self {
        Self {
            size,
            dino_mean: [0.485, 0.456, 0.406],
            dino_std: [0.229, 0.224, 0.225],
            siglip_mean: [0.5; 3],
            siglip_std: [0.5; 3],
        }
    }

    /// Reads an HF `preprocessor_config.json` (PrismaticImageProcessor). The normalization
    /// comes from `tvf_normalize_params` — the stored, bf16-rounded values that override
    /// `means`/`stds` (`docs/architectures.md#prismatic-vision`). The size comes from
    /// `tvf_resize_params[i].size`, else `input_sizes[i]`, else 224. Letterboxing, a crop
    /// other than the resize size, an interpolation other than bicubic, or a non-fused
    /// backbone are refused.
    pub fn from_preprocessor_config(json: &Value) -> Result<Self, ModelError> {
        if json.get("use_fused_vision_backbone") == Some(&Value::Bool(false)) {
            return Err(unsupported(
                "use_fused_vision_backbone",
                "only the fused DINO+SigLIP backbone is implemented",
            ));
        }
        if let Some(s) = json.get("image_resize_strategy").and_then(Value::as_str) {
            if s != "resize-naive" {
                return Err(unsupported(
                    "image_resize_strategy",
                    format!("`{s}` (only `resize-naive` is implemented)"),
                ));
            }
        }
        if json.get("tvf_do_letterbox") == Some(&Value::Bool(true)) {
            return Err(unsupported("tvf_do_letterbox", "letterbox padding"));
        }
        let norm = json
            .get("tvf_normalize_params")
            .and_then(Value::as_array)
            .filter(|a| a.len() == 2)
            .ok_or_else(|| {
                invalid(
                    "tvf_normalize_params",
                    "two {mean, std} entries (DINO, SigLIP)",
                    json.get("tvf_normalize_params").unwrap_or(&Value::Null),
                )
            })?;
        let field = |i: usize, key: &str| -> Result<[f32; 3], ModelError> {
            let what = format!("tvf_normalize_params[{i}].{key}");
            triple(norm[i].get(key).unwrap_or(&Value::Null), &what)
        };

        let mut sizes = Vec::new();
        for i in 0..2 {
            let resize = json.get("tvf_resize_params").and_then(|r| r.get(i));
            if let Some(interp) = resize.and_then(|r| r.get("interpolation")) {
                // torchvision InterpolationMode.BICUBIC is serialized as 3 (or its name).
                if !(interp.as_u64() == Some(3) || interp.as_str() == Some("bicubic")) {
                    return Err(unsupported(
                        &format!("tvf_resize_params[{i}].interpolation"),
                        format!("{interp} (only bicubic is implemented)"),
                    ));
                }
            }
            let size = if let Some(s) = resize.and_then(|r| r.get("size")) {
                square_size(s, &format!("tvf_resize_params[{i}].size"))?
            } else if let Some(s) = json.get("input_sizes").and_then(|s| s.get(i)) {
                let hw = s
                    .as_array()
                    .map(|a| Value::Array(a.iter().skip(1).cloned().collect()));
                square_size(&hw.unwrap_or(Value::Null), &format!("input_sizes[{i}]"))?
            } else {
                224
            };
            if let Some(crop) = json
                .get("tvf_crop_params")
                .and_then(|c| c.get(i))
                .and_then(|c| c.get("output_size"))
            {
                let what = format!("tvf_crop_params[{i}].output_size");
                let c = square_size(crop, &what)?;
                if c != size {
                    return Err(unsupported(
                        &what,
                        format!("a {c}px center crop of a {size}px resize"),
                    ));
                }
            }
            sizes.push(size);
        }
        if sizes[0] != sizes[1] || sizes[0] == 0 {
            return Err(invalid(
                "image sizes",
                "one positive size for both backbones",
                format!("{sizes:?}"),
            ));
        }
        Ok(Self {
            size: sizes[0],
            dino_mean: field(0, "mean")?,
            dino_std: field(0, "std")?,
            siglip_mean: field(1, "mean")?,
            siglip_std: field(1, "std")?,
        })
    }

    /// Values per image: `6 × size × size`.
    pub fn values_per_image(&self) -> usize {
        6 * self.size * self.size
    }

    /// Writes one image's `[dino (3), siglip (3)] × size × size` into `out`
    /// (`values_per_image()` values; panics otherwise).
    pub fn apply(&self, img: &RgbImage, out: &mut [f32]) {
        self.apply_resized(img, out);
    }

    /// [`PrismaticImageTransform::apply`], returning the resized image.
    fn apply_resized(&self, img: &RgbImage, out: &mut [f32]) -> RgbImage {
        assert_eq!(
            out.len(),
            self.values_per_image(),
            "PrismaticImageTransform::apply: output length"
        );
        let resized = resize_bicubic(img, self.size, self.size);
        let (dino, siglip) = out.split_at_mut(out.len() / 2);
        to_tensor_normalized(&resized, self.dino_mean, self.dino_std, dino);
        to_tensor_normalized(&resized, self.siglip_mean, self.siglip_std, siglip);
        resized
    }

    /// Channel-stacks several images (`[n·6 × size × size]`, image order kept) into `out`.
    pub fn apply_all(&self, images: &[RgbImage], out: &mut Vec<f32>) {
        self.apply_all_keeping_frames(images, out);
    }

    /// [`PrismaticImageTransform::apply_all`], returning each image resized (before
    /// normalisation: the frames VLA-Cache compares).
    pub fn apply_all_keeping_frames(
        &self,
        images: &[RgbImage],
        out: &mut Vec<f32>,
    ) -> Vec<RgbImage> {
        let per = self.values_per_image();
        out.resize(images.len() * per, 0.0);
        images
            .iter()
            .zip(out.chunks_exact_mut(per))
            .map(|(img, dst)| self.apply_resized(img, dst))
            .collect()
    }
}
