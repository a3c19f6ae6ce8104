//! The decoder layer against a naive f64 reference, and sparse passes against the dense
//! pass on explicitly sliced weights.

use std::collections::HashMap;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::eap::{DevicePattern, EnergySet, GroupStructure, PruningPattern};
use ecovla_core::model::{enumerate_blocks, prepare, LlmPass, PrunableBlock};
use ecovla_kernels::ops::{GateActivation, Mask, Rope};
use ecovla_kernels::{Device, Packing, Tensor};

use super::*;

/// Deterministic pseudo-random values in [-scale, scale].
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

fn write_checkpoint(dir: &std::path::Path, tensors: &[NamedTensor]) -> Checkpoint {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            (
                n.clone(),
                s.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let path = dir.join("model.safetensors");
    safetensors::tensor::serialize_to_file(views, None::<HashMap<String, String>>, &path).unwrap();
    Checkpoint::open(&path).unwrap()
}

struct Weights {
    cfg: DecoderLayerConfig,
    w: HashMap<String, Vec<f32>>,
}

/// A tensor to write: name, shape, values.
type NamedTensor = (String, Vec<usize>, Vec<f32>);

fn layer_weights(cfg: DecoderLayerConfig) -> (Weights, Vec<NamedTensor>) {
    let a = cfg.attention;
    let (d, hd, c) = (a.hidden, a.head_dim, cfg.intermediate);
    let specs: Vec<(&str, Vec<usize>)> = vec![
        ("input_layernorm.weight", vec![d]),
        ("post_attention_layernorm.weight", vec![d]),
        ("self_attn.q_proj.weight", vec![a.heads * hd, d]),
        ("self_attn.k_proj.weight", vec![a.kv_heads * hd, d]),
        ("self_attn.v_proj.weight", vec![a.kv_heads * hd, d]),
        ("self_attn.o_proj.weight", vec![d, a.heads * hd]),
        ("mlp.gate_proj.weight", vec![c, d]),
        ("mlp.up_proj.weight", vec![c, d]),
        ("mlp.down_proj.weight", vec![d, c]),
    ];
    let mut w = HashMap::new();
    let mut tensors = Vec::new();
    for (i, (name, shape)) in specs.into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let v = if name.contains("norm") {
            values(n, i as u64, 0.3).iter().map(|x| 1.0 + x).collect()
        } else {
            values(n, 100 + i as u64, 0.4)
        };
        w.insert(name.to_string(), v.clone());
        tensors.push((format!("model.layers.0.{name}"), shape, v));
    }
    (Weights { cfg, w }, tensors)
}

