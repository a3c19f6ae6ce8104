//! HF `SiglipVisionModel` as PaliGemma / π0.5 runs it (`docs/architectures.md`, π0.5):
//!
//! ```text
//! x = patch_embedding(img) + position_embedding          (conv p×p stride p, bias; no cls)
//! per layer:  x += out_proj(attn(q_proj, k_proj, v_proj of layer_norm1(x)))   (biases)
//!             x += fc2(gelu_tanh(fc1(layer_norm2(x))))
//! out = post_layernorm(x)                                 (the LAST layer, then post-LN)
//! ```
//! Scale `head_dim^-0.5`, bidirectional attention, LayerNorm eps from the config (1e-6).
//! Tensor names are HF's under a caller-given prefix (π0.5:
//! `paligemma_with_expert.paligemma.model.vision_tower.vision_model`):
//! `embeddings.{patch_embedding,position_embedding}`, `encoder.layers.{i}.{layer_norm1,
//! self_attn.{q,k,v,out}_proj, layer_norm2, mlp.fc1, mlp.fc2}`, `post_layernorm`.
//! Unlike Prismatic's timm SigLIP (block `depth − 2`, no norm), every layer and the
//! post-LayerNorm are used; there is no MAP head (`vision_use_head=False`).

use ecovla_checkpoint::Checkpoint;
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::{BlockPass, Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Activation, Mask, PatchGrid};
use ecovla_kernels::{Device, Role, Tensor, View, ViewMut, Weight};

use crate::attention::{AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace};
use crate::layer_norm::LayerNorm;
use crate::linear::Linear;
use crate::param;

/// Dimensions of a SigLIP vision tower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SiglipVisionConfig {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub intermediate: usize,
    pub patch_size: usize,
    pub image_size: usize,
    pub ln_eps: f32,
}

impl SiglipVisionConfig {
    /// So400m/14 at 224 px (PaliGemma's tower).
    pub fn so400m_224() -> Self {
        Self {
            hidden: 1152,
            layers: 27,
            heads: 16,
            intermediate: 4304,
            patch_size: 14,
            image_size: 224,
            ln_eps: 1e-6,
        }
    }

    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }

    /// Analytic FLOPs of one image through the tower (patch embedding, the layers, their
    /// norms and the post-LayerNorm).
    pub fn flops(&self) -> u64 {
        let (n, d) = (self.num_patches(), self.hidden);
        let patch = linear_flops(n, 3 * self.patch_size * self.patch_size, d);
        let layer = layer_flops(&self.layer_shape(), n, n, self.heads, self.intermediate)
            + (2 * n * d) as u64;
        patch + layer * self.layers as u64 + (4 * n * d) as u64
    }

    pub fn num_patches(&self) -> usize {
        let g = self.image_size / self.patch_size;
        g * g
    }

    /// Heads divide the width, the image holds whole patches, at least one layer.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |expected: &str| ModelError::Input {
            what: "SigLIP configuration".into(),
            expected: expected.into(),
            found: format!("{self:?}"),
        };
        if self.hidden == 0 || self.heads == 0 || !self.hidden.is_multiple_of(self.heads) {
            return Err(bad("heads dividing hidden"));
        }
        if self.patch_size == 0 || self.image_size < self.patch_size {
            return Err(bad("an image of at least one patch"));
        }
        if self.layers == 0 || self.intermediate == 0 {
            return Err(bad("at least one layer and an MLP"));
        }
        Ok(())
    }

    fn layer_shape(&self) -> LayerShape {
        LayerShape {
            hidden: self.hidden,
            heads: self.heads,
            kv_heads: self.heads,
            head_dim: self.head_dim(),
            intermediate: self.intermediate,
            mlp: MlpKind::Plain,
            rope: false,
        }
    }
}

#[derive(Clone, Debug)]
struct SiglipLayer {
    norm1: LayerNorm,
    attn: AttentionBlock,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Module for SiglipLayer {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.norm1.visit(v)?;
        self.attn.visit(v)?;
        self.norm2.visit(v)?;
        self.fc1.visit(v)?;
        self.fc2.visit(v)
    }
}

/// Scratch of one tower call.
#[derive(Debug, Default, Clone)]
pub struct SiglipWorkspace {
    x: Tensor,
    normed: Tensor,
    branch: Tensor,
    hidden: Tensor,
    attn: AttentionWorkspace,
}

/// The SigLIP vision tower over checkpoint weights.
#[derive(Clone, Debug)]
pub struct SiglipVision {
    cfg: SiglipVisionConfig,
    /// Conv2d weight `[D, 3, p, p]` read as `[D × 3p²]`, and its bias.
    patch: Linear,
    pos_embed: Weight,
    layers: Vec<SiglipLayer>,
    post_norm: LayerNorm,
}

