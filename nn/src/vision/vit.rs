//! timm `VisionTransformer` as Prismatic reads it (`vla-architectures.md` §0.1): patch
//! embedding, prefix tokens and position embedding, pre-norm blocks
//! `x += ls1 ⊙ attn(norm1(x)); x += ls2 ⊙ mlp(norm2(x))`, and the readout of block
//! `depth − 2` without the final norm, prefix tokens stripped. The last block, the final
//! norm and SigLIP's MAP head are dead at inference and never loaded.
//!
//! Layouts: the residual stream is `[tokens × D]` row-major, prefix tokens first
//! (cls, then registers), then patches in row-major grid order.

use ecovla_kernels::cpu::activation::{activate, Activation};
use ecovla_kernels::cpu::attention::{attention, AttentionParams, HeadLayout, Mask};

use ecovla_kernels::cpu::patch_embed::{patch_embed, PatchGrid};
use ecovla_kernels::cpu::{gemm, Cpu, WeightOperand};
use ecovla_kernels::{MatRef, WeightView};
use serde_json::Value;

use crate::layer_norm::LayerNorm;
use crate::linear::Linear;
use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::ModelError;
use ecovla_kernels::tensor::Tensor;

/// The MLP's GELU form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GeluKind {
    /// Exact `nn.GELU()` (timm's default, both Prismatic ViTs).
    Erf,
    /// `nn.GELU(approximate='tanh')`.
    Tanh,
}

impl GeluKind {
    fn activation(self) -> Activation {
        match self {
            GeluKind::Erf => Activation::GeluErf,
            GeluKind::Tanh => Activation::GeluTanh,
        }
    }
}

/// The dimensions and token conventions of one timm ViT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VitConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden: usize,
    pub patch_size: usize,
    pub img_size: usize,
    pub class_token: bool,
    pub reg_tokens: usize,
    /// Position embedding covers the patches only and is added before the prefix tokens
    /// are prepended (DINOv2); otherwise it covers prefix + patches, added after.
    pub no_embed_class: bool,
    /// LayerScale `ls1`/`ls2` present (timm `init_values` set).
    pub layer_scale: bool,
    pub ln_eps: f32,
    pub act: GeluKind,
}

/// The timm id without its pretrained tag (`vit_x.lvd142m` → `vit_x`).
fn architecture(id: &str) -> &str {
    id.split_once('.').map_or(id, |(arch, _)| arch)
}

