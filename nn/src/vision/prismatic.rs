//! The Prismatic "DinoSigLIP-224px" fused vision backbone and its 3-layer GELU projector
//! (`docs/architectures.md#prismatic-vision`), shared by OpenVLA-OFT and CogACT.
//!
//! Per image, `pixel_values` holds 6 channels `[dino (3), siglip (3)]` (see
//! `preprocess::prismatic`); each ViT reads its 3 and yields `[patches × D]`; the features are
//! `concat([dino, siglip], dim=channels)`, and images follow one another along tokens.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::flops::linear_flops;
use ecovla_core::model::{Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Activation};
use ecovla_kernels::{Device, Tensor, View, ViewMut};

use super::vit::{VitConfig, VitEncoder, VitWorkspace};
use crate::linear::Linear;

/// The two towers and the LLM width the projector maps to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PrismaticVisionConfig {
    pub dino: VitConfig,
    pub siglip: VitConfig,
    pub llm_hidden: usize,
}

impl PrismaticVisionConfig {
    /// `dino_dim + siglip_dim`.
    pub fn vision_dim(&self) -> usize {
        self.dino.embed_dim + self.siglip.embed_dim
    }

    /// fc1's width: `4 · vision_dim` (`PrismaticProjector` / `FusedMLPProjector`).
    pub fn projector_hidden(&self) -> usize {
        4 * self.vision_dim()
    }

    /// Both towers valid, on the same image size and patch grid.
    pub fn validate(&self) -> Result<(), ModelError> {
        self.dino.validate()?;
        self.siglip.validate()?;
        let grid = |c: &VitConfig| (c.img_size, c.num_patches());
        if grid(&self.dino) != grid(&self.siglip) || self.llm_hidden == 0 {
            return Err(ModelError::Input {
                what: "Prismatic vision configuration".into(),
                expected: "both ViTs on one image size and patch grid, llm_hidden > 0".into(),
                found: format!(
                    "DINO {:?}, SigLIP {:?} (img, patches), llm_hidden {}",
                    grid(&self.dino),
                    grid(&self.siglip),
                    self.llm_hidden
                ),
            });
        }
        Ok(())
    }
}

/// `fc3(GELU(fc2(GELU(fc1(x)))))`, exact GELU, all with bias.
#[derive(Clone, Debug)]
struct Projector {
    fc: [Linear; 3],
}

impl Projector {
    /// `{prefix}.fc{1,2,3}` (HF) or, when `fc1` is absent and `0` present, `{prefix}.{0,2,4}`
    /// (native Prismatic `nn.Sequential`, `docs/architectures.md`).
    fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        cfg: &PrismaticVisionConfig,
    ) -> Result<Self, ModelError> {
        let native = !ckpt.contains(&format!("{prefix}.fc1.weight"))
            && ckpt.contains(&format!("{prefix}.0.weight"));
        let names = if native {
            ["0", "2", "4"]
        } else {
            ["fc1", "fc2", "fc3"]
        };
        let (v, h, l) = (cfg.vision_dim(), cfg.projector_hidden(), cfg.llm_hidden);
        let dims = [(h, v), (l, h), (l, l)];
        let layer = |i: usize| {
            let (out, inp) = dims[i];
            Linear::load(ckpt, &format!("{prefix}.{}", names[i]), out, inp, true)
        };
        Ok(Self {
            fc: [layer(0)?, layer(1)?, layer(2)?],
        })
    }

    /// `y = projector(x)` (`y`: `m × llm_hidden`); `hidden` holds the two inner
    /// activations.
    fn forward(
        &self,
        device: &Device,
        x: View<'_>,
        hidden: &mut [Tensor; 2],
        y: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let m = x.row_count();
        let [a, b] = hidden;
        a.resize(device, &[m, self.fc[0].out_features()])?;
        b.resize(device, &[m, self.fc[1].out_features()])?;
        let err = |w: &'static str| ModelError::kernel(format!("projector.{w}"));
        self.fc[0]
            .forward(device, x, None, a.view_mut())
            .map_err(err("fc1"))?;
        ops::activate(device, Activation::GeluErf, a.view_mut()).map_err(err("fc1.act"))?;
        self.fc[1]
            .forward(device, a.view(), None, b.view_mut())
            .map_err(err("fc2"))?;
        ops::activate(device, Activation::GeluErf, b.view_mut()).map_err(err("fc2.act"))?;
        self.fc[2]
            .forward(device, b.view(), None, y)
            .map_err(err("fc3"))
    }

    /// Whether every layer reads panels packed once on `device` (see `Weight::packed_for`).
    fn packed_for(&self, device: &Device) -> bool {
        self.fc.iter().all(|l| l.weight().packed_for(device))
    }

    fn flops(&self, m: usize) -> u64 {
        let gelu = 8 * m as u64 * (self.fc[0].out_features() + self.fc[1].out_features()) as u64;
        self.fc
            .iter()
            .map(|l| linear_flops(m, l.in_features(), l.out_features()))
            .sum::<u64>()
            + gelu
    }
}