/// Naive f64 decoder layer: full bidirectional attention, RoPE at positions 0..s.
/// `heads`: kept query heads; `channels`: kept MLP channels. Returns (x_out, attn_energy,
/// mlp_energy) with energies over all heads/channels present.
fn reference(
    wt: &Weights,
    x: &[f32],
    s: usize,
    heads: &[usize],
    channels: &[usize],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let cfg = &wt.cfg;
    let a = cfg.attention;
    let (d, hd) = (a.hidden, a.head_dim);
    let w = |n: &str| &wt.w[n];
    let rms = |x: &[f64], g: &[f32]| -> Vec<f64> {
        let mut out = vec![0.0; x.len()];
        for t in 0..s {
            let row = &x[t * d..(t + 1) * d];
            let ms = row.iter().map(|v| v * v).sum::<f64>() / d as f64;
            let inv = 1.0 / (ms + cfg.rms_eps as f64).sqrt();
            for k in 0..d {
                let gain = match cfg.rms_gain {
                    RmsGain::Weight => g[k] as f64,
                    RmsGain::OnePlusWeight => 1.0 + g[k] as f64,
                };
                out[t * d + k] = row[k] * inv * gain;
            }
        }
        out
    };
    // y[t][o] = Σ_k x[t][k] W[o][k] for rows `rows` of W (out × in).
    let proj = |x: &[f64], wm: &[f32], inp: usize, rows: &[usize]| -> Vec<f64> {
        let mut y = vec![0.0; s * rows.len()];
        for t in 0..s {
            for (j, &o) in rows.iter().enumerate() {
                y[t * rows.len() + j] = (0..inp)
                    .map(|k| x[t * inp + k] * wm[o * inp + k] as f64)
                    .sum();
            }
        }
        y
    };
    let rope = |v: &mut [f64], nh: usize| {
        let half = hd / 2;
        for t in 0..s {
            for h in 0..nh {
                let base = t * nh * hd + h * hd;
                for i in 0..half {
                    let f = 1.0 / 10000f64.powf(2.0 * i as f64 / hd as f64);
                    let (sn, cs) = ((t as f64) * f).sin_cos();
                    let (x1, x2) = (v[base + i], v[base + i + half]);
                    v[base + i] = x1 * cs - x2 * sn;
                    v[base + i + half] = x2 * cs + x1 * sn;
                }
            }
        }
    };
    let mut xs: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let h = rms(&xs, w("input_layernorm.weight"));
    let q_rows: Vec<usize> = heads.iter().flat_map(|&h| h * hd..(h + 1) * hd).collect();
    let mha = a.heads == a.kv_heads;
    let kv_heads: Vec<usize> = if mha {
        heads.to_vec()
    } else {
        (0..a.kv_heads).collect()
    };
    let kv_rows: Vec<usize> = kv_heads
        .iter()
        .flat_map(|&h| h * hd..(h + 1) * hd)
        .collect();
    let mut q = proj(&h, w("self_attn.q_proj.weight"), d, &q_rows);
    let mut k = proj(&h, w("self_attn.k_proj.weight"), d, &kv_rows);
    let v = proj(&h, w("self_attn.v_proj.weight"), d, &kv_rows);
    rope(&mut q, heads.len());
    rope(&mut k, kv_heads.len());
    let nq = heads.len();
    let nkv = kv_heads.len();
    let mut att = vec![0.0; s * nq * hd];
    for (p, &hq) in heads.iter().enumerate() {
        let kv = if mha { p } else { hq / (a.heads / a.kv_heads) };
        for i in 0..s {
            let scores: Vec<f64> = (0..s)
                .map(|j| {
                    (0..hd)
                        .map(|e| q[i * nq * hd + p * hd + e] * k[j * nkv * hd + kv * hd + e])
                        .sum::<f64>()
                        / (hd as f64).sqrt()
                })
                .collect();
            let m = scores.iter().cloned().fold(f64::MIN, f64::max);
            let z: f64 = scores.iter().map(|v| (v - m).exp()).sum();
            for e in 0..hd {
                att[i * nq * hd + p * hd + e] = (0..s)
                    .map(|j| (scores[j] - m).exp() / z * v[j * nkv * hd + kv * hd + e])
                    .sum();
            }
        }
    }
    let attn_energy: Vec<f64> = (0..nq * hd)
        .map(|c| (0..s).map(|t| att[t * nq * hd + c].powi(2)).sum())
        .collect();
    let wo = w("self_attn.o_proj.weight");
    let hin = a.heads * hd;
    for t in 0..s {
        for o in 0..d {
            xs[t * d + o] += q_rows
                .iter()
                .enumerate()
                .map(|(j, &col)| att[t * nq * hd + j] * wo[o * hin + col] as f64)
                .sum::<f64>();
        }
    }
    let h2 = rms(&xs, w("post_attention_layernorm.weight"));
    let g = proj(&h2, w("mlp.gate_proj.weight"), d, channels);
    let u = proj(&h2, w("mlp.up_proj.weight"), d, channels);
    let nc = channels.len();
    let act: Vec<f64> = g
        .iter()
        .zip(&u)
        .map(|(&g, &u)| {
            let a = match cfg.activation {
                GateActivation::Silu => g / (1.0 + (-g).exp()),
                _ => {
                    0.5 * g
                        * (1.0
                            + ((2.0 / std::f64::consts::PI).sqrt() * (g + 0.044715 * g * g * g))
                                .tanh())
                }
            };
            a * u
        })
        .collect();
    let mlp_energy: Vec<f64> = (0..nc)
        .map(|c| (0..s).map(|t| act[t * nc + c].powi(2)).sum())
        .collect();
    let wd = w("mlp.down_proj.weight");
    let ci = cfg.intermediate;
    for t in 0..s {
        for o in 0..d {
            xs[t * d + o] += channels
                .iter()
                .enumerate()
                .map(|(j, &col)| act[t * nc + j] * wd[o * ci + col] as f64)
                .sum::<f64>();
        }
    }
    (xs, attn_energy, mlp_energy)
}

fn run_layer(
    layer: &DecoderLayer,
    dev: &Device,
    x: &[f32],
    s: usize,
    pass: LlmPass<'_>,
) -> Vec<f32> {
    let hd = layer.config().attention.head_dim;
    let d = layer.config().attention.hidden;
    let positions: Vec<i64> = (0..s as i64).collect();
    let rope = Rope::new(dev, &positions, hd, 10000.0).unwrap();
    let ctx = AttentionContext::new(Some(&rope), Mask::Full);
    let mut out = Tensor::from_f32(vec![s, d], x).unwrap();
    let mut ws = LayerWorkspace::default();
    let mut pass = pass;
    layer
        .forward(dev, &mut out, &ctx, &mut pass, &mut ws)
        .unwrap();
    out.to_f32_vec().unwrap()
}

