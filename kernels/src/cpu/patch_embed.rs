//! ViT patch embedding: `Conv2d(C, D, kernel = stride = p, no padding)` as im2col + GEMM.
//!
//! Layouts:
//! - image: one `C × H × W` f32 image, row-major (a PyTorch `pixel_values[b]`);
//! - patches (im2col): `[num_patches × (C·p·p)]`, patch `n = gy·gw + gx` (row-major over the
//!   `gh × gw` grid, the order of `conv(x).flatten(2).transpose(1, 2)`), column
//!   `c·p·p + ky·p + kx` — the flattening of a Conv2d weight `[D, C, p, p]`, so that weight
//!   is used in place as a row-major `D × (C·p·p)` matrix;
//! - output: `[num_patches × D]`, one token per row.
//!
//! Like PyTorch's strided conv, `gh = H / p` and `gw = W / p` (integer division): trailing
//! rows/columns that do not fill a patch are ignored.

use std::cell::RefCell;

use crate::cpu::gemm::{gemm, gemm_packed, PackedWeight, WeightOperand};
use crate::cpu::Cpu;
use crate::error::check_len;
use crate::{KernelError, MatRef, WeightView};

/// The geometry of one image and its patch grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PatchGrid {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub patch: usize,
}

impl PatchGrid {
    fn validate(&self, op: &'static str) -> Result<(), KernelError> {
        if self.channels == 0
            || self.patch == 0
            || self.height < self.patch
            || self.width < self.patch
        {
            return Err(KernelError::Shape {
                op,
                detail: format!(
                    "need channels ≥ 1 and an image of at least one patch, got {self:?}"
                ),
            });
        }
        Ok(())
    }

    /// `(gh, gw)`: patch rows and columns.
    pub fn grid(&self) -> (usize, usize) {
        (self.height / self.patch, self.width / self.patch)
    }

    pub fn num_patches(&self) -> usize {
        let (gh, gw) = self.grid();
        gh * gw
    }

    /// `C·p·p`: the GEMM's reduction length.
    pub fn patch_len(&self) -> usize {
        self.channels * self.patch * self.patch
    }
}

/// Rearranges `image` (`C × H × W`) into `patches` (`num_patches × C·p·p`, see the module
/// docs for the order).
pub fn im2col_patches(
    cpu: &Cpu,
    image: &[f32],
    g: &PatchGrid,
    patches: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "im2col_patches";
    g.validate(OP)?;
    check_len(OP, "image", g.channels * g.height * g.width, image.len())?;
    check_len(
        OP,
        "patches",
        g.num_patches() * g.patch_len(),
        patches.len(),
    )?;
    match g.patch {
        14 => fill_patches::<14>(cpu, image, g, patches),
        16 => fill_patches::<16>(cpu, image, g, patches),
        _ => fill_patches::<0>(cpu, image, g, patches),
    }
    Ok(())
}

/// [`im2col_patches`] once the lengths are checked. `P` is the patch size where it is one of
/// the common ViT patches (14, 16), so that each pixel row is a copy of constant length
/// rather than a `memmove` call of 14 floats; `P = 0` reads it from `g`.
fn fill_patches<const P: usize>(cpu: &Cpu, image: &[f32], g: &PatchGrid, patches: &mut [f32]) {
    let p = if P == 0 { g.patch } else { P };
    debug_assert_eq!(p, g.patch);
    let (h, w, pl) = (g.height, g.width, g.patch_len());
    let gw = g.grid().1;
    // One task per row of patches: it owns `gw` consecutive patch rows of the output.
    let row_of_patches = |gy: usize, out: &mut [f32]| {
        for (gx, dst) in out.chunks_exact_mut(pl).enumerate() {
            for c in 0..g.channels {
                for ky in 0..p {
                    let src = (c * h + gy * p + ky) * w + gx * p;
                    let d0 = (c * p + ky) * p;
                    dst[d0..d0 + p].copy_from_slice(&image[src..src + p]);
                }
            }
        }
    };
    if cpu.threads() > 1 && patches.len() >= 65_536 {
        cpu.team()
            .for_each_chunk_mut(patches, gw * pl, row_of_patches);
    } else {
        patches
            .chunks_mut(gw * pl)
            .enumerate()
            .for_each(|(gy, out)| row_of_patches(gy, out));
    }
}

