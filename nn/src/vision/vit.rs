//! timm `VisionTransformer` as Prismatic reads it (`docs/architectures.md#prismatic-vision`): patch
//! embedding, prefix tokens and position embedding, pre-norm blocks
//! `x += ls1 ⊙ attn(norm1(x)); x += ls2 ⊙ mlp(norm2(x))`, and the readout of block
//! `depth − 2` without the final norm, prefix tokens stripped. The last block, the final
//! norm and SigLIP's MAP head are dead at inference and never loaded.
//!
//! Layouts: the residual stream is `[tokens × D]` row-major, prefix tokens first
//! (cls, then registers), then patches in row-major grid order.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::{Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Activation, AttentionParams, Heads, Mask, PatchGrid};
use ecovla_kernels::{Device, Role, Tensor, View, ViewMut, Weight};
use serde_json::Value;

use crate::layer_norm::LayerNorm;
use crate::linear::Linear;
use crate::param;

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
    x: Tensor,
    normed: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    attn: Tensor,
    branch: Tensor,
    hidden: Tensor,
}

/// LayerScale `{prefix}.scale_factor` (HF naming) or `{prefix}.gamma` (timm / native
/// Prismatic, `docs/architectures.md`); a missing one is reported by the HF name.
fn load_layer_scale(ckpt: &Checkpoint, prefix: &str, d: usize) -> Result<Weight, ModelError> {
    let hf = format!("{prefix}.scale_factor");
    let timm = format!("{prefix}.gamma");
    let name = if !ckpt.contains(&hf) && ckpt.contains(&timm) {
        timm
    } else {
        hf
    };
    param::load(ckpt, &name, &[d], Role::Values)
}

/// `x += scale ⊙ branch` per channel (`scale = None`: plain residual add).
fn residual_add(
    device: &Device,
    x: &mut Tensor,
    branch: &Tensor,
    scale: Option<&Weight>,
) -> Result<(), ecovla_kernels::KernelError> {
    match scale {
        Some(s) => ops::add_scaled(device, x.view_mut(), branch.view(), s),
        None => ops::add(device, x.view_mut(), branch.view()),
    }
}

/// One timm ViT block (`{prefix}.{norm1, attn.qkv, attn.proj, ls1, norm2, mlp.fc1,
/// mlp.fc2, ls2}`).
#[derive(Clone, Debug)]
pub struct VitBlock {
    index: usize,
    norm1: LayerNorm,
    /// q, k and v: zero-copy row thirds `[q | k | v]` of the fused `attn.qkv` weight and
    /// bias (head `h` at rows `h·hd ..` inside each third).
    qkv: [Linear; 3],
    proj: Linear,
    ls1: Option<Weight>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Weight>,
}