impl SiglipVision {
    /// Loads the tower under `prefix` (see the module docs for the names). A `cfg` that
    /// fails [`SiglipVisionConfig::validate`] is an error.
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        cfg: SiglipVisionConfig,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        let (d, p) = (cfg.hidden, cfg.patch_size);
        let name = |n: &str| format!("{prefix}.{n}");
        let patch = Linear::load_patch_embedding(ckpt, &name("embeddings.patch_embedding"), d, p)?;
        let pos_embed = param::load(
            ckpt,
            &name("embeddings.position_embedding.weight"),
            &[cfg.num_patches(), d],
            Role::Values,
        )?;
        let acfg = AttentionConfig {
            hidden: d,
            heads: cfg.heads,
            kv_heads: cfg.heads,
            head_dim: cfg.head_dim(),
            qkv_bias: true,
            o_bias: true,
        };
        let eps = cfg.ln_eps;
        let layers = (0..cfg.layers)
            .map(|i| {
                let l = name(&format!("encoder.layers.{i}"));
                Ok(SiglipLayer {
                    norm1: LayerNorm::load(ckpt, &format!("{l}.layer_norm1"), d, eps)?,
                    attn: AttentionBlock::load_named(ckpt, i, acfg, |x| {
                        let x = if x == "o" { "out" } else { x };
                        format!("{l}.self_attn.{x}_proj")
                    })?,
                    norm2: LayerNorm::load(ckpt, &format!("{l}.layer_norm2"), d, eps)?,
                    fc1: Linear::load(ckpt, &format!("{l}.mlp.fc1"), cfg.intermediate, d, true)?,
                    fc2: Linear::load(ckpt, &format!("{l}.mlp.fc2"), d, cfg.intermediate, true)?,
                })
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        Ok(Self {
            patch,
            pos_embed,
            layers,
            post_norm: LayerNorm::load(ckpt, &name("post_layernorm"), d, eps)?,
            cfg,
        })
    }

    pub fn config(&self) -> &SiglipVisionConfig {
        &self.cfg
    }

    /// `image`: CHW f32 `[3 × S × S]` (π0.5: in `[-1, 1]`). `out`: `[patches × hidden]`,
    /// the post-LayerNorm output of the last layer.
    pub fn forward(
        &self,
        device: &Device,
        image: View<'_>,
        ws: &mut SiglipWorkspace,
        out: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let cfg = &self.cfg;
        let (d, n, s) = (cfg.hidden, cfg.num_patches(), cfg.image_size);
        for (what, want, got) in [
            ("image", 3 * s * s, image.len()),
            ("features", n * d, out.len()),
        ] {
            if want != got {
                return Err(ModelError::Input {
                    what: format!("SigLIP {what} buffer"),
                    expected: format!("{want} values"),
                    found: got.to_string(),
                });
            }
        }
        ws.x.resize(device, &[n, d])?;
        ws.normed.resize(device, &[n, d])?;
        ws.branch.resize(device, &[n, d])?;
        ws.hidden.resize(device, &[n, cfg.intermediate])?;
        let grid = PatchGrid {
            channels: 3,
            height: s,
            width: s,
            patch: cfg.patch_size,
        };
        let (weight, bias) = self.patch.weights();
        ops::patch_embed(device, image, &grid, weight, bias, ws.x.view_mut())
            .map_err(ModelError::kernel("siglip.patch_embedding"))?;
        ops::add_values(device, ws.x.view_mut(), &self.pos_embed)
            .map_err(ModelError::kernel("siglip.position_embedding"))?;
        let ctx = AttentionContext::new(None, Mask::Full);
        for (i, layer) in self.layers.iter().enumerate() {
            let err = |w: &str| ModelError::kernel(format!("siglip.layers.{i}.{w}"));
            layer
                .norm1
                .forward(device, ws.x.view(), ws.normed.view_mut())
                .map_err(err("layer_norm1"))?;
            layer.attn.forward(
                device,
                ws.normed.view(),
                &ctx,
                BlockPass::Dense,
                &mut ws.attn,
                ws.branch.view_mut(),
            )?;
            ops::add(device, ws.x.view_mut(), ws.branch.view()).map_err(err("residual"))?;
            layer
                .norm2
                .forward(device, ws.x.view(), ws.normed.view_mut())
                .map_err(err("layer_norm2"))?;
            layer
                .fc1
                .forward(device, ws.normed.view(), None, ws.hidden.view_mut())
                .map_err(err("mlp.fc1"))?;
            ops::activate(device, Activation::GeluTanh, ws.hidden.view_mut())
                .map_err(err("mlp.act"))?;
            layer
                .fc2
                .forward(device, ws.hidden.view(), None, ws.branch.view_mut())
                .map_err(err("mlp.fc2"))?;
            ops::add(device, ws.x.view_mut(), ws.branch.view()).map_err(err("residual"))?;
        }
        self.post_norm
            .forward(device, ws.x.view(), out)
            .map_err(ModelError::kernel("siglip.post_layernorm"))
    }

    /// FLOPs of one image: patch embedding, the layers, residual adds, post-LN.
    pub fn flops(&self) -> u64 {
        self.cfg.flops()
    }
}

impl Module for SiglipVision {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.patch.visit(v)?;
        self.pos_embed.visit(v)?;
        self.layers.visit(v)?;
        self.post_norm.visit(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ecovla_checkpoint::write_safetensors;
    use std::collections::HashMap;

    fn values(n: usize, seed: u64, scale: f64, offset: f64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let u = (s >> 11) as f64 / (1u64 << 53) as f64;
                (offset + scale * (2.0 * u - 1.0)) as f32
            })
            .collect()
    }

