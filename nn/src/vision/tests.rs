//! The timm ViT encoder and the Prismatic fused backbone against a naive f64 reference on
//! small random weights (awkward widths, head dims 8 and 9, 4 and 9 patches, depth 3 so the
//! readout is block 1).
//!
//! Tolerance: max |Rust − f64 reference| ≤ 2e-5 · max |reference| per output tensor (f32
//! accumulation over ≤ 3 blocks; GELU-erf and exp are within ~1e-6 relative).

use std::collections::HashMap;
use std::path::Path;

use ecovla_core::model::prepare;
use ecovla_core::ModelError;
use ecovla_kernels::{Device, Packing, Tensor, View, ViewMut};
use serde_json::json;

use super::prismatic::{PrismaticVision, PrismaticVisionConfig};
use super::vit::{GeluKind, VitConfig, VitEncoder};
use ecovla_checkpoint::{Checkpoint, CheckpointError};

/// The encoder's features for one image, on a prepared CPU device of `threads` workers.
fn encode(enc: &mut VitEncoder, threads: usize, img: &[f32]) -> Vec<f32> {
    let dev = Device::cpu(Some(threads));
    prepare(enc, &dev, Packing::InPlace).unwrap();
    let cfg = *enc.config();
    let mut out = vec![0.0; cfg.num_patches() * cfg.embed_dim];
    let image = View::host(img, cfg.img_size).unwrap();
    let mut ws = super::vit::VitWorkspace::default();
    enc.forward_features(
        &dev,
        image,
        &mut ws,
        ViewMut::host(&mut out, cfg.embed_dim).unwrap(),
    )
    .unwrap();
    out
}

const TOL: f64 = 2e-5;