impl VitBlock {
    /// Loads block `index` from `{prefix}` (e.g. `vision_backbone.featurizer.blocks.3`).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        index: usize,
        cfg: &VitConfig,
    ) -> Result<Self, ModelError> {
        let (d, c) = (cfg.embed_dim, cfg.mlp_hidden);
        let ls = |name: &str| -> Result<Option<Weight>, ModelError> {
            cfg.layer_scale
                .then(|| load_layer_scale(ckpt, &format!("{prefix}.{name}"), d))
                .transpose()
        };
        Ok(Self {
            index,
            norm1: LayerNorm::load(ckpt, &format!("{prefix}.norm1"), d, cfg.ln_eps)?,
            qkv: Linear::load_fused_qkv(ckpt, &format!("{prefix}.attn.qkv"), d)?,
            proj: Linear::load(ckpt, &format!("{prefix}.attn.proj"), d, d, true)?,
            ls1: ls("ls1")?,
            norm2: LayerNorm::load(ckpt, &format!("{prefix}.norm2"), d, cfg.ln_eps)?,
            fc1: Linear::load(ckpt, &format!("{prefix}.mlp.fc1"), c, d, true)?,
            fc2: Linear::load(ckpt, &format!("{prefix}.mlp.fc2"), d, c, true)?,
            ls2: ls("ls2")?,
        })
    }

    /// Runs the block on the residual stream `x` (`[t × D]`) in place.
    ///
    /// q, k and v are three GEMMs over zero-copy row thirds of the fused weight, each
    /// writing the contiguous `[t × D]` buffer the attention op takes — no de-interleave
    /// pass, no kept-row index lists.
    pub fn forward(
        &self,
        device: &Device,
        cfg: &VitConfig,
        x: &mut Tensor,
        ws: &mut VitWorkspace,
    ) -> Result<(), ModelError> {
        let (d, c) = (cfg.embed_dim, cfg.mlp_hidden);
        let t = x.view().row_count();
        let err = |what: &str| ModelError::kernel(format!("vit.blocks.{}.{what}", self.index));
        for buf in [
            &mut ws.normed,
            &mut ws.q,
            &mut ws.k,
            &mut ws.v,
            &mut ws.attn,
            &mut ws.branch,
        ] {
            buf.resize(device, &[t, d])?;
        }
        ws.hidden.resize(device, &[t, c])?;

        self.norm1
            .forward(device, x.view(), ws.normed.view_mut())
            .map_err(err("norm1"))?;
        for (lin, out) in self.qkv.iter().zip([&mut ws.q, &mut ws.k, &mut ws.v]) {
            lin.forward(device, ws.normed.view(), None, out.view_mut())
                .map_err(err("attn.qkv"))?;
        }
        let params = AttentionParams::new(
            Heads::dense(cfg.num_heads, cfg.num_heads, cfg.head_dim()),
            Mask::Full,
        );
        ops::attention(
            device,
            &params,
            ws.q.view(),
            ws.k.view(),
            ws.v.view(),
            ws.attn.view_mut(),
            None,
            None,
        )
        .map_err(err("attn"))?;
        self.proj
            .forward(device, ws.attn.view(), None, ws.branch.view_mut())
            .map_err(err("attn.proj"))?;
        residual_add(device, x, &ws.branch, self.ls1.as_ref()).map_err(err("ls1"))?;

        self.norm2
            .forward(device, x.view(), ws.normed.view_mut())
            .map_err(err("norm2"))?;
        self.fc1
            .forward(device, ws.normed.view(), None, ws.hidden.view_mut())
            .map_err(err("mlp.fc1"))?;
        ops::activate(device, cfg.act.activation(), ws.hidden.view_mut())
            .map_err(err("mlp.act"))?;
        self.fc2
            .forward(device, ws.hidden.view(), None, ws.branch.view_mut())
            .map_err(err("mlp.fc2"))?;
        residual_add(device, x, &ws.branch, self.ls2.as_ref()).map_err(err("ls2"))?;
        Ok(())
    }
}

impl Module for VitBlock {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.norm1.visit(v)?;
        self.qkv.visit(v)?;
        self.proj.visit(v)?;
        self.ls1.visit(v)?;
        self.norm2.visit(v)?;
        self.fc1.visit(v)?;
        self.fc2.visit(v)?;
        self.ls2.visit(v)
    }
}

/// A timm ViT up to block `depth − 2` (the Prismatic readout).
#[derive(Clone, Debug)]
pub struct VitEncoder {
    cfg: VitConfig,
    /// Conv2d weight `[D, 3, p, p]`, read as `[D × 3p²]`.
    patch: Linear,
    /// `[pos_len × D]`.
    pos_embed: Weight,
    /// `[D]` when `class_token`.
    cls_token: Option<Weight>,
    /// `[reg_tokens × D]`, when there are register tokens.
    reg_token: Option<Weight>,
    blocks: Vec<VitBlock>,
}