thread_local! {
    /// The im2col matrix of [`patch_embed`]'s last call on this thread, kept for the next:
    /// a ViT tower embeds one image per call, every step. It grows and is never zeroed,
    /// since [`im2col_patches`] writes every value it holds.
    static PATCHES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The Conv2d weight `[D, C, p, p]` of [`patch_embed`]: as stored, a row-major
/// `D × (C·p·p)` matrix in its stored dtype, or packed once for the microkernel.
#[derive(Clone, Copy, Debug)]
pub enum PatchWeight<'a> {
    Stored(MatRef<'a>),
    Packed(&'a PackedWeight),
}

impl PatchWeight<'_> {
    /// `(D, C·p·p)`.
    fn dims(&self) -> (usize, usize) {
        match self {
            PatchWeight::Stored(w) => (w.rows, w.cols),
            PatchWeight::Packed(p) => (p.n(), p.k()),
        }
    }
}

impl<'a> From<MatRef<'a>> for PatchWeight<'a> {
    fn from(w: MatRef<'a>) -> Self {
        PatchWeight::Stored(w)
    }
}

/// The patch-embedding convolution: `out[n, d] = Σ_{c,ky,kx} W[d,c,ky,kx] · patch_n + b[d]`.
///
/// `bias` has `D` entries. `out` is `num_patches × D`.
pub fn patch_embed(
    cpu: &Cpu,
    image: &[f32],
    g: &PatchGrid,
    weight: PatchWeight<'_>,
    bias: Option<WeightView<'_>>,
    out: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "patch_embed";
    g.validate(OP)?;
    let (d, cols) = weight.dims();
    if cols != g.patch_len() {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!(
                "weight has {} columns, a {}-channel {}×{} patch has {}",
                cols,
                g.channels,
                g.patch,
                g.patch,
                g.patch_len()
            ),
        });
    }
    check_len(OP, "out", g.num_patches() * d, out.len())?;
    let bias = match bias {
        Some(b) => {
            check_len(OP, "bias", d, b.len())?;
            Some(b.to_f32_vec())
        }
        None => None,
    };
    let n = g.num_patches() * g.patch_len();
    let mut embed = |patches: &mut Vec<f32>| {
        if patches.len() < n {
            patches.resize(n, 0.0);
        }
        let patches = &mut patches[..n];
        im2col_patches(cpu, image, g, patches)?;
        let (np, bias) = (g.num_patches(), bias.as_deref());
        match weight {
            PatchWeight::Stored(w) => {
                gemm(cpu, patches, np, WeightOperand::row_major(w), bias, out)
            }
            PatchWeight::Packed(p) => gemm_packed(cpu, patches, np, p, bias, out),
        }
    };
    PATCHES.with(|cell| match cell.try_borrow_mut() {
        Ok(mut patches) => embed(&mut patches),
        Err(_) => embed(&mut Vec::new()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Isa;
    use half::bf16;

    fn data(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed ^ 0x94D0_49BB_1331_11EB;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn cpus() -> Vec<Cpu> {
        Isa::available()
            .into_iter()
            .flat_map(|isa| [1, 2].map(move |t| Cpu::with_isa(isa, Some(t)).unwrap()))
            .collect()
    }

    const GRIDS: [PatchGrid; 5] = [
        PatchGrid {
            channels: 3,
            height: 28,
            width: 28,
            patch: 14,
        },
        // Trailing pixels that fill no patch are ignored, as in PyTorch.
        PatchGrid {
            channels: 2,
            height: 30,
            width: 17,
            patch: 7,
        },
        PatchGrid {
            channels: 1,
            height: 5,
            width: 3,
            patch: 1,
        },
        // Patch 16 (its own constant-length copy), trailing rows.
        PatchGrid {
            channels: 3,
            height: 35,
            width: 48,
            patch: 16,
        },
        // A full SigLIP/DINOv2 image: 16 × 16 = 256 patches of 3·14·14 = 588.
        PatchGrid {
            channels: 3,
            height: 224,
            width: 224,
            patch: 14,
        },
    ];

    #[test]
    fn im2col_order_is_the_conv_weight_flattening() {
        for cpu in cpus() {
            for g in GRIDS {
                let img = data(g.channels * g.height * g.width, g.height as u64);
                let mut cols = vec![f32::NAN; g.num_patches() * g.patch_len()];
                im2col_patches(&cpu, &img, &g, &mut cols).unwrap();
                let (gh, gw) = g.grid();
                let p = g.patch;
                for gy in 0..gh {
                    for gx in 0..gw {
                        for c in 0..g.channels {
                            for ky in 0..p {
                                for kx in 0..p {
                                    let got = cols
                                        [(gy * gw + gx) * g.patch_len() + c * p * p + ky * p + kx];
                                    let want =
                                        img[(c * g.height + gy * p + ky) * g.width + gx * p + kx];
                                    assert_eq!(got, want, "{g:?} ({gy},{gx}) c{c} ({ky},{kx})");
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// Against a direct convolution in f64. Tolerance: 1e-5 relative to Σ|w·x| (f32 GEMM
    /// accumulation over C·p·p ≤ 588 terms).
    #[test]
    fn conv_matches_direct_f64_convolution_f32_and_bf16_weights() {
        for cpu in cpus() {
            for g in GRIDS {
                let dim = if g.height == 224 { 64 } else { 5 };
                let img = data(g.channels * g.height * g.width, 1 + g.width as u64);
                let w32 = data(dim * g.patch_len(), 2);
                let wbf: Vec<bf16> = w32.iter().map(|&v| bf16::from_f32(v)).collect();
                let b32 = data(dim, 3);
                for use_bf16 in [false, true] {
                    let (wv, wf): (WeightView<'_>, Vec<f32>) = if use_bf16 {
                        (
                            WeightView::from_bf16(&wbf),
                            wbf.iter().map(|v| v.to_f32()).collect(),
                        )
                    } else {
                        (WeightView::from_f32(&w32), w32.clone())
                    };
                    let wm = MatRef::new(wv, dim, g.patch_len()).unwrap();
                    let mut out = vec![f32::NAN; g.num_patches() * dim];
                    patch_embed(
                        &cpu,
                        &img,
                        &g,
                        wm.into(),
                        Some(WeightView::from_f32(&b32)),
                        &mut out,
                    )
                    .unwrap();
                    let (gh, gw) = g.grid();
                    let p = g.patch;
                    for gy in 0..gh {
                        for gx in 0..gw {
                            for d in 0..dim {
                                let (mut acc, mut mag) = (b32[d] as f64, b32[d].abs() as f64);
                                for c in 0..g.channels {
                                    for ky in 0..p {
                                        for kx in 0..p {
                                            let wv =
                                                wf[((d * g.channels + c) * p + ky) * p + kx] as f64;
                                            let xv = img[(c * g.height + gy * p + ky) * g.width
                                                + gx * p
                                                + kx]
                                                as f64;
                                            acc += wv * xv;
                                            mag += (wv * xv).abs();
                                        }
                                    }
                                }
                                let got = out[(gy * gw + gx) * dim + d] as f64;
                                assert!(
                                    (got - acc).abs() <= 1e-5 * mag,
                                    "{cpu:?} {g:?} bf16={use_bf16} ({gy},{gx}) d{d}: {got} vs {acc}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn shape_errors() {
        let cpu = Cpu::new(Some(1));
        let g = PatchGrid {
            channels: 3,
            height: 4,
            width: 4,
            patch: 2,
        };
        let img = vec![0.0; 48];
        let w = vec![0.0; 2 * 12];
        let wm = MatRef::f32(&w, 2, 12).unwrap();
        let mut out = vec![0.0; 4 * 2];
        assert!(patch_embed(&cpu, &img, &g, wm.into(), None, &mut out).is_ok());
        assert!(patch_embed(&cpu, &img[1..], &g, wm.into(), None, &mut out).is_err());
        assert!(patch_embed(&cpu, &img, &g, wm.into(), None, &mut out[1..]).is_err());
        let bad_w = MatRef::f32(&w, 3, 8).unwrap();
        assert!(patch_embed(&cpu, &img, &g, bad_w.into(), None, &mut out).is_err());
        let b = [0.0f32; 3];
        assert!(patch_embed(
            &cpu,
            &img,
            &g,
            wm.into(),
            Some(WeightView::from_f32(&b)),
            &mut out
        )
        .is_err());
        let tiny = PatchGrid { height: 1, ..g };
        assert!(im2col_patches(&cpu, &img[..12], &tiny, &mut []).is_err());
        let zero = PatchGrid { patch: 0, ..g };
        assert!(im2col_patches(&cpu, &img, &zero, &mut []).is_err());
    }
}