/// Deterministic uniform values in [-scale, scale], seeded per tensor name.
fn values(n: usize, name: &str, scale: f32) -> Vec<f32> {
    let mut s = name.bytes().fold(0x9e37_79b9_7f4a_7c15u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

#[derive(Clone, Copy, PartialEq)]
enum Store {
    F32,
    Bf16,
}

/// Tensors by name (values already rounded to the stored dtype) and their shapes.
#[derive(Default)]
struct Weights {
    w: HashMap<String, Vec<f32>>,
    shapes: HashMap<String, Vec<usize>>,
}

impl Weights {
    /// Adds a tensor with unit-gain values (`docs/architectures.md#reference-fixtures`): `scale` is the
    /// half-width of the uniform distribution; bf16 storage rounds them.
    fn add(&mut self, name: &str, shape: &[usize], scale: f32, offset: f32, store: Store) {
        let n = shape.iter().product();
        let mut v: Vec<f32> = values(n, name, scale).iter().map(|x| x + offset).collect();
        if store == Store::Bf16 {
            v.iter_mut()
                .for_each(|x| *x = half::bf16::from_f32(*x).to_f32());
        }
        self.w.insert(name.to_string(), v);
        self.shapes.insert(name.to_string(), shape.to_vec());
    }

    fn linear(&mut self, prefix: &str, out: usize, inp: usize, store: Store) {
        let a = (3.0 / inp as f32).sqrt();
        self.add(&format!("{prefix}.weight"), &[out, inp], a, 0.0, store);
        self.add(&format!("{prefix}.bias"), &[out], 0.05, 0.0, store);
    }

    fn get(&self, name: &str) -> &[f32] {
        &self.w[name]
    }

    fn write(&self, dir: &Path, store: Store, skip: &[&str]) -> Checkpoint {
        let dtype = match store {
            Store::F32 => safetensors::Dtype::F32,
            Store::Bf16 => safetensors::Dtype::BF16,
        };
        let bytes: Vec<(String, Vec<u8>)> = self
            .w
            .iter()
            .filter(|(n, _)| !skip.contains(&n.as_str()))
            .map(|(n, v)| {
                let b = match store {
                    Store::F32 => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    Store::Bf16 => v
                        .iter()
                        .flat_map(|x| half::bf16::from_f32(*x).to_le_bytes())
                        .collect(),
                };
                (n.clone(), b)
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
            .iter()
            .map(|(n, b)| {
                let view =
                    safetensors::tensor::TensorView::new(dtype, self.shapes[n].clone(), b).unwrap();
                (n.clone(), view)
            })
            .collect();
        let path = dir.join("model.safetensors");
        safetensors::tensor::serialize_to_file(views, None::<HashMap<String, String>>, &path)
            .unwrap();
        Checkpoint::open(&path).unwrap()
    }
}

/// A timm ViT's tensors under `prefix` (all `depth` blocks and the final norm, like a real
/// checkpoint).
fn add_vit(w: &mut Weights, prefix: &str, cfg: &VitConfig, store: Store) {
    let (d, c, p) = (cfg.embed_dim, cfg.mlp_hidden, cfg.patch_size);
    let emb = if cfg.no_embed_class {
        cfg.num_patches()
    } else {
        cfg.tokens()
    };
    w.add(
        &format!("{prefix}.patch_embed.proj.weight"),
        &[d, 3, p, p],
        (3.0 / (3 * p * p) as f32).sqrt(),
        0.0,
        store,
    );
    w.add(
        &format!("{prefix}.patch_embed.proj.bias"),
        &[d],
        0.05,
        0.0,
        store,
    );
    w.add(
        &format!("{prefix}.pos_embed"),
        &[1, emb, d],
        0.5,
        0.0,
        store,
    );
    if cfg.class_token {
        w.add(&format!("{prefix}.cls_token"), &[1, 1, d], 0.5, 0.0, store);
    }
    if cfg.reg_tokens > 0 {
        w.add(
            &format!("{prefix}.reg_token"),
            &[1, cfg.reg_tokens, d],
            0.5,
            0.0,
            store,
        );
    }
    for i in 0..cfg.depth {
        let b = format!("{prefix}.blocks.{i}");
        for n in ["norm1", "norm2"] {
            w.add(&format!("{b}.{n}.weight"), &[d], 0.2, 1.0, store);
            w.add(&format!("{b}.{n}.bias"), &[d], 0.05, 0.0, store);
        }
        w.linear(&format!("{b}.attn.qkv"), 3 * d, d, store);
        w.linear(&format!("{b}.attn.proj"), d, d, store);
        w.linear(&format!("{b}.mlp.fc1"), c, d, store);
        w.linear(&format!("{b}.mlp.fc2"), d, c, store);
        if cfg.layer_scale {
            w.add(&format!("{b}.ls1.scale_factor"), &[d], 0.4, 0.6, store);
            w.add(&format!("{b}.ls2.scale_factor"), &[d], 0.4, 0.6, store);
        }
    }
    w.add(&format!("{prefix}.norm.weight"), &[d], 0.2, 1.0, store);
    w.add(&format!("{prefix}.norm.bias"), &[d], 0.05, 0.0, store);
}

// ---- f64 reference --------------------------------------------------------------------

fn erf(x: f64) -> f64 {
    let z = x.abs();
    let r = if z < 2.0 {
        // Taylor series: 2/√π Σ (−1)ⁿ z^(2n+1) / (n! (2n+1)).
        let (mut term, mut sum) = (z, z);
        for n in 1..60 {
            term *= -z * z / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc continued fraction, evaluated bottom-up.
        let mut t = z;
        for k in (1..120).rev() {
            t = z + (k as f64 / 2.0) / t;
        }
        1.0 - (-z * z).exp() / std::f64::consts::PI.sqrt() / t
    };
    r.copysign(x)
}

fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))
}

/// `x[m × in] · Wᵀ + b`.
fn linear(x: &[f64], m: usize, w: &[f32], b: &[f32]) -> Vec<f64> {
    let (n, k) = (b.len(), x.len() / m);
    let mut y = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let dot: f64 = (0..k).map(|l| x[i * k + l] * w[j * k + l] as f64).sum();
            y[i * n + j] = dot + b[j] as f64;
        }
    }
    y
}

fn layer_norm(x: &[f64], d: usize, w: &[f32], b: &[f32], eps: f64) -> Vec<f64> {
    let mut y = x.to_vec();
    for row in y.chunks_exact_mut(d) {
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
        for (i, v) in row.iter_mut().enumerate() {
            *v = (*v - mean) / (var + eps).sqrt() * w[i] as f64 + b[i] as f64;
        }
    }
    y
}

