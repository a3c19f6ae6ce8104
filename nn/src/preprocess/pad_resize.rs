//! π0.5's `resize_with_pad` to a square and the `[-1, 1]` pixel scaling
//! (`docs/architectures.md`, π0.5).
//!
//! "Bilinear" is three different operations across the π0.5 code bases. This is the
//! **LeRobot** variant (`lerobot/policies/common/vla_utils.py: resize_with_pad_torch`), the
//! one LeRobot's parity path runs:
//!
//! 1. `x = u8 / 255` in f32 (the dataset's `[0, 1]` float image);
//! 2. aspect-preserving target `int(h / max(w/S, h/S))` (likewise w), computed in f64;
//! 3. `F.interpolate(mode="bilinear", align_corners=False)`, no antialiasing: source
//!    coordinate `(dst + 0.5)·(in/out) − 0.5` in f32, clamped at 0, neighbours `i0`,
//!    `min(i0 + 1, in − 1)`, weights `λ1 = src − i0`, `λ0 = 1 − λ1`;
//! 4. clamp to `[0, 1]`, pad with 0 — `divmod`-centred, the extra row/column at the
//!    bottom/right;
//! 5. `x·2 − 1`, so padding is exactly −1.
//!
//! A 224×224 input is the identity resize (`x/255·2 − 1` per pixel).

use ecovla_core::observation::RgbImage;

/// The resized (unpadded) size of an `h × w` image fitted into `size × size`: LeRobot's
/// `int(h / max(w/size, h/size))`, in f64.
pub fn fitted_size(width: usize, height: usize, size: usize) -> (usize, usize) {
    let ratio = f64::max(width as f64 / size as f64, height as f64 / size as f64);
    let rw = (width as f64 / ratio) as usize;
    let rh = (height as f64 / ratio) as usize;
    (rw.clamp(1, size), rh.clamp(1, size))
}

