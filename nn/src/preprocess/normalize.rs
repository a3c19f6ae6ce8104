//! `TVF.normalize(TVF.to_tensor(img), mean, std)` for an 8-bit RGB image.

use ecovla_core::observation::RgbImage;

/// Writes `img` (HWC u8) as CHW f32 `(v / 255 − mean[c]) / std[c]` into `out`
/// (`3 × height × width`). Each step is one f32 operation, rounded as torchvision's
/// `div(255)`, `sub_(mean)`, `div_(std)` round, so the values are bit-identical.
pub fn to_tensor_normalized(img: &RgbImage, mean: [f32; 3], std: [f32; 3], out: &mut [f32]) {
    let plane = img.width * img.height;
    assert_eq!(
        out.len(),
        3 * plane,
        "to_tensor_normalized: output holds {} values, a {}×{} RGB image needs {}",
        out.len(),
        img.width,
        img.height,
        3 * plane
    );
    assert_eq!(img.data.len(), 3 * plane, "RgbImage data length");
    for (c, dst) in out.chunks_exact_mut(plane).enumerate() {
        let (m, s) = (mean[c], std[c]);
        for (o, px) in dst.iter_mut().zip(img.data.chunks_exact(3)) {
            *o = (f32::from(px[c]) / 255.0 - m) / s;
        }
    }
}