/// timm `VisionTransformer.get_intermediate_layers(n={depth-2}, norm=False)`, prefix tokens
/// stripped, written from the timm source independently of the Rust code.
fn reference_vit(w: &Weights, prefix: &str, cfg: &VitConfig, image: &[f32]) -> Vec<f64> {
    let g = |n: &str| w.get(&format!("{prefix}.{n}"));
    let (d, p, img) = (cfg.embed_dim, cfg.patch_size, cfg.img_size);
    let gw = img / p;
    let np = gw * gw;
    // Conv2d(3, D, p, stride p) → flatten(2).transpose(1, 2).
    let (cw, cb) = (g("patch_embed.proj.weight"), g("patch_embed.proj.bias"));
    let mut patches = vec![0.0f64; np * d];
    for n in 0..np {
        let (py, px) = (n / gw, n % gw);
        for o in 0..d {
            let mut s = cb[o] as f64;
            for c in 0..3 {
                for ky in 0..p {
                    for kx in 0..p {
                        let pix = image[(c * img + py * p + ky) * img + px * p + kx] as f64;
                        s += pix * cw[((o * 3 + c) * p + ky) * p + kx] as f64;
                    }
                }
            }
            patches[n * d + o] = s;
        }
    }
    let pos = g("pos_embed");
    let mut prefix_rows: Vec<f64> = Vec::new();
    if cfg.class_token {
        prefix_rows.extend(g("cls_token").iter().map(|&v| v as f64));
    }
    if cfg.reg_tokens > 0 {
        prefix_rows.extend(g("reg_token").iter().map(|&v| v as f64));
    }
    let mut x: Vec<f64>;
    if cfg.no_embed_class {
        patches
            .iter_mut()
            .zip(pos)
            .for_each(|(v, &q)| *v += q as f64);
        x = prefix_rows;
        x.extend(patches);
    } else {
        x = prefix_rows;
        x.extend(patches);
        x.iter_mut().zip(pos).for_each(|(v, &q)| *v += q as f64);
    }
    let t = x.len() / d;
    let (h, hd) = (cfg.num_heads, cfg.head_dim());
    let eps = cfg.ln_eps as f64;
    for i in 0..cfg.depth - 1 {
        let b = |n: &str| g(&format!("blocks.{i}.{n}"));
        // qkv.reshape(B, N, 3, H, hd).permute(2, 0, 3, 1, 4)
        let hn = layer_norm(&x, d, b("norm1.weight"), b("norm1.bias"), eps);
        let qkv = linear(&hn, t, b("attn.qkv.weight"), b("attn.qkv.bias"));
        let at = |tok: usize, which: usize, head: usize, c: usize| {
            qkv[tok * 3 * d + which * d + head * hd + c]
        };
        let mut o = vec![0.0; t * d];
        for head in 0..h {
            for qi in 0..t {
                let scores: Vec<f64> = (0..t)
                    .map(|kj| {
                        (0..hd)
                            .map(|c| at(qi, 0, head, c) * at(kj, 1, head, c))
                            .sum::<f64>()
                            / (hd as f64).sqrt()
                    })
                    .collect();
                let mx = scores.iter().cloned().fold(f64::MIN, f64::max);
                let e: Vec<f64> = scores.iter().map(|s| (s - mx).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..hd {
                    o[qi * d + head * hd + c] =
                        (0..t).map(|kj| e[kj] / z * at(kj, 2, head, c)).sum();
                }
            }
        }
        let a = linear(&o, t, b("attn.proj.weight"), b("attn.proj.bias"));
        for (k, v) in x.iter_mut().enumerate() {
            let ls = if cfg.layer_scale {
                b("ls1.scale_factor")[k % d] as f64
            } else {
                1.0
            };
            *v += ls * a[k];
        }
        let hn = layer_norm(&x, d, b("norm2.weight"), b("norm2.bias"), eps);
        let mut f = linear(&hn, t, b("mlp.fc1.weight"), b("mlp.fc1.bias"));
        f.iter_mut().for_each(|v| *v = gelu(*v));
        let m = linear(&f, t, b("mlp.fc2.weight"), b("mlp.fc2.bias"));
        for (k, v) in x.iter_mut().enumerate() {
            let ls = if cfg.layer_scale {
                b("ls2.scale_factor")[k % d] as f64
            } else {
                1.0
            };
            *v += ls * m[k];
        }
    }
    x[cfg.prefix_tokens() * d..].to_vec()
}

fn reference_projector(w: &Weights, names: [&str; 3], x: &[f64], m: usize) -> Vec<f64> {
    let l = |n: &str, x: &[f64]| {
        linear(
            x,
            m,
            w.get(&format!("{n}.weight")),
            w.get(&format!("{n}.bias")),
        )
    };
    let mut a = l(names[0], x);
    a.iter_mut().for_each(|v| *v = gelu(*v));
    let mut b = l(names[1], &a);
    b.iter_mut().for_each(|v| *v = gelu(*v));
    l(names[2], &b)
}

fn assert_close(what: &str, got: &[f32], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f64, |m, (g, w)| m.max((*g as f64 - w).abs()));
    assert!(
        err <= TOL * scale,
        "{what}: max abs error {err:.3e} > {TOL:e} × max |ref| {scale:.3}"
    );
}