impl VitEncoder {
    /// Loads `{prefix}.{patch_embed.proj, pos_embed, cls_token, reg_token}` and blocks
    /// `0 ..= depth − 2`. Later blocks, `norm` and `attn_pool` are neither required nor
    /// read. A `cfg` that fails [`VitConfig::validate`] is an error.
    pub fn load(ckpt: &Checkpoint, prefix: &str, cfg: VitConfig) -> Result<Self, ModelError> {
        cfg.validate()?;
        let (d, p) = (cfg.embed_dim, cfg.patch_size);
        let name = |n: &str| format!("{prefix}.{n}");
        let patch = Linear::load_patch_embedding(ckpt, &name("patch_embed.proj"), d, p)?;
        let cls_token = cfg
            .class_token
            .then(|| param::load(ckpt, &name("cls_token"), &[1, 1, d], Role::Values))
            .transpose()?;
        let reg_token = (cfg.reg_tokens > 0)
            .then(|| {
                param::load(
                    ckpt,
                    &name("reg_token"),
                    &[1, cfg.reg_tokens, d],
                    Role::Values,
                )
            })
            .transpose()?;
        let blocks = (0..cfg.depth - 1)
            .map(|i| VitBlock::load(ckpt, &name(&format!("blocks.{i}")), i, &cfg))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            patch,
            pos_embed: param::load(
                ckpt,
                &name("pos_embed"),
                &[1, cfg.pos_len(), d],
                Role::Values,
            )?,
            cls_token,
            reg_token,
            blocks,
            cfg,
        })
    }

    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// `image`: CHW f32 `[3 × img × img]`, normalized. `out`: `[num_patches × D]`, the
    /// output of block `depth − 2`, no final norm, prefix tokens stripped.
    pub fn forward_features(
        &self,
        device: &Device,
        image: View<'_>,
        ws: &mut VitWorkspace,
        out: ViewMut<'_>,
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
        let result = self.embed_and_run(device, image, &mut x, ws, t);
        let result = result.and_then(|()| {
            ops::copy(device, x.rows(pre..t)?, out).map_err(ModelError::kernel("vit.readout"))
        });
        ws.x = x;
        result
    }

    /// Patch embedding, prefix tokens, position embedding and the blocks, into `x`.
    fn embed_and_run(
        &self,
        device: &Device,
        image: View<'_>,
        x: &mut Tensor,
        ws: &mut VitWorkspace,
        t: usize,
    ) -> Result<(), ModelError> {
        let cfg = &self.cfg;
        let (d, pre) = (cfg.embed_dim, cfg.prefix_tokens());
        let img = cfg.img_size;
        x.resize(device, &[t, d])?;
        let grid = PatchGrid {
            channels: 3,
            height: img,
            width: img,
            patch: cfg.patch_size,
        };
        let (weight, bias) = self.patch.weights();
        ops::patch_embed(device, image, &grid, weight, bias, x.rows_mut(pre..t)?)
            .map_err(ModelError::kernel("vit.patch_embed"))?;
        // timm `_pos_embed`: no_embed_class adds pos to the patches before the prefix
        // tokens are prepended; otherwise pos covers prefix + patches.
        let reg_start = usize::from(cfg.class_token);
        if let Some(cls) = &self.cls_token {
            ops::copy_values(device, cls, x.rows_mut(0..1)?)
                .map_err(ModelError::kernel("vit.cls_token"))?;
        }
        if let Some(reg) = &self.reg_token {
            ops::copy_values(device, reg, x.rows_mut(reg_start..pre)?)
                .map_err(ModelError::kernel("vit.reg_token"))?;
        }
        let pos_start = if cfg.no_embed_class { pre } else { 0 };
        ops::add_values(device, x.rows_mut(pos_start..t)?, &self.pos_embed)
            .map_err(ModelError::kernel("vit.pos_embed"))?;
        self.blocks
            .iter()
            .try_for_each(|b| b.forward(device, cfg, x, ws))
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

impl Module for VitEncoder {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.patch.visit(v)?;
        self.pos_embed.visit(v)?;
        self.cls_token.visit(v)?;
        self.reg_token.visit(v)?;
        self.blocks.visit(v)
    }
}
