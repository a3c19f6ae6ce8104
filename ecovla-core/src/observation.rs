//! What a policy sees at one control step (DESIGN §3): camera images, the robot state and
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
