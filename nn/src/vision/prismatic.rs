//! The Prismatic "DinoSigLIP-224px" fused vision backbone and its 3-layer GELU projector
//! (`vla-architectures.md` §0.1, §0.2), shared by OpenVLA-OFT and CogACT.
//!
//! Per image, `pixel_values` holds 6 channels `[dino (3), siglip (3)]` (see
//! `preprocess::prismatic`); each ViT reads its 3 and yields `[patches × D]`; the features are
//! `concat([dino, siglip], dim=channels)`, and images follow one another along tokens.

use ecovla_kernels::cpu::activation::{activate, Activation};
use ecovla_kernels::cpu::Cpu;

use super::vit::{VitConfig, VitEncoder, VitWorkspace};
use crate::linear::Linear;
use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::flops::linear_flops;
use ecovla_core::model::ModelError;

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
#[derive(Clone)]
struct Projector {
    fc: [Linear; 3],
}

impl Projector {
    /// `{prefix}.fc{1,2,3}` (HF) or, when `fc1` is absent and `0` present, `{prefix}.{0,2,4}`
    /// (native Prismatic `nn.Sequential`, `vla-architectures.md` §0.2, §3.5).
    fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        cfg: &PrismaticVisionConfig,
    ) -> Result<Self, CheckpointError> {
        let native = !ckpt.contains(&format!("{prefix}.fc1.weight"))
            && ckpt.contains(&format!("{prefix}.0.weight"));
        let names = if native {
            ["0", "2", "4"]
        } else {
            ["fc1", "fc2", "fc3"]
        };
        let (v, h, l) = (cfg.vision_dim(), cfg.projector_hidden(), cfg.llm_hidden);
        let dims = [(h, v), (l, h), (l, l)];
        let mut layers = Vec::with_capacity(3);
        for (n, (out, inp)) in names.iter().zip(dims) {
            layers.push(Linear::load(
                ckpt,
                &format!("{prefix}.{n}"),
                out,
                inp,
                true,
            )?);
        }
        let [fc1, fc2, fc3]: [Linear; 3] = layers.try_into().ok().expect("three layers");
        Ok(Self {
            fc: [fc1, fc2, fc3],
        })
    }

    fn forward(&self, cpu: &Cpu, x: &[f32], m: usize, y: &mut Vec<f32>) -> Result<(), ModelError> {
        let mut a = vec![0.0; m * self.fc[0].out_features()];
        let mut b = vec![0.0; m * self.fc[1].out_features()];
        self.fc[0]
            .forward(cpu, x, m, None, &mut a)
            .map_err(ModelError::kernel("projector.fc1"))?;
        activate(cpu, Activation::GeluErf, &mut a);
        self.fc[1]
            .forward(cpu, &a, m, None, &mut b)
            .map_err(ModelError::kernel("projector.fc2"))?;
        activate(cpu, Activation::GeluErf, &mut b);
        y.resize(m * self.fc[2].out_features(), 0.0);
        self.fc[2]
            .forward(cpu, &b, m, None, y)
            .map_err(ModelError::kernel("projector.fc3"))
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

/// DINOv2 + SigLIP + projector over checkpoint weights.
#[derive(Clone)]
pub struct PrismaticVision {
    cfg: PrismaticVisionConfig,
    dino: VitEncoder,
    siglip: VitEncoder,
    projector: Projector,
}

impl PrismaticVision {
    /// HF / OFT names: `vision_backbone.featurizer` (DINOv2), `vision_backbone.fused_featurizer`
    /// (SigLIP), `projector.fc{1,2,3}` (`vla-architectures.md` §0.4).
    pub fn load(ckpt: &Checkpoint, cfg: PrismaticVisionConfig) -> Result<Self, CheckpointError> {
        Self::load_with_prefixes(
            ckpt,
            "vision_backbone.featurizer",
            "vision_backbone.fused_featurizer",
            "projector",
            cfg,
        )
    }

    /// Explicit prefixes (CogACT: `…dino_featurizer`, `…siglip_featurizer`, `projector` with
    /// `0/2/4`, §3.5). Panics if `cfg` fails [`PrismaticVisionConfig::validate`].
    pub fn load_with_prefixes(
        ckpt: &Checkpoint,
        dino_prefix: &str,
        siglip_prefix: &str,
        projector_prefix: &str,
        cfg: PrismaticVisionConfig,
    ) -> Result<Self, CheckpointError> {
        if let Err(e) = cfg.validate() {
            panic!("PrismaticVision::load: {e}");
        }
        Ok(Self {
            dino: VitEncoder::load(ckpt, dino_prefix, cfg.dino)?,
            siglip: VitEncoder::load(ckpt, siglip_prefix, cfg.siglip)?,
            projector: Projector::load(ckpt, projector_prefix, &cfg)?,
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
        cpu: &Cpu,
        pixel_values: &[f32],
        n_images: usize,
        features: &mut Vec<f32>,
        projected: &mut Vec<f32>,
    ) -> Result<(), ModelError> {
        let img = self.cfg.dino.img_size;
        let plane3 = 3 * img * img;
        if pixel_values.len() != n_images * 2 * plane3 || n_images == 0 {
            return Err(ModelError::Input {
                what: "pixel_values".into(),
                expected: format!("{n_images} (≥ 1) image(s) × 6 × {img} × {img} values"),
                found: format!("{}", pixel_values.len()),
            });
        }
        let (np, dd, ds) = (
            self.patches_per_image(),
            self.cfg.dino.embed_dim,
            self.cfg.siglip.embed_dim,
        );
        let fd = dd + ds;
        features.resize(n_images * np * fd, 0.0);
        let mut ws = VitWorkspace::default();
        let mut dino = vec![0.0; np * dd];
        let mut siglip = vec![0.0; np * ds];
        for (image, feats) in pixel_values
            .chunks_exact(2 * plane3)
            .zip(features.chunks_exact_mut(np * fd))
        {
            let (dino_px, siglip_px) = image.split_at(plane3);
            self.dino
                .forward_features_with(cpu, dino_px, &mut ws, &mut dino)?;
            self.siglip
                .forward_features_with(cpu, siglip_px, &mut ws, &mut siglip)?;
            for ((row, a), b) in feats
                .chunks_exact_mut(fd)
                .zip(dino.chunks_exact(dd))
                .zip(siglip.chunks_exact(ds))
            {
                row[..dd].copy_from_slice(a);
                row[dd..].copy_from_slice(b);
            }
        }
        self.projector
            .forward(cpu, features, n_images * np, projected)
    }

    /// FLOPs of `n_images` images through both towers and the projector.
    pub fn flops(&self, n_images: usize) -> u64 {
        let n = n_images as u64;
        n * (self.dino.flops() + self.siglip.flops())
            + self.projector.flops(n_images * self.patches_per_image())
    }
}