/// The layer's output rows, keys and values when only `read` is read (`None`: its keys and
/// values only).
fn run_layer_reading(
    layer: &DecoderLayer,
    dev: &Device,
    x: &[f32],
    s: usize,
    pass: LlmPass<'_>,
    read: Option<std::ops::Range<usize>>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let hd = layer.config().attention.head_dim;
    let d = layer.config().attention.hidden;
    let positions: Vec<i64> = (0..s as i64).collect();
    let rope = Rope::new(dev, &positions, hd, 10000.0).unwrap();
    let ctx = AttentionContext::new(Some(&rope), Mask::Full);
    let mut out = Tensor::from_f32(vec![s, d], x).unwrap();
    let mut ws = LayerWorkspace::default();
    let mut pass = pass;
    let read_rope = read
        .as_ref()
        .map(|r| Rope::new(dev, &positions[r.clone()], hd, 10000.0).unwrap());
    let outputs = match &read {
        Some(rows) => LayerOutputs::Rows {
            rows: rows.clone(),
            rope: read_rope.as_ref(),
        },
        None => LayerOutputs::KeysValues,
    };
    layer
        .forward_reading(dev, &mut out, &ctx, &mut pass, &mut ws, outputs)
        .unwrap();
    let rows = read.unwrap_or(0..s);
    (
        out.rows(rows).unwrap().to_f32_vec().unwrap(),
        ws.attention.k.to_f32_vec().unwrap(),
        ws.attention.v.to_f32_vec().unwrap(),
    )
}

/// A layer read at some rows gives exactly those rows of the whole layer, and the same keys
/// and values; read at none, the keys and values alone, and `x` unchanged.
fn check_reading(layer: &DecoderLayer, dev: &Device, x: &[f32], s: usize, pass: &LlmPass<'_>) {
    let d = layer.config().attention.hidden;
    let again = || match pass {
        LlmPass::Sparse(p) => LlmPass::Sparse(p),
        _ => LlmPass::Dense,
    };
    let (whole, k, v) = run_layer_reading(layer, dev, x, s, again(), Some(0..s));
    assert_eq!(whole, run_layer(layer, dev, x, s, again()));
    for rows in [1..s - 1, s - 1..s, 0..2] {
        let (got, gk, gv) = run_layer_reading(layer, dev, x, s, again(), Some(rows.clone()));
        assert_eq!(got, whole[rows.start * d..rows.end * d], "rows {rows:?}");
        assert_eq!((&gk, &gv), (&k, &v), "keys and values, rows {rows:?}");
    }
    let (unchanged, gk, gv) = run_layer_reading(layer, dev, x, s, again(), None);
    assert_eq!(unchanged, x, "keys and values only: x is not changed");
    assert_eq!((&gk, &gv), (&k, &v), "keys and values only");

    // The attention maps of rows 1 and 2, from the whole layer and from those rows alone.
    let maps = |outputs: Option<std::ops::Range<usize>>| {
        let hd = layer.config().attention.head_dim;
        let positions: Vec<i64> = (0..s as i64).collect();
        let rope = Rope::new(dev, &positions, hd, 10000.0).unwrap();
        let rows_rope = Rope::new(dev, &positions[1..3], hd, 10000.0).unwrap();
        let mut ctx = AttentionContext::new(Some(&rope), Mask::Full);
        let received = [1, 2].map(|r| r - outputs.as_ref().map_or(0, |o| o.start));
        ctx.received_from = &received;
        let outputs = match outputs {
            Some(rows) => LayerOutputs::AttentionMaps {
                rows,
                rope: Some(&rows_rope),
            },
            None => LayerOutputs::All,
        };
        let mut out = Tensor::from_f32(vec![s, d], x).unwrap();
        let (mut ws, mut pass) = (LayerWorkspace::default(), again());
        layer
            .forward_reading(dev, &mut out, &ctx, &mut pass, &mut ws, outputs)
            .unwrap();
        let k = ws.attention.k.to_f32_vec().unwrap();
        (
            ws.attention.received.to_f32_vec().unwrap(),
            k,
            out.to_f32_vec().unwrap(),
        )
    };
    let (want, want_k, _) = maps(None);
    let (got, got_k, out) = maps(Some(1..3));
    assert_eq!((got, got_k), (want, want_k), "attention maps of some rows");
    assert_eq!(out, x, "attention maps only: x is not changed");
}