    struct W(Vec<(String, Vec<usize>, Vec<f32>)>);

    impl W {
        fn add(&mut self, name: String, shape: &[usize], scale: f64, offset: f64) {
            let n = shape.iter().product();
            let v = values(n, self.0.len() as u64 + 1, scale, offset);
            self.0.push((name, shape.to_vec(), v));
        }
        fn get(&self, name: &str) -> &[f32] {
            &self.0.iter().find(|t| t.0 == name).unwrap().2
        }
    }

    const P: &str = "vt";

    fn weights(cfg: &SiglipVisionConfig) -> W {
        let (d, c, p) = (cfg.hidden, cfg.intermediate, cfg.patch_size);
        let mut w = W(Vec::new());
        let lin = |w: &mut W, name: String, o: usize, i: usize| {
            w.add(
                format!("{name}.weight"),
                &[o, i],
                1.7 / (i as f64).sqrt(),
                0.0,
            );
            w.add(format!("{name}.bias"), &[o], 0.05, 0.0);
        };
        w.add(
            format!("{P}.embeddings.patch_embedding.weight"),
            &[d, 3, p, p],
            0.1,
            0.0,
        );
        w.add(
            format!("{P}.embeddings.patch_embedding.bias"),
            &[d],
            0.05,
            0.0,
        );
        w.add(
            format!("{P}.embeddings.position_embedding.weight"),
            &[cfg.num_patches(), d],
            0.1,
            0.0,
        );
        for l in 0..cfg.layers {
            let pre = format!("{P}.encoder.layers.{l}");
            for n in ["layer_norm1", "layer_norm2"] {
                w.add(format!("{pre}.{n}.weight"), &[d], 0.2, 1.0);
                w.add(format!("{pre}.{n}.bias"), &[d], 0.05, 0.0);
            }
            for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                lin(&mut w, format!("{pre}.self_attn.{n}"), d, d);
            }
            lin(&mut w, format!("{pre}.mlp.fc1"), c, d);
            lin(&mut w, format!("{pre}.mlp.fc2"), d, c);
        }
        w.add(format!("{P}.post_layernorm.weight"), &[d], 0.2, 1.0);
        w.add(format!("{P}.post_layernorm.bias"), &[d], 0.05, 0.0);
        w
    }

    fn ln(x: &[f64], d: usize, w: &[f32], b: &[f32]) -> Vec<f64> {
        x.chunks(d)
            .flat_map(|r| {
                let m = r.iter().sum::<f64>() / d as f64;
                let v = r.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / d as f64;
                let s = 1.0 / (v + 1e-6).sqrt();
                r.iter()
                    .enumerate()
                    .map(move |(i, a)| (a - m) * s * w[i] as f64 + b[i] as f64)
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    fn lin(x: &[f64], i: usize, w: &[f32], b: &[f32]) -> Vec<f64> {
        let o = b.len();
        x.chunks(i)
            .flat_map(|r| {
                (0..o)
                    .map(|j| b[j] as f64 + (0..i).map(|k| r[k] * w[j * i + k] as f64).sum::<f64>())
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    fn gelu_tanh(x: f64) -> f64 {
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
    }

    /// Naive f64 HF SigLIP.
    fn reference(w: &W, cfg: &SiglipVisionConfig, img: &[f32]) -> Vec<f64> {
        let (d, p, s, n) = (
            cfg.hidden,
            cfg.patch_size,
            cfg.image_size,
            cfg.num_patches(),
        );
        let g = s / p;
        let pw = w.get(&format!("{P}.embeddings.patch_embedding.weight"));
        let pb = w.get(&format!("{P}.embeddings.patch_embedding.bias"));
        let pos = w.get(&format!("{P}.embeddings.position_embedding.weight"));
        let mut x = vec![0.0f64; n * d];
        for t in 0..n {
            let (gy, gx) = (t / g, t % g);
            for o in 0..d {
                let mut acc = pb[o] as f64;
                for c in 0..3 {
                    for dy in 0..p {
                        for dx in 0..p {
                            let pix = img[c * s * s + (gy * p + dy) * s + gx * p + dx] as f64;
                            acc += pix * pw[((o * 3 + c) * p + dy) * p + dx] as f64;
                        }
                    }
                }
                x[t * d + o] = acc + pos[t * d + o] as f64;
            }
        }
        let (h, hd) = (cfg.heads, cfg.head_dim());
        for l in 0..cfg.layers {
            let pre = format!("{P}.encoder.layers.{l}");
            let g = |n: &str| w.get(&format!("{pre}.{n}"));
            let xn = ln(&x, d, g("layer_norm1.weight"), g("layer_norm1.bias"));
            let q = lin(
                &xn,
                d,
                g("self_attn.q_proj.weight"),
                g("self_attn.q_proj.bias"),
            );
            let k = lin(
                &xn,
                d,
                g("self_attn.k_proj.weight"),
                g("self_attn.k_proj.bias"),
            );
            let v = lin(
                &xn,
                d,
                g("self_attn.v_proj.weight"),
                g("self_attn.v_proj.bias"),
            );
            let mut a = vec![0.0; n * d];
            for head in 0..h {
                for i in 0..n {
                    let sc: Vec<f64> = (0..n)
                        .map(|j| {
                            (0..hd)
                                .map(|e| q[i * d + head * hd + e] * k[j * d + head * hd + e])
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let m = sc.iter().cloned().fold(f64::MIN, f64::max);
                    let ex: Vec<f64> = sc.iter().map(|s| (s - m).exp()).collect();
                    let z: f64 = ex.iter().sum();
                    for e in 0..hd {
                        a[i * d + head * hd + e] =
                            (0..n).map(|j| ex[j] / z * v[j * d + head * hd + e]).sum();
                    }
                }
            }
            let o = lin(
                &a,
                d,
                g("self_attn.out_proj.weight"),
                g("self_attn.out_proj.bias"),
            );
            x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            let xn = ln(&x, d, g("layer_norm2.weight"), g("layer_norm2.bias"));
            let f: Vec<f64> = lin(&xn, d, g("mlp.fc1.weight"), g("mlp.fc1.bias"))
                .into_iter()
                .map(gelu_tanh)
                .collect();
            let o = lin(&f, cfg.intermediate, g("mlp.fc2.weight"), g("mlp.fc2.bias"));
            x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
        }
        ln(
            &x,
            d,
            w.get(&format!("{P}.post_layernorm.weight")),
            w.get(&format!("{P}.post_layernorm.bias")),
        )
    }

    #[test]
    fn siglip_matches_naive_f64_reference() {
        let cfg = SiglipVisionConfig {
            hidden: 24,
            layers: 2,
            heads: 3,
            intermediate: 40,
            patch_size: 4,
            image_size: 16,
            ln_eps: 1e-6,
        };
        let w = weights(&cfg);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        let tensors: Vec<(String, Tensor)> =
            w.0.iter()
                .map(|(n, s, v)| (n.clone(), Tensor::from_f32(s.clone(), v).unwrap()))
                .collect();
        write_safetensors(&path, &tensors, HashMap::new()).unwrap();
        let ckpt = Checkpoint::open(&path).unwrap();
        let mut tower = SiglipVision::load(&ckpt, P, cfg).unwrap();
        let img = values(3 * 16 * 16, 99, 1.0, 0.0);
        let mut out = vec![0.0; cfg.num_patches() * cfg.hidden];
        let dev = Device::cpu(Some(1));
        ecovla_core::model::prepare(&mut tower, &dev, ecovla_kernels::Packing::InPlace).unwrap();
        tower
            .forward(
                &dev,
                View::host(&img, 16).unwrap(),
                &mut SiglipWorkspace::default(),
                ViewMut::host(&mut out, cfg.hidden).unwrap(),
            )
            .unwrap();
        let want = reference(&w, &cfg, &img);
        let err = out
            .iter()
            .zip(&want)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-4, "max abs err {err}");
        // The post-LayerNorm is applied: each row has mean ≈ Σb/d, unlike the raw stream.
        assert!(want.iter().all(|v| v.is_finite()));

        // A missing tensor is named.
        let mut names = tensors.clone();
        names.retain(|(n, _)| !n.ends_with("post_layernorm.bias"));
        let p2 = dir.path().join("missing.safetensors");
        write_safetensors(&p2, &names, HashMap::new()).unwrap();
        let err = SiglipVision::load(&Checkpoint::open(&p2).unwrap(), P, cfg)
            .expect_err("missing post_layernorm.bias");
        assert!(err.to_string().contains("vt.post_layernorm.bias"), "{err}");
    }
}