// ---- configurations -------------------------------------------------------------------

/// DINOv2-style: cls + 2 registers, LayerScale, pos added before the prefix.
fn dino_cfg() -> VitConfig {
    let args = json!({"embed_dim": 24, "depth": 3, "num_heads": 3, "mlp_ratio": 2.55,
                      "img_size": 28, "patch_size": 14, "reg_tokens": 2, "init_values": 1e-5});
    VitConfig::from_timm_args("vit_large_patch14_reg4_dinov2.lvd142m", &args).unwrap()
}

/// SigLIP-style: no prefix tokens, no LayerScale, 3×3 patches, head_dim 9.
fn siglip_cfg() -> VitConfig {
    let args = json!({"embed_dim": 36, "depth": 3, "num_heads": 4, "img_size": 42,
                      "patch_size": 14});
    VitConfig::from_timm_args("vit_so400m_patch14_siglip_224", &args).unwrap()
}

fn image(cfg: &VitConfig, seed: &str) -> Vec<f32> {
    values(3 * cfg.img_size * cfg.img_size, seed, 2.0)
}

fn check_encoder(cfg: VitConfig, store: Store) {
    let dir = tempfile::tempdir().unwrap();
    let mut w = Weights::default();
    add_vit(&mut w, "vit", &cfg, store);
    let ckpt = w.write(dir.path(), store, &[]);
    let mut enc = VitEncoder::load(&ckpt, "vit", cfg).unwrap();
    let img = image(&cfg, "image");
    let out = encode(&mut enc, 2, &img);
    assert_close("features", &out, &reference_vit(&w, "vit", &cfg, &img));
}

#[test]
fn timm_args_override_the_real_ids() {
    let d = dino_cfg();
    assert_eq!(
        (d.embed_dim, d.depth, d.num_heads, d.mlp_hidden),
        (24, 3, 3, 61)
    );
    assert!(d.class_token && d.no_embed_class && d.layer_scale);
    assert_eq!((d.reg_tokens, d.tokens(), d.act), (2, 7, GeluKind::Erf));
    let s = siglip_cfg();
    // int(36 · 3.7362) = 134; timm's rule also gives 48 → 179, 32 → 119.
    assert_eq!((s.mlp_hidden, s.tokens(), s.layer_scale), (134, 9, false));
    for (dim, want) in [(48, 179), (32, 119)] {
        let c = VitConfig::from_timm_args(
            "vit_so400m_patch14_siglip_224",
            &json!({"embed_dim": dim, "num_heads": 4}),
        )
        .unwrap();
        assert_eq!(c.mlp_hidden, want);
    }
    assert_eq!(
        VitConfig::from_timm_id("vit_so400m_patch14_siglip_224")
            .unwrap()
            .mlp_hidden,
        4304
    );
    let real = VitConfig::from_timm_id("vit_large_patch14_reg4_dinov2").unwrap();
    assert_eq!((real.tokens(), real.mlp_hidden), (261, 4096));
    let no_ls = VitConfig::from_timm_args(
        "vit_large_patch14_reg4_dinov2",
        &json!({"init_values": null}),
    )
    .unwrap();
    assert!(!no_ls.layer_scale);
    let siglip = "vit_so400m_patch14_siglip_224";
    let act = |v| VitConfig::from_timm_args(siglip, &json!({ "act_layer": v })).map(|c| c.act);
    assert_eq!(act(json!(null)).unwrap(), GeluKind::Erf);
    assert_eq!(act(json!("gelu_tanh")).unwrap(), GeluKind::Tanh);
    assert!(act(json!("relu")).is_err());

    let e = VitConfig::from_timm_args("vit_base_patch16_224", &json!({})).unwrap_err();
    assert!(e.to_string().contains("vit_base_patch16_224"), "{e}");
    let e = VitConfig::from_timm_args("vit_so400m_patch14_siglip_224", &json!({"qkv_norm": true}))
        .unwrap_err();
    assert!(e.to_string().contains("qkv_norm"), "{e}");
    let e = VitConfig::from_timm_args("vit_so400m_patch14_siglip_224", &json!({"num_heads": 5}))
        .unwrap_err();
    assert!(e.to_string().contains("num_heads"), "{e}");
}