fn assert_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= tol * scale,
            "{what}[{i}]: got {g}, want {w} (tol {tol}·{scale})"
        );
    }
}

/// Relative tolerance against the f64 reference: f32 accumulation over ≤ 64-term sums
/// through two residual branches.
const TOL: f64 = 2e-5;

fn check_family(cfg: DecoderLayerConfig, s: usize) {
    let dir = tempfile::tempdir().unwrap();
    let (weights, tensors) = layer_weights(cfg);
    let ckpt = write_checkpoint(dir.path(), &tensors);
    let mut layer = DecoderLayer::load(&ckpt, "model.layers.0", 0, cfg).unwrap();
    let dev = Device::cpu(Some(2));
    prepare(&mut layer, &dev, Packing::InPlace).unwrap();
    let blocks = enumerate_blocks(&mut layer).unwrap();
    assert_eq!(blocks.len(), 2, "the attention half, then the MLP half");
    let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
    let d = cfg.attention.hidden;
    let x = values(s * d, 7, 1.0);
    let all_heads: Vec<usize> = (0..cfg.attention.heads).collect();
    let all_channels: Vec<usize> = (0..cfg.intermediate).collect();

    // Dense, and dense while collecting energies: same output, energies as the reference.
    let (want, want_ea, want_em) = reference(&weights, &x, s, &all_heads, &all_channels);
    let got = run_layer(&layer, &dev, &x, s, LlmPass::Dense);
    assert_close(&got, &want, TOL, "dense");
    let hd = cfg.attention.head_dim;
    let mut energies = EnergySet::new(&structures);
    let got_c = run_layer(&layer, &dev, &x, s, LlmPass::Collect(&mut energies));
    assert_eq!(got_c, got, "collecting energies does not change the output");
    assert_close(energies.block(0), &want_ea, TOL, "attention energy");
    assert_close(energies.block(1), &want_em, TOL, "mlp energy");

    // Sparse: kept heads and channels equal the reference on sliced weights.
    let heads: Vec<u32> = (0..cfg.attention.heads as u32)
        .filter(|h| h % 3 != 1)
        .collect();
    let channels: Vec<u32> = (0..cfg.intermediate as u32)
        .filter(|c| c % 4 != 2)
        .collect();
    let hs: Vec<usize> = heads.iter().map(|&h| h as usize).collect();
    let cs: Vec<usize> = channels.iter().map(|&c| c as usize).collect();
    let (want_s, _, _) = reference(&weights, &x, s, &hs, &cs);
    let mut pattern = PruningPattern::dense(&structures);
    pattern.set_kept(0, &heads);
    pattern.set_kept(1, &channels);
    let mut on_device = DevicePattern::dense(&dev, &structures);
    on_device.update(&pattern);
    let got_s = run_layer(&layer, &dev, &x, s, LlmPass::Sparse(&on_device));
    assert_close(&got_s, &want_s, TOL, "sparse");
    check_reading(&layer, &dev, &x, s, &LlmPass::Dense);
    check_reading(&layer, &dev, &x, s, &LlmPass::Sparse(&on_device));

    // Descriptors carry the structure and n_k of the final projections.
    let da = layer.attn.descriptor();
    assert_eq!(da.structure.groups(), cfg.attention.heads);
    assert_eq!(da.weight_stats.l4_squared.len(), cfg.attention.heads * hd);
    let wd = &weights.w["mlp.down_proj.weight"];
    let k = 5;
    let n5: f64 = (0..d)
        .map(|i| (wd[i * cfg.intermediate + k] as f64).powi(4))
        .sum::<f64>()
        .sqrt();
    assert!((layer.mlp.descriptor().weight_stats.l4_squared[k] as f64 - n5).abs() < 1e-6);
}

#[test]
fn llama_layer_matches_the_reference_dense_collecting_and_sparse() {
    // MHA, odd sequence length, head_dim 8.
    check_family(DecoderLayerConfig::llama(32, 4, 4, 40, 1e-5), 7);
}

#[test]
fn gemma_layer_matches_the_reference_dense_collecting_and_sparse() {
    // MQA (1 KV head), RMSNorm 1+w, GeGLU-tanh, head_dim 16 with 3 heads.
    check_family(DecoderLayerConfig::gemma(24, 3, 1, 16, 36, 1e-6), 9);
}

#[test]
fn gqa_layer_prunes_query_heads_only() {
    check_family(DecoderLayerConfig::llama(32, 4, 2, 24, 1e-5), 5);
}
