//! `ecovla bench kernels --device wgpu`: the same cases through the device ops on a GPU.
//!
//! Weights are uploaded once per case in their dtype and kept-index lists built once, as a
//! model's are; activations live on the GPU. One timed run is the op recorded, submitted
//! and waited for ([`Device::synchronize`]), so a figure includes the submission latency a
//! single op pays (a model's stage amortizes it over all its ops). There is no `packed`
//! layout on the GPU: its kernels read the stored layout.

use anyhow::{Context, Result};
use ecovla_kernels::ops::{self, AttentionParams, GateActivation, Heads, KvHeads, Mask};
use ecovla_kernels::{Device, FloatDType, GateUp, Indices, Packing, Param, Tensor, Weight};

use super::{encode, fill_random, kept_indices, Case, Runner, Shapes};

fn weight_tensor(rows: usize, cols: usize, bf16: bool, seed: u64) -> Result<Tensor> {
    let dtype = if bf16 {
        FloatDType::BF16
    } else {
        FloatDType::F32
    };
    let bytes = encode(&fill_random(rows * cols, seed), dtype);
    Ok(Tensor::from_bytes(vec![rows, cols], dtype.into(), bytes)?)
}

fn on(device: &Device, rows: usize, cols: usize, seed: u64) -> Result<Tensor> {
    Ok(Tensor::from_f32(vec![rows, cols], &fill_random(rows * cols, seed))?.to_device(device)?)
}

fn prepared<P: Param>(mut p: P, device: &Device) -> Result<P> {
    p.prepare(device, Packing::InPlace)?;
    Ok(p)
}

/// Builds the buffers of one case on `device` and returns a closure that runs it once.
pub(super) fn prepare<'a>(device: &'a Device, case: &Case, sh: &Shapes) -> Result<Runner<'a>> {
    let (m, k, n) = (case.m, case.k, case.n);
    let bf16 = case.weight_dtype == "bf16";
    let seed = (k * 31 + n) as u64;
    let sparse = case.sparsity != "none";
    Ok(match (case.op, case.layout) {
        ("gemm", "row_major") => {
            let w = prepared(
                Weight::linear("w", weight_tensor(n, k, bf16, seed)?)?,
                device,
            )?;
            let idx = kept_indices(n, case.ratio, 0);
            let kept = sparse.then(|| Indices::new(device, &idx));
            let x = on(device, m, k, 1)?;
            let mut y = Tensor::zeros(device, &[m, if sparse { idx.len() } else { n }])?;
            Box::new(move || {
                ops::linear(device, x.view(), &w, None, kept.as_ref(), y.view_mut())?;
                Ok(device.synchronize()?)
            })
        }
        ("gemm", "transposed") => {
            let w = prepared(
                Weight::linear_transposed("w", weight_tensor(n, k, bf16, seed)?)?,
                device,
            )?;
            let idx = kept_indices(k, case.ratio, 0);
            let kept = sparse.then(|| Indices::new(device, &idx));
            let x = on(device, m, if sparse { idx.len() } else { k }, 1)?;
            let mut y = Tensor::zeros(device, &[m, n])?;
            Box::new(move || {
                ops::linear(device, x.view(), &w, None, kept.as_ref(), y.view_mut())?;
                Ok(device.synchronize()?)
            })
        }
        ("gated_mlp", _) => {
            let w = prepared(
                GateUp::new(
                    Weight::linear("gate", weight_tensor(n, k, bf16, seed)?)?,
                    Weight::linear("up", weight_tensor(n, k, bf16, seed + 1)?)?,
                )?,
                device,
            )?;
            let idx = kept_indices(n, case.ratio, 0);
            let kept = sparse.then(|| Indices::new(device, &idx));
            let x = on(device, m, k, 1)?;
            let mut h = Tensor::zeros(device, &[m, if sparse { idx.len() } else { n }])?;
            Box::new(move || {
                let act = GateActivation::Silu;
                ops::gated_mlp(device, x.view(), &w, act, kept.as_ref(), h.view_mut(), None)?;
                Ok(device.synchronize()?)
            })
        }
        ("attention", name) => {
            let a = sh
                .attention
                .iter()
                .find(|a| a.name == name)
                .context("an attention shape of this run")?;
            let kept_list = kept_indices(a.heads, case.ratio, 0);
            let q_heads = if sparse { kept_list.len() } else { a.heads };
            // Pruned MHA drops the heads' k/v rows too; GQA/MQA keep every kv head.
            let mha_pruned = sparse && a.heads == a.kv_heads;
            let kv_heads = if mha_pruned { q_heads } else { a.kv_heads };
            let d = a.head_dim;
            let q = on(device, a.sq, q_heads * d, 1)?;
            let kk = on(device, a.sk, kv_heads * d, 2)?;
            let v = on(device, a.sk, kv_heads * d, 3)?;
            let mut out = Tensor::zeros(device, &[a.sq, q_heads * d])?;
            let kept = sparse.then(|| Indices::new(device, &kept_list));
            let (heads, n_kv) = (a.heads, a.kv_heads);
            Box::new(move || {
                let h = Heads {
                    n_q_heads: heads,
                    n_kv_heads: n_kv,
                    head_dim: d,
                    q_heads: kept.as_ref(),
                    kv: if mha_pruned {
                        KvHeads::SameAsQuery
                    } else {
                        KvHeads::All
                    },
                };
                let p = AttentionParams::new(h, Mask::Full);
                ops::attention(
                    device,
                    &p,
                    q.view(),
                    kk.view(),
                    v.view(),
                    out.view_mut(),
                    None,
                    None,
                )?;
                Ok(device.synchronize()?)
            })
        }
        (op, layout) => anyhow::bail!("no GPU form of the {op} {layout} case"),
    })
}