#[test]
fn dino_style_encoder_matches_reference() {
    check_encoder(dino_cfg(), Store::F32);
}

#[test]
fn siglip_style_encoder_matches_reference() {
    check_encoder(siglip_cfg(), Store::F32);
}

#[test]
fn plain_timm_pos_embed_after_cls_matches_reference() {
    let mut cfg = dino_cfg();
    cfg.no_embed_class = false;
    cfg.reg_tokens = 0;
    check_encoder(cfg, Store::F32);
}

#[test]
fn bf16_weights_match_reference_on_the_same_values() {
    check_encoder(dino_cfg(), Store::Bf16);
    check_encoder(siglip_cfg(), Store::Bf16);
}

#[test]
fn dead_tensors_are_not_required_and_readout_skips_the_last_block() {
    let cfg = dino_cfg();
    let dir = tempfile::tempdir().unwrap();
    let mut w = Weights::default();
    add_vit(&mut w, "vit", &cfg, Store::F32);
    let dead: Vec<String> =
        w.w.keys()
            .filter(|n| n.starts_with("vit.blocks.2.") || n.starts_with("vit.norm."))
            .cloned()
            .collect();
    let dead: Vec<&str> = dead.iter().map(String::as_str).collect();
    let ckpt = w.write(dir.path(), Store::F32, &dead);
    let mut enc = VitEncoder::load(&ckpt, "vit", cfg).unwrap();
    let img = image(&cfg, "image");
    let out = encode(&mut enc, 1, &img);
    assert_close("features", &out, &reference_vit(&w, "vit", &cfg, &img));
}

#[test]
fn layer_scale_may_be_named_gamma() {
    let cfg = dino_cfg();
    let dir = tempfile::tempdir().unwrap();
    let mut w = Weights::default();
    add_vit(&mut w, "vit", &cfg, Store::F32);
    let renamed: Vec<(String, String)> =
        w.w.keys()
            .filter(|n| n.ends_with(".scale_factor"))
            .map(|n| (n.clone(), n.replace(".scale_factor", ".gamma")))
            .collect();
    for (from, to) in &renamed {
        let v = w.w.remove(from).unwrap();
        let s = w.shapes.remove(from).unwrap();
        w.w.insert(to.clone(), v.clone());
        w.shapes.insert(to.clone(), s);
    }
    let ckpt = w.write(dir.path(), Store::F32, &[]);
    for (from, to) in &renamed {
        let v = w.w[to].clone();
        w.w.insert(from.clone(), v);
    }
    let mut enc = VitEncoder::load(&ckpt, "vit", cfg).unwrap();
    let img = image(&cfg, "image");
    let out = encode(&mut enc, 1, &img);
    assert_close("features", &out, &reference_vit(&w, "vit", &cfg, &img));
}