/// Scratch of [`PrismaticVision::forward`], kept by its caller across steps: per
/// (image, tower) pass, the tower's workspace and its feature map; per chunk of the
/// projector's rows, its two inner activations.
#[derive(Debug, Default)]
pub struct PrismaticWorkspace {
    parts: Vec<(VitWorkspace, Tensor)>,
    projector: Vec<[Tensor; 2]>,
}

/// DINOv2 + SigLIP + projector over checkpoint weights.
#[derive(Clone, Debug)]
pub struct PrismaticVision {
    cfg: PrismaticVisionConfig,
    dino: VitEncoder,
    siglip: VitEncoder,
    projector: Projector,
}

impl PrismaticVision {
    /// HF / OFT names: `vision_backbone.featurizer` (DINOv2), `vision_backbone.fused_featurizer`
    /// (SigLIP), `projector.fc{1,2,3}` (`docs/architectures.md`).
    pub fn load(ckpt: &Checkpoint, cfg: PrismaticVisionConfig) -> Result<Self, ModelError> {
        Self::load_with_prefixes(
            ckpt,
            "vision_backbone.featurizer",
            "vision_backbone.fused_featurizer",
            "projector",
            cfg,
        )
    }

    /// Explicit prefixes (CogACT: `…dino_featurizer`, `…siglip_featurizer`, `projector` with
    /// `0/2/4`). A `cfg` that fails [`PrismaticVisionConfig::validate`] is an error.
    pub fn load_with_prefixes(
        ckpt: &Checkpoint,
        dino_prefix: &str,
        siglip_prefix: &str,
        projector_prefix: &str,
        cfg: PrismaticVisionConfig,
    ) -> Result<Self, ModelError> {
        Self::load_parts(
            ckpt,
            dino_prefix,
            siglip_prefix,
            ckpt,
            projector_prefix,
            cfg,
        )
    }

    /// The towers from `vision` and the projector from `projector` (CogACT runs trained
    /// with a frozen vision backbone save no tower weights: they come from another file).
    pub fn load_parts(
        vision: &Checkpoint,
        dino_prefix: &str,
        siglip_prefix: &str,
        projector: &Checkpoint,
        projector_prefix: &str,
        cfg: PrismaticVisionConfig,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        Ok(Self {
            dino: VitEncoder::load(vision, dino_prefix, cfg.dino)?,
            siglip: VitEncoder::load(vision, siglip_prefix, cfg.siglip)?,
            projector: Projector::load(projector, projector_prefix, &cfg)?,
            cfg,
        })
    }

    pub fn config(&self) -> &PrismaticVisionConfig {
        &self.cfg
    }

    /// Visual tokens per image (256 at 224 px, patch 14).
    pub fn patches_per_image(&self) -> usize {
        self.cfg.dino.num_patches()
    }

