//! PIL-compatible bicubic resize of 8-bit RGB images (`Image.resize(size, Image.BICUBIC)`),
//! bit-exact with Pillow's `libImaging/Resample.c`.
//!
//! Pillow resamples separably — horizontal pass into an 8-bit intermediate holding only the
//! source rows the vertical pass reads, then the vertical pass — each with:
//! - Keys' cubic with `a = −0.5` (torch and OpenCV use −0.75),
//!   support 2 scaled by the downscale factor (antialiased when shrinking, plain cubic
//!   interpolation when enlarging);
//! - per output pixel, taps `xmin .. xmin+count` around `center = (i + 0.5)·scale`, weights
//!   normalized to sum 1 in f64;
//! - 8-bit path: weights in 22-bit fixed point rounded half away from zero, an i32
//!   accumulator starting at ½ (rounding), the result `acc >> 22` clamped to 0..=255.

use ecovla_core::observation::RgbImage;

/// Fractional bits of the fixed-point weights (`PRECISION_BITS = 32 − 8 − 2`).
const PRECISION_BITS: u32 = 22;

/// Keys' cubic convolution kernel with `a = −0.5` (support 2).
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Resampling weights of one axis: output `i` reads inputs `first[i] .. first[i]+count[i]`
/// with fixed-point weights `weights[i·taps ..][..count[i]]`.
struct AxisCoeffs {
    taps: usize,
    first: Vec<usize>,
    count: Vec<usize>,
    weights: Vec<i32>,
}

impl AxisCoeffs {
    /// Pillow's `precompute_coeffs` (box = the whole axis) + `normalize_coeffs_8bpc`.
    fn new(in_size: usize, out_size: usize) -> Self {
        const SUPPORT: f64 = 2.0;
        let scale = in_size as f64 / out_size as f64;
        let filter_scale = scale.max(1.0);
        let support = SUPPORT * filter_scale;
        let taps = support.ceil() as usize * 2 + 1;
        let mut first = Vec::with_capacity(out_size);
        let mut count = Vec::with_capacity(out_size);
        let mut weights = vec![0i32; out_size * taps];
        let mut w = vec![0.0f64; taps];
        // Pillow multiplies by the reciprocal (a different rounding than dividing).
        let inv_filter_scale = 1.0 / filter_scale;
        for i in 0..out_size {
            let center = (i as f64 + 0.5) * scale;
            // `(int)(v + 0.5)` truncates toward zero, as `as` does.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let n = hi - lo;
            let mut sum = 0.0;
            for (x, wx) in w[..n].iter_mut().enumerate() {
                *wx = bicubic(((x + lo) as f64 - center + 0.5) * inv_filter_scale);
                sum += *wx;
            }
            let row = &mut weights[i * taps..i * taps + n];
            for (dst, &wx) in row.iter_mut().zip(&w[..n]) {
                let wx = if sum != 0.0 { wx / sum } else { wx };
                let fixed = wx * f64::from(1u32 << PRECISION_BITS);
                *dst = if wx < 0.0 {
                    (fixed - 0.5) as i32
                } else {
                    (fixed + 0.5) as i32
                };
            }
            first.push(lo);
            count.push(n);
        }
        Self {
            taps,
            first,
            count,
            weights,
        }
    }

    /// The taps of output `i`: first input index and weights.
    fn taps_of(&self, i: usize) -> (usize, &[i32]) {
        let start = i * self.taps;
        (self.first[i], &self.weights[start..start + self.count[i]])
    }
}

/// `acc >> 22` clamped to a byte (Pillow's `clip8`).
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One channel-interleaved dot product of fixed-point weights with 8-bit samples read at
/// `src[base + j·stride + c]`.
fn convolve(src: &[u8], base: usize, stride: usize, weights: &[i32]) -> [u8; 3] {
    let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
    for (j, &w) in weights.iter().enumerate() {
        let p = base + j * stride;
        for (c, a) in acc.iter_mut().enumerate() {
            *a += i32::from(src[p + c]) * w;
        }
    }
    acc.map(clip8)
}

/// Resizes `img` to `width × height` exactly as Pillow's `Image.resize(..., BICUBIC)` does
/// for an RGB image. The same size returns a copy (Pillow does too).
pub fn resize_bicubic(img: &RgbImage, width: usize, height: usize) -> RgbImage {
    assert!(
        width > 0 && height > 0 && img.width > 0 && img.height > 0,
        "resize_bicubic: empty image ({}×{} → {width}×{height})",
        img.width,
        img.height
    );
    let need_h = width != img.width;
    let need_v = height != img.height;
    let horiz = AxisCoeffs::new(img.width, width);
    let vert = AxisCoeffs::new(img.height, height);

    // Horizontal pass over the source rows the vertical pass reads (all rows when there is
    // no vertical pass).
    let (rows_first, rows_end) = if need_v {
        let last = height - 1;
        (vert.first[0], vert.first[last] + vert.count[last])
    } else {
        (0, img.height)
    };
    let tmp = if need_h {
        let mut data = vec![0u8; (rows_end - rows_first) * width * 3];
        let row_bytes = img.width * 3;
        for (r, out_row) in data.chunks_exact_mut(width * 3).enumerate() {
            let base = (rows_first + r) * row_bytes;
            for (x, px) in out_row.chunks_exact_mut(3).enumerate() {
                let (lo, w) = horiz.taps_of(x);
                px.copy_from_slice(&convolve(&img.data, base + lo * 3, 3, w));
            }
        }
        RgbImage {
            width,
            height: rows_end - rows_first,
            data,
        }
    } else {
        let bytes = img.width * 3;
        RgbImage {
            width: img.width,
            height: rows_end - rows_first,
            data: img.data[rows_first * bytes..rows_end * bytes].to_vec(),
        }
    };
    if !need_v {
        return tmp;
    }

    let stride = tmp.width * 3;
    let mut data = vec![0u8; height * stride];
    for (y, out_row) in data.chunks_exact_mut(stride).enumerate() {
        let (lo, w) = vert.taps_of(y);
        let base = (lo - rows_first) * stride;
        for (x, px) in out_row.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&convolve(&tmp.data, base + x * 3, stride, w));
        }
    }
    RgbImage {
        width: tmp.width,
        height,
        data,
    }
}