#[test]
fn loader_errors_name_the_tensor_and_shapes() {
    let cfg = dino_cfg();
    let dir = tempfile::tempdir().unwrap();
    let mut w = Weights::default();
    add_vit(&mut w, "vit", &cfg, Store::F32);
    let ckpt = w.write(dir.path(), Store::F32, &["vit.blocks.1.mlp.fc1.bias"]);
    let Err(e) = VitEncoder::load(&ckpt, "vit", cfg) else {
        panic!("loaded without a block tensor")
    };
    assert!(
        matches!(
            e,
            ModelError::Checkpoint(CheckpointError::MissingTensors { .. })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("vit.blocks.1.mlp.fc1.bias"), "{e}");

    let mut wrong = cfg;
    wrong.mlp_hidden = 60;
    let Err(e) = VitEncoder::load(&ckpt, "vit", wrong) else {
        panic!("loaded with the wrong MLP width")
    };
    let msg = e.to_string();
    assert!(
        msg.contains("vit.blocks.0.mlp.fc1.weight")
            && msg.contains("[60, 24]")
            && msg.contains("[61, 24]"),
        "{msg}"
    );
}

#[test]
fn fused_backbone_is_concat_of_both_towers_then_projector() {
    let mut dino = dino_cfg();
    dino.img_size = 42; // 3×3 patches, as SigLIP
    let cfg = PrismaticVisionConfig {
        dino,
        siglip: siglip_cfg(),
        llm_hidden: 20,
    };
    let (v, h, l) = (cfg.vision_dim(), cfg.projector_hidden(), cfg.llm_hidden);
    assert_eq!((v, h), (60, 240));
    let n_images = 2;
    let plane = 3 * 42 * 42;
    let pixels = values(n_images * 2 * plane, "pixels", 2.0);

    for native in [false, true] {
        let (dp, sp, pp, names) = if native {
            (
                "vb.dino_featurizer",
                "vb.siglip_featurizer",
                "projector",
                ["projector.0", "projector.2", "projector.4"],
            )
        } else {
            (
                "vision_backbone.featurizer",
                "vision_backbone.fused_featurizer",
                "projector",
                ["projector.fc1", "projector.fc2", "projector.fc3"],
            )
        };
        let dir = tempfile::tempdir().unwrap();
        let mut w = Weights::default();
        add_vit(&mut w, dp, &cfg.dino, Store::F32);
        add_vit(&mut w, sp, &cfg.siglip, Store::F32);
        w.linear(names[0], h, v, Store::F32);
        w.linear(names[1], l, h, Store::F32);
        w.linear(names[2], l, l, Store::F32);
        let ckpt = w.write(dir.path(), Store::F32, &[]);
        // Packed, two threads run the projector as one part per chunk of rows; in place,
        // or on one thread, as ops over the whole team. Every way gives the same bits.
        let mut runs = Vec::new();
        for (threads, packing) in [
            (2, Packing::InPlace),
            (2, Packing::PackIfNoLarger),
            (1, Packing::PackIfNoLarger),
        ] {
            let dev = Device::cpu(Some(threads));
            let mut model = if native {
                PrismaticVision::load_with_prefixes(&ckpt, dp, sp, pp, cfg).unwrap()
            } else {
                PrismaticVision::load(&ckpt, cfg).unwrap()
            };
            assert_eq!(model.patches_per_image(), 9);
            prepare(&mut model, &dev, packing).unwrap();
            let (mut features, mut projected) = (Tensor::default(), Tensor::default());
            let pixel_values = Tensor::from_f32(vec![n_images * 6, 42, 42], &pixels).unwrap();
            model
                .forward(
                    &dev,
                    &pixel_values,
                    n_images,
                    &mut Default::default(),
                    &mut features,
                    &mut projected,
                )
                .unwrap();
            assert!(model.flops(2) > model.flops(1));
            runs.push((
                features.to_f32_vec().unwrap(),
                projected.to_f32_vec().unwrap(),
            ));
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (i, run) in runs.iter().enumerate().skip(1) {
            assert_eq!(bits(&run.0), bits(&runs[0].0), "features, run {i}");
            assert_eq!(bits(&run.1), bits(&runs[0].1), "projector, run {i}");
        }
        let (features, projected) = runs.swap_remove(0);
        let mut want = Vec::new();
        for image in pixels.chunks_exact(2 * plane) {
            let a = reference_vit(&w, dp, &cfg.dino, &image[..plane]);
            let b = reference_vit(&w, sp, &cfg.siglip, &image[plane..]);
            for (ra, rb) in a
                .chunks_exact(cfg.dino.embed_dim)
                .zip(b.chunks_exact(cfg.siglip.embed_dim))
            {
                want.extend_from_slice(ra);
                want.extend_from_slice(rb);
            }
        }
        assert_close("vision.features", &features, &want);
        let m = n_images * 9;
        assert_close(
            "projector.out",
            &projected,
            &reference_projector(&w, names, &want, m),
        );
    }
}

#[test]
fn reference_erf_is_accurate() {
    // erf(0.5), erf(1), erf(2.5), erf(4) to 1e-15.
    for (x, want) in [
        (0.5, 0.520_499_877_813_046_5),
        (1.0, 0.842_700_792_949_714_9),
        (2.5, 0.999_593_047_982_555),
        (4.0, 0.999_999_984_582_742_1),
    ] {
        assert!((erf(x) - want).abs() < 1e-14, "erf({x}) = {}", erf(x));
        assert!((erf(-x) + want).abs() < 1e-14);
    }
}