    /// `pixel_values`: `[n_images·6 × img × img]`. `features`: `[(n_images·patches) ×
    /// (dino_dim + siglip_dim)]`, DINO channels first; `projected`:
    /// `[(n_images·patches) × llm_hidden]`. Both are resized to fit.
    pub fn forward(
        &self,
        device: &Device,
        pixel_values: &Tensor,
        n_images: usize,
        ws: &mut PrismaticWorkspace,
        features: &mut Tensor,
        projected: &mut Tensor,
    ) -> Result<(), ModelError> {
        let img = self.cfg.dino.img_size;
        let plane3 = 3 * img * img;
        if pixel_values.numel() != n_images * 2 * plane3 || n_images == 0 {
            return Err(ModelError::Input {
                what: "pixel_values".into(),
                expected: format!("{n_images} (≥ 1) image(s) × 6 × {img} × {img} values"),
                found: format!("{}", pixel_values.numel()),
            });
        }
        let (np, dd, ds) = (
            self.patches_per_image(),
            self.cfg.dino.embed_dim,
            self.cfg.siglip.embed_dim,
        );
        features.resize(device, &[n_images * np, dd + ds])?;
        // One image is 6 channel planes of `img` rows: DINO's 3, then SigLIP's 3.
        let pixels = pixel_values.view().reshape(n_images * 6 * img, img)?;
        // Each (image, tower) pass is an independent part: on the CPU they run one per
        // thread on one-thread devices, since whole passes scale across threads better
        // than the towers' M = 256 GEMMs do. Results do not depend on the thread count.
        // Part `j` is image `j / 2` through DINOv2 (even `j`) or SigLIP (odd `j`), handed
        // out longest first.
        ws.parts.resize_with(2 * n_images, Default::default);
        let mut parts: Vec<_> = ws.parts.iter_mut().enumerate().collect();
        longest_first(&mut parts, [self.dino.flops(), self.siglip.flops()]);
        let results = device.map_parts(parts, |d, (j, (tower_ws, out))| {
            let (tower, first_plane, dim) = if j % 2 == 1 {
                (&self.siglip, 3, ds)
            } else {
                (&self.dino, 0, dd)
            };
            let plane = 6 * (j / 2) + first_plane;
            out.resize(d, &[np, dim])?;
            let image = pixels.rows(plane * img..(plane + 3) * img)?;
            tower.forward_features(d, image, tower_ws, out.view_mut())
        });
        results.into_iter().collect::<Result<(), ModelError>>()?;
        for (i, pair) in ws.parts.chunks_exact(2).enumerate() {
            ops::concat_cols(
                device,
                &[pair[0].1.view(), pair[1].1.view()],
                features.rows_mut(i * np..(i + 1) * np)?,
            )
            .map_err(ModelError::kernel("vision.features"))?;
        }
        // The projector is row-wise, so its rows are cut into one chunk per worker, each a
        // part as the passes are: one fork and join for the projector instead of one per
        // op (three GEMMs and two GELUs on M = 512 for two images). Row `i` of a chunk gets
        // the bits row `i` of the whole would (the kernels' per-row arithmetic does not
        // depend on M or on the thread count). Only where its weights are packed once: read
        // in place (a bf16 checkpoint on an f32 context), every chunk would pack all of
        // them where the team's ops pack each panel once, so the ops run on the team.
        let m = n_images * np;
        let chunks = if self.projector.packed_for(device) {
            device.threads().clamp(1, m)
        } else {
            1
        };
        ws.projector.resize_with(chunks, Default::default);
        projected.resize(device, &[m, self.cfg.llm_hidden])?;
        if chunks == 1 {
            let hidden = &mut ws.projector[0];
            return self
                .projector
                .forward(device, features.view(), hidden, projected.view_mut());
        }
        // Chunk `c` is rows `c·m/chunks ..`, written in place through its own view.
        let rows = |c: usize| c * m / chunks..(c + 1) * m / chunks;
        let mut outs = Vec::with_capacity(chunks);
        let mut rest = projected.view_mut();
        for c in 0..chunks - 1 {
            let (chunk, tail) = rest.split_rows_at(rows(c).len())?;
            outs.push(chunk);
            rest = tail;
        }
        outs.push(rest);
        let features = &*features;
        let parts: Vec<_> = ws.projector.iter_mut().zip(outs).enumerate().collect();
        let results = device.map_parts(parts, |d, (c, (hidden, out))| {
            self.projector
                .forward(d, features.rows(rows(c))?, hidden, out)
        });
        results.into_iter().collect()
    }

    /// FLOPs of `n_images` images through both towers and the projector.
    pub fn flops(&self, n_images: usize) -> u64 {
        let n = n_images as u64;
        n * (self.dino.flops() + self.siglip.flops())
            + self.projector.flops(n_images * self.patches_per_image())
    }
}

/// Orders the passes `(j, _)` (image `j / 2`, DINOv2 for even `j`, SigLIP for odd) as
/// threads should claim them, given each tower's FLOPs per image: the costlier tower's
/// passes first, images in order (the sort is stable). Threads claim parts as they come
/// free, so in plain part order two images with SigLIP-so400m at 1.34 × DINOv2-L's FLOPs
/// (the real towers) leave the thread that drew DINOv2 idle for the last 0.68 of a DINOv2
/// pass while the other runs its second SigLIP; longest first, both finish together.
fn longest_first<T>(parts: &mut [(usize, T)], tower_flops: [u64; 2]) {
    parts.sort_by_key(|(j, _)| std::cmp::Reverse(tower_flops[j % 2]));
}

impl Module for PrismaticVision {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.dino.visit(v)?;
        self.siglip.visit(v)?;
        self.projector.fc.visit(v)
    }
}

#[cfg(test)]
mod tests {
    use super::longest_first;

    #[test]
    fn the_costlier_towers_passes_are_claimed_first() {
        let order = |n_images: usize, flops: [u64; 2]| {
            let mut parts: Vec<(usize, ())> = (0..2 * n_images).map(|j| (j, ())).collect();
            longest_first(&mut parts, flops);
            parts.into_iter().map(|(j, ())| j).collect::<Vec<_>>()
        };
        assert_eq!(order(2, [157, 210]), [1, 3, 0, 2]);
        assert_eq!(order(2, [210, 157]), [0, 2, 1, 3]);
        assert_eq!(order(2, [100, 100]), [0, 1, 2, 3]);
        assert_eq!(order(1, [157, 210]), [1, 0]);
        assert_eq!(order(3, [1, 2]), [1, 3, 5, 0, 2, 4]);
    }
}