fn bad_arg(key: &str, expected: &str, found: &Value) -> ModelError {
    ModelError::Input {
        what: format!("timm model argument `{key}`"),
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

fn arg_usize(key: &str, v: &Value) -> Result<usize, ModelError> {
    v.as_u64()
        .map(|n| n as usize)
        .ok_or_else(|| bad_arg(key, "a non-negative integer", v))
}

fn arg_bool(key: &str, v: &Value) -> Result<bool, ModelError> {
    v.as_bool().ok_or_else(|| bad_arg(key, "a boolean", v))
}

impl VitConfig {
    /// `vit_large_patch14_reg4_dinov2` at 224 px (Prismatic passes `img_size=224`).
    pub fn dinov2_large_reg4() -> Self {
        Self {
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            mlp_hidden: 4096,
            patch_size: 14,
            img_size: 224,
            class_token: true,
            reg_tokens: 4,
            no_embed_class: true,
            layer_scale: true,
            ln_eps: 1e-6,
            act: GeluKind::Erf,
        }
    }

    /// `vit_so400m_patch14_siglip_224`.
    pub fn siglip_so400m_224() -> Self {
        Self {
            embed_dim: 1152,
            depth: 27,
            num_heads: 16,
            mlp_hidden: 4304,
            patch_size: 14,
            img_size: 224,
            class_token: false,
            reg_tokens: 0,
            no_embed_class: false,
            layer_scale: false,
            ln_eps: 1e-6,
            act: GeluKind::Erf,
        }
    }

    /// The two ids of the Prismatic DinoSigLIP backbone, with or without pretrained tag.
    pub fn from_timm_id(id: &str) -> Option<Self> {
        match architecture(id) {
            "vit_large_patch14_reg4_dinov2" => Some(Self::dinov2_large_reg4()),
            "vit_so400m_patch14_siglip_224" => Some(Self::siglip_so400m_224()),
            _ => None,
        }
    }

    /// The real id's configuration overridden by `timm.create_model` keyword arguments (a
    /// JSON object): `embed_dim`, `depth`, `num_heads`, `mlp_ratio`
    /// (`mlp_hidden = int(embed_dim · mlp_ratio)`, timm's rule; default: the real ratio),
    /// `img_size`, `patch_size`, `reg_tokens`, `init_values` (LayerScale iff not null),
    /// `class_token`, `no_embed_class`, `act_layer` (null: timm's default exact GELU;
    /// `"gelu"`, `"gelu_tanh"`). This is how a small-dimension tower is described
    /// where the real config only names the id. `num_classes`, `global_pool`, `fc_norm`
    /// and `pretrained` are accepted and ignored (they only shape dead heads); any other
    /// key is an error naming it.
    pub fn from_timm_args(id: &str, args: &Value) -> Result<Self, ModelError> {
        let mut cfg = Self::from_timm_id(id).ok_or_else(|| ModelError::Unsupported {
            what: format!("timm model `{id}`"),
            detail: "the Prismatic backbone uses vit_large_patch14_reg4_dinov2 and \
                     vit_so400m_patch14_siglip_224"
                .into(),
        })?;
        let empty = serde_json::Map::new();
        let obj = match args {
            Value::Null => &empty,
            Value::Object(o) => o,
            other => return Err(bad_arg("(arguments)", "a JSON object", other)),
        };
        let real_ratio = cfg.mlp_hidden as f64 / cfg.embed_dim as f64;
        let mut mlp_ratio = None;
        for (key, v) in obj {
            match key.as_str() {
                "embed_dim" => cfg.embed_dim = arg_usize(key, v)?,
                "depth" => cfg.depth = arg_usize(key, v)?,
                "num_heads" => cfg.num_heads = arg_usize(key, v)?,
                "mlp_ratio" => {
                    mlp_ratio = Some(v.as_f64().ok_or_else(|| bad_arg(key, "a number", v))?)
                }
                "img_size" => {
                    cfg.img_size = match v {
                        Value::Array(a) if a.len() == 2 && a[0] == a[1] => arg_usize(key, &a[0])?,
                        _ => arg_usize(key, v)?,
                    }
                }
                "patch_size" => cfg.patch_size = arg_usize(key, v)?,
                "reg_tokens" => cfg.reg_tokens = arg_usize(key, v)?,
                "init_values" => cfg.layer_scale = !v.is_null(),
                "class_token" => cfg.class_token = arg_bool(key, v)?,
                "no_embed_class" => cfg.no_embed_class = arg_bool(key, v)?,
                "act_layer" => {
                    cfg.act = match v.as_str() {
                        None if v.is_null() => cfg.act,
                        Some("gelu") => GeluKind::Erf,
                        Some("gelu_tanh") => GeluKind::Tanh,
                        _ => return Err(bad_arg(key, "null, \"gelu\" or \"gelu_tanh\"", v)),
                    }
                }
                "num_classes" | "global_pool" | "fc_norm" | "pretrained" => {}
                _ => {
                    return Err(ModelError::Unsupported {
                        what: format!("timm model argument `{key}`"),
                        detail: "not one the ViT loader understands".into(),
                    })
                }
            }
        }
        // Python: int(embed_dim * mlp_ratio), in f64. The real SigLIP ratio 3.7362 is not
        // the exact quotient 4304/1152, so a missing ratio keeps the real one per id.
        let ratio = mlp_ratio.unwrap_or(match architecture(id) {
            "vit_so400m_patch14_siglip_224" => 3.7362,
            _ => real_ratio,
        });
        cfg.mlp_hidden = (cfg.embed_dim as f64 * ratio) as usize;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the dimensions fit together (heads divide the width, the image holds whole
    /// patches, at least two blocks so that block `depth − 2` exists).
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |expected: &str, found: String| ModelError::Input {
            what: "ViT configuration".into(),
            expected: expected.into(),
            found,
        };
        if self.embed_dim == 0
            || self.num_heads == 0
            || !self.embed_dim.is_multiple_of(self.num_heads)
        {
            return Err(bad(
                "num_heads dividing embed_dim",
                format!("embed_dim {}, num_heads {}", self.embed_dim, self.num_heads),
            ));
        }
        if self.patch_size == 0 || self.img_size < self.patch_size {
            return Err(bad(
                "an image of at least one patch",
                format!("img_size {}, patch_size {}", self.img_size, self.patch_size),
            ));
        }
        if self.depth < 2 || self.mlp_hidden == 0 {
            return Err(bad(
                "depth ≥ 2 (the readout is block depth−2) and an MLP",
                format!("depth {}, mlp_hidden {}", self.depth, self.mlp_hidden),
            ));
        }
        Ok(())
    }

    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads
    }

    /// Patches per image (`(img / patch)²`).
    pub fn num_patches(&self) -> usize {
        let g = self.img_size / self.patch_size;
        g * g
    }

    /// cls + register tokens.
    pub fn prefix_tokens(&self) -> usize {
        usize::from(self.class_token) + self.reg_tokens
    }

    /// Tokens through the blocks.
    pub fn tokens(&self) -> usize {
        self.prefix_tokens() + self.num_patches()
    }

    /// Rows of `pos_embed` (timm `embed_len`).
    fn pos_len(&self) -> usize {
        if self.no_embed_class {
            self.num_patches()
        } else {
            self.tokens()
        }
    }

    fn layer_shape(&self) -> LayerShape {
        LayerShape {
            hidden: self.embed_dim,
            heads: self.num_heads,
            kv_heads: self.num_heads,
            head_dim: self.head_dim(),
            intermediate: self.mlp_hidden,
            mlp: MlpKind::Plain,
            rope: false,
        }
    }
}

/// Scratch of one encoder call, reused across calls (buffers grow, never shrink).
#[derive(Debug, Default, Clone)]
pub struct VitWorkspace {
    x: Vec<f32>,
    normed: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    attn: Vec<f32>,
    branch: Vec<f32>,
    hidden: Vec<f32>,
}

/// LayerScale `{prefix}.scale_factor` (HF naming) or `{prefix}.gamma` (timm / native
/// Prismatic, `vla-architectures.md` §0.4, §3.5); a missing one is reported by the HF name.
fn load_layer_scale(
    ckpt: &Checkpoint,
    prefix: &str,
    d: usize,
) -> Result<Vec<f32>, CheckpointError> {
    let hf = format!("{prefix}.scale_factor");
    let timm = format!("{prefix}.gamma");
    let name = if !ckpt.contains(&hf) && ckpt.contains(&timm) {
        timm
    } else {
        hf
    };
    ckpt.weight(&name, &[d])?;
    Ok(ckpt.get(&name)?.to_f32_vec())
}

/// `x += scale ⊙ branch` per channel (`scale = None`: plain residual add).
fn residual_add(x: &mut [f32], branch: &[f32], scale: Option<&[f32]>, d: usize) {
    match scale {
        Some(s) => x
            .chunks_exact_mut(d)
            .zip(branch.chunks_exact(d))
            .for_each(|(xr, br)| {
                for ((xv, &bv), &sv) in xr.iter_mut().zip(br).zip(s) {
                    *xv += sv * bv;
                }
            }),
        None => x.iter_mut().zip(branch).for_each(|(xv, &bv)| *xv += bv),
    }
}

/// One timm ViT block (`{prefix}.{norm1, attn.qkv, attn.proj, ls1, norm2, mlp.fc1,
/// mlp.fc2, ls2}`).
#[derive(Clone)]
pub struct VitBlock {
    index: usize,
    norm1: LayerNorm,
    /// `[3D × D]`, rows `[q | k | v]`, head `h` at rows `h·hd ..` inside each third.
    qkv: Tensor,
    qkv_bias: Vec<f32>,
    proj: Linear,
    ls1: Option<Vec<f32>>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Vec<f32>>,
}

impl VitBlock {
    /// Loads block `index` from `{prefix}` (e.g. `vision_backbone.featurizer.blocks.3`).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        index: usize,
        cfg: &VitConfig,
    ) -> Result<Self, CheckpointError> {
        let (d, c) = (cfg.embed_dim, cfg.mlp_hidden);
        let qkv_name = format!("{prefix}.attn.qkv.weight");
        ckpt.weight(&qkv_name, &[3 * d, d])?;
        let ls = |name: &str| -> Result<Option<Vec<f32>>, CheckpointError> {
            cfg.layer_scale
                .then(|| load_layer_scale(ckpt, &format!("{prefix}.{name}"), d))
                .transpose()
        };
        Ok(Self {
            index,
            norm1: LayerNorm::load(ckpt, &format!("{prefix}.norm1"), d)?,
            qkv: ckpt.get(&qkv_name)?.clone(),
            qkv_bias: ckpt
                .get_with_shape(&format!("{prefix}.attn.qkv.bias"), &[3 * d])?
                .to_f32_vec(),
            proj: Linear::load(ckpt, &format!("{prefix}.attn.proj"), d, d, true)?,
            ls1: ls("ls1")?,
            norm2: LayerNorm::load(ckpt, &format!("{prefix}.norm2"), d)?,
            fc1: Linear::load(ckpt, &format!("{prefix}.mlp.fc1"), c, d, true)?,
            fc2: Linear::load(ckpt, &format!("{prefix}.mlp.fc2"), d, c, true)?,
            ls2: ls("ls2")?,
        })
    }

    /// Third `i` (0 q, 1 k, 2 v) of the fused qkv weight: a zero-copy `[D × D]` view.
    fn qkv_part(&self, i: usize, d: usize) -> MatRef<'_> {
        let full = self.qkv.weight_view().expect("float dtype checked at load");
        let part = d * d * full.dtype().size_bytes();
        let bytes = &full.bytes()[i * part..(i + 1) * part];
        MatRef {
            data: WeightView::new(bytes, full.dtype()).expect("whole elements"),
            rows: d,
            cols: d,
        }
    }

    /// Runs the block on the residual stream `x` (`[t × D]`) in place.
    ///
    /// q, k and v are three GEMMs over zero-copy row thirds of the fused weight, each
    /// writing the contiguous `[t × D]` buffer the attention kernel takes — no
    /// de-interleave pass, no kept-row index lists.
    pub fn forward(
        &self,
        cpu: &Cpu,
        cfg: &VitConfig,
        x: &mut [f32],
        t: usize,
        ws: &mut VitWorkspace,
    ) -> Result<(), ModelError> {
        let (d, c) = (cfg.embed_dim, cfg.mlp_hidden);
        let err = |what: &str| ModelError::kernel(format!("vit.blocks.{}.{what}", self.index));
        for buf in [
            &mut ws.normed,
            &mut ws.q,
            &mut ws.k,
            &mut ws.v,
            &mut ws.attn,
            &mut ws.branch,
        ] {
            buf.resize(t * d, 0.0);
        }
        ws.hidden.resize(t * c, 0.0);

        self.norm1
            .apply(cpu, x, d, cfg.ln_eps, &mut ws.normed)
            .map_err(err("norm1"))?;
        for (i, out) in [&mut ws.q, &mut ws.k, &mut ws.v].into_iter().enumerate() {
            let op = WeightOperand::row_major(self.qkv_part(i, d));
            gemm(
                cpu,
                &ws.normed,
                t,
                op,
                Some(&self.qkv_bias[i * d..(i + 1) * d]),
                out,
            )
            .map_err(err("attn.qkv"))?;
        }
        let params = AttentionParams::new(
            HeadLayout::dense(cfg.num_heads, cfg.num_heads, cfg.head_dim()),
            Mask::Full,
        );
        attention(cpu, &params, &ws.q, &ws.k, &ws.v, t, t, &mut ws.attn, None)
            .map_err(err("attn"))?;
        self.proj
            .forward(cpu, &ws.attn, t, None, &mut ws.branch)
            .map_err(err("attn.proj"))?;
        residual_add(x, &ws.branch, self.ls1.as_deref(), d);

        self.norm2
            .apply(cpu, x, d, cfg.ln_eps, &mut ws.normed)
            .map_err(err("norm2"))?;
        self.fc1
            .forward(cpu, &ws.normed, t, None, &mut ws.hidden)
            .map_err(err("mlp.fc1"))?;
        activate(cpu, cfg.act.activation(), &mut ws.hidden);
        self.fc2
            .forward(cpu, &ws.hidden, t, None, &mut ws.branch)
            .map_err(err("mlp.fc2"))?;
        residual_add(x, &ws.branch, self.ls2.as_deref(), d);
        Ok(())
    }
}