/// Bilinear taps of one axis: `(i0, i1, λ0, λ1)` per output index (torch CPU, f32).
fn taps(input: usize, output: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|o| {
            let src = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(input - 1);
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            let l1 = src - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// `img` → CHW f32 `[3 × size × size]` in `[-1, 1]` (see the module docs), into `out`.
///
/// Panics if `out.len() != 3·size²` or the image is empty.
pub fn resize_with_pad_signed(img: &RgbImage, size: usize, out: &mut [f32]) {
    assert_eq!(out.len(), 3 * size * size, "output buffer size");
    assert!(img.width > 0 && img.height > 0, "empty image");
    let (rw, rh) = fitted_size(img.width, img.height, size);
    let (pad_h0, pad_w0) = ((size - rh) / 2, (size - rw) / 2);
    let xs = taps(img.width, rw);
    let ys = taps(img.height, rh);
    let px = |x: usize, y: usize, c: usize| img.data[3 * (y * img.width + x) + c] as f32 / 255.0;
    out.fill(-1.0);
    for c in 0..3 {
        let plane = &mut out[c * size * size..(c + 1) * size * size];
        for (oy, &(y0, y1, h0, h1)) in ys.iter().enumerate() {
            let row = &mut plane[(oy + pad_h0) * size + pad_w0..][..rw];
            for (o, &(x0, x1, w0, w1)) in row.iter_mut().zip(&xs) {
                let v = h0 * (w0 * px(x0, y0, c) + w1 * px(x1, y0, c))
                    + h1 * (w0 * px(x0, y1, c) + w1 * px(x1, y1, c));
                *o = v.clamp(0.0, 1.0) * 2.0 - 1.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, seed: u32) -> RgbImage {
        let data = (0..w * h * 3)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761) ^ seed).wrapping_shr(13) as u8)
            .collect();
        RgbImage {
            width: w,
            height: h,
            data,
        }
    }

    /// Independent f64 reference of the LeRobot formula.
    fn reference(img: &RgbImage, size: usize) -> Vec<f64> {
        let ratio = f64::max(
            img.width as f64 / size as f64,
            img.height as f64 / size as f64,
        );
        let rw = (img.width as f64 / ratio) as usize;
        let rh = (img.height as f64 / ratio) as usize;
        let (ph, pw) = ((size - rh) / 2, (size - rw) / 2);
        let mut out = vec![-1.0; 3 * size * size];
        let coord = |o: usize, n_in: usize, n_out: usize| {
            // torch stores the scale `in/out` as f32; everything else here is f64.
            let scale = (n_in as f32 / n_out as f32) as f64;
            let s = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, s - i0 as f64)
        };
        for c in 0..3 {
            for oy in 0..rh {
                let (y0, y1, fy) = coord(oy, img.height, rh);
                for ox in 0..rw {
                    let (x0, x1, fx) = coord(ox, img.width, rw);
                    let p = |x: usize, y: usize| img.pixel(x, y)[c] as f64 / 255.0;
                    let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
                    let bot = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
                    let v = (top * (1.0 - fy) + bot * fy).clamp(0.0, 1.0);
                    out[c * size * size + (oy + ph) * size + ox + pw] = v * 2.0 - 1.0;
                }
            }
        }
        out
    }

    #[test]
    fn fitted_sizes_follow_lerobot() {
        assert_eq!(fitted_size(320, 240, 224), (224, 168));
        assert_eq!(fitted_size(300, 200, 224), (224, 149));
        assert_eq!(fitted_size(224, 224, 224), (224, 224));
        assert_eq!(fitted_size(100, 400, 224), (56, 224));
    }

    #[test]
    fn identity_at_target_size() {
        let img = image(224, 224, 7);
        let mut out = vec![0.0; 3 * 224 * 224];
        resize_with_pad_signed(&img, 224, &mut out);
        for c in 0..3 {
            for (y, x) in [(0, 0), (17, 200), (223, 223)] {
                let want = img.pixel(x, y)[c] as f32 / 255.0 * 2.0 - 1.0;
                assert_eq!(out[c * 224 * 224 + y * 224 + x], want);
            }
        }
    }

    #[test]
    fn matches_f64_reference_with_centred_padding() {
        for (w, h) in [(320, 240), (300, 200), (150, 400), (64, 64)] {
            let img = image(w, h, (w * h) as u32);
            let mut out = vec![0.0; 3 * 224 * 224];
            resize_with_pad_signed(&img, 224, &mut out);
            let want = reference(&img, 224);
            let err = out
                .iter()
                .zip(&want)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            // torch forms the source coordinate in f32: up to half an ulp of ~320 (1.5e-5
            // pixels) times the steepest slope of noise pixels (2 per source pixel in
            // [-1, 1]).
            assert!(err <= 4e-5, "{w}×{h}: max abs err {err}");
        }
        // 240×320 → 168 rows, 28 pad rows on top and bottom, value exactly −1.
        let img = image(320, 240, 3);
        let mut out = vec![0.0; 3 * 224 * 224];
        resize_with_pad_signed(&img, 224, &mut out);
        assert!(out[..28 * 224].iter().all(|&v| v == -1.0));
        assert!(out[(28 + 168) * 224..224 * 224].iter().all(|&v| v == -1.0));
        assert!(out[28 * 224..29 * 224].iter().any(|&v| v != -1.0));
        // 200×300 → 149 rows: divmod(75, 2) = 37 on top, 38 at the bottom.
        let img = image(300, 200, 5);
        resize_with_pad_signed(&img, 224, &mut out);
        assert!(out[..37 * 224].iter().all(|&v| v == -1.0));
        assert!(out[37 * 224..38 * 224].iter().any(|&v| v != -1.0));
        assert!(out[(37 + 149) * 224..224 * 224].iter().all(|&v| v == -1.0));
        assert!(out[(36 + 149) * 224..(37 + 149) * 224]
            .iter()
            .any(|&v| v != -1.0));
    }
}
