//! What a policy sees at one control step: camera images, the robot state and
//! the instruction.

/// An 8-bit RGB image, row-major, `height × width × 3` (HWC), as cameras deliver it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// An all-black image.
    pub fn black(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height * 3],
        }
    }

    /// The pixel at (`x`, `y`).
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = 3 * (y * self.width + x);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// One step's input: one image per configured camera (in the adapter's camera order), the
/// proprioceptive state, and the language instruction.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub images: Vec<RgbImage>,
    pub state: Vec<f32>,
    pub prompt: String,
}

impl Observation {
    /// Checks every image before a model reads it: `data` holds `width × height × 3` bytes,
    /// and — unless `absent_allowed`, where a 0×0 image stands for an absent camera (π0.5's
    /// masked slots) — no image is empty. Adapters call this first in `prepare`.
    pub fn check_images(&self, absent_allowed: bool) -> Result<(), crate::error::ModelError> {
        for (i, img) in self.images.iter().enumerate() {
            let empty = img.width == 0 || img.height == 0;
            let found = if img.data.len() != img.width * img.height * 3 {
                format!("{}×{} with {} bytes", img.width, img.height, img.data.len())
            } else if empty && !absent_allowed {
                format!(
                    "an empty {}×{} image (an absent camera)",
                    img.width, img.height
                )
            } else {
                continue;
            };
            return Err(crate::error::ModelError::Input {
                what: format!("observation image {i}"),
                expected: if absent_allowed {
                    "width × height × 3 bytes of RGB (0×0 for an absent camera)".into()
                } else {
                    "a non-empty RGB image of width × height × 3 bytes (this model has no \
                     camera masks)"
                        .into()
                },
                found,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(images: Vec<RgbImage>) -> Observation {
        Observation {
            images,
            state: Vec::new(),
            prompt: String::new(),
        }
    }

    #[test]
    fn images_are_checked_before_a_model_reads_them() {
        let ok = obs(vec![RgbImage::black(4, 3), RgbImage::black(0, 0)]);
        assert!(ok.check_images(true).is_ok());
        let e = ok.check_images(false).unwrap_err().to_string();
        assert!(
            e.contains("observation image 1") && e.contains("absent camera"),
            "{e}"
        );
        let mut bad = RgbImage::black(4, 3);
        bad.data.pop();
        let e = obs(vec![bad]).check_images(true).unwrap_err().to_string();
        assert!(e.contains("4×3 with 35 bytes"), "{e}");
    }
}