/// A timm ViT up to block `depth − 2` (the Prismatic readout).
#[derive(Clone)]
pub struct VitEncoder {
    cfg: VitConfig,
    /// Conv2d weight `[D, 3, p, p]`, read as `[D × 3p²]`.
    patch_weight: Tensor,
    patch_bias: Tensor,
    /// `[pos_len × D]`.
    pos_embed: Vec<f32>,
    /// `[D]` when `class_token`.
    cls_token: Option<Vec<f32>>,
    /// `[reg_tokens × D]`.
    reg_token: Vec<f32>,
    blocks: Vec<VitBlock>,
}

impl VitEncoder {
    /// Loads `{prefix}.{patch_embed.proj, pos_embed, cls_token, reg_token}` and blocks
    /// `0 ..= depth − 2`. Later blocks, `norm` and `attn_pool` are neither required nor read.
    ///
    /// Panics if `cfg` fails [`VitConfig::validate`] (configs from
    /// [`VitConfig::from_timm_args`] are validated).
    pub fn load(ckpt: &Checkpoint, prefix: &str, cfg: VitConfig) -> Result<Self, CheckpointError> {
        if let Err(e) = cfg.validate() {
            panic!("VitEncoder::load({prefix}): {e}");
        }
        let (d, p) = (cfg.embed_dim, cfg.patch_size);
        let name = |n: &str| format!("{prefix}.{n}");
        ckpt.weight(&name("patch_embed.proj.weight"), &[d, 3, p, p])?;
        ckpt.weight(&name("patch_embed.proj.bias"), &[d])?;
        let cls_token = cfg
            .class_token
            .then(|| {
                Ok::<_, CheckpointError>(
                    ckpt.get_with_shape(&name("cls_token"), &[1, 1, d])?
                        .to_f32_vec(),
                )
            })
            .transpose()?;
        let reg_token = if cfg.reg_tokens > 0 {
            ckpt.get_with_shape(&name("reg_token"), &[1, cfg.reg_tokens, d])?
                .to_f32_vec()
        } else {
            Vec::new()
        };
        let blocks = (0..cfg.depth - 1)
            .map(|i| VitBlock::load(ckpt, &name(&format!("blocks.{i}")), i, &cfg))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            patch_weight: ckpt.get(&name("patch_embed.proj.weight"))?.clone(),
            patch_bias: ckpt.get(&name("patch_embed.proj.bias"))?.clone(),
            pos_embed: ckpt
                .get_with_shape(&name("pos_embed"), &[1, cfg.pos_len(), d])?
                .to_f32_vec(),
            cls_token,
            reg_token,
            blocks,
            cfg,
        })
    }

    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// [`Self::forward_features_with`] with a fresh workspace.
    pub fn forward_features(
        &self,
        cpu: &Cpu,
        image: &[f32],
        out: &mut [f32],
    ) -> Result<(), ModelError> {
        self.forward_features_with(cpu, image, &mut VitWorkspace::default(), out)
    }

    /// `image`: CHW f32 `[3 × img × img]`, normalized. `out`: `[num_patches × D]`, the
    /// output of block `depth − 2`, no final norm, prefix tokens stripped.
    pub fn forward_features_with(
        &self,
        cpu: &Cpu,
        image: &[f32],
        ws: &mut VitWorkspace,
        out: &mut [f32],
    ) -> Result<(), ModelError> {
        let cfg = &self.cfg;
        let (d, np, pre) = (cfg.embed_dim, cfg.num_patches(), cfg.prefix_tokens());
        let img = cfg.img_size;
        for (what, want, got) in [
            ("image", 3 * img * img, image.len()),
            ("features", np * d, out.len()),
        ] {
            if want != got {
                return Err(ModelError::Input {
                    what: format!("ViT {what} buffer"),
                    expected: format!("{want} values"),
                    found: format!("{got}"),
                });
            }
        }
        let t = cfg.tokens();
        let mut x = std::mem::take(&mut ws.x);
        x.resize(t * d, 0.0);

        let grid = PatchGrid {
            channels: 3,
            height: img,
            width: img,
            patch: cfg.patch_size,
        };
        let weight = MatRef {
            data: self
                .patch_weight
                .weight_view()
                .expect("float dtype checked at load"),
            rows: d,
            cols: grid.patch_len(),
        };
        let bias = self
            .patch_bias
            .weight_view()
            .expect("float dtype checked at load");
        patch_embed(cpu, image, &grid, weight, Some(bias), &mut x[pre * d..])
            .map_err(ModelError::kernel("vit.patch_embed"))?;
        // timm `_pos_embed`: no_embed_class adds pos to the patches before the prefix
        // tokens are prepended; otherwise pos covers prefix + patches.
        if let Some(cls) = &self.cls_token {
            x[..d].copy_from_slice(cls);
        }
        let reg_start = usize::from(cfg.class_token) * d;
        x[reg_start..pre * d].copy_from_slice(&self.reg_token);
        let pos_start = if cfg.no_embed_class { pre * d } else { 0 };
        x[pos_start..]
            .iter_mut()
            .zip(&self.pos_embed)
            .for_each(|(v, p)| *v += p);

        let result = self
            .blocks
            .iter()
            .try_for_each(|b| b.forward(cpu, cfg, &mut x, t, ws));
        if result.is_ok() {
            out.copy_from_slice(&x[pre * d..]);
        }
        ws.x = x;
        result
    }

    /// FLOPs of one image (patch embedding and the blocks actually run).
    pub fn flops(&self) -> u64 {
        let cfg = &self.cfg;
        let (t, d) = (cfg.tokens(), cfg.embed_dim);
        let patch = linear_flops(cfg.num_patches(), 3 * cfg.patch_size * cfg.patch_size, d);
        let shape = cfg.layer_shape();
        let layer_scale = if cfg.layer_scale { 2 * t * d } else { 0 };
        let block = layer_flops(&shape, t, t, cfg.num_heads, cfg.mlp_hidden)
            + (layer_scale + 2 * t * d) as u64; // LayerScale and residual adds
        patch + block * self.blocks.len() as u64
    }
}
