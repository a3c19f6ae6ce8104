//! CogACT's diffusion action model (`microsoft/CogACT: action_model/models.py`, `DiT`), an
//! ε-predicting transformer over the action chunk, conditioned by ONE prepended token:
//!
//! ```text
//! c    = t_embedder(t) + z_embedder(z)              t: sinusoid(256, cos first) → Linear → SiLU → Linear
//! X    = [c ; x_embedder(x_t)] + positional_embedding          (T+1) × H, learned positions
//! X   += attn(LN(X));  X += mlp(LN(X))              × depth; LN: no affine, ε 1e-6; attention
//!                                                   bidirectional, timm qkv with bias; MLP
//!                                                   Linear → GELU(tanh) → Linear
//! ε    = final_layer.linear(LN(X))[1:]              T × action_dim
//! ```
//!
//! No adaLN: the condition is only the prepended token. Classifier-free guidance runs the
//! conditional and unconditional halves as one batch of two sequences ([`Dit::eps`] with two
//! conditions): every linear layer is one GEMM over both sequences' rows, the attention runs
//! per sequence. Both halves read the same `x_t` (upstream: `cat([half, half])`), so its
//! embedding is computed once and copied into both.
//!
//! Layout: the residual stream is `[n·(T+1) × H]` row-major, sequence `s` at rows
//! `s·(T+1) ..`, its condition token first.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::{Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, Activation, AttentionParams, Heads, Mask};
use ecovla_kernels::{Device, Role, Tensor, View, ViewMut, Weight};
use ecovla_nn::param;
use ecovla_nn::Linear;

/// Width of the sinusoidal timestep features (`frequency_embedding_size`).
pub const FREQUENCY_DIM: usize = 256;
/// `max_period` of the timestep sinusoid.
const MAX_PERIOD: f64 = 10000.0;
/// ε of every (non-affine) LayerNorm.
const LN_EPS: f32 = 1e-6;

/// The DiT's sizes, read from the tensor shapes (the head count excepted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct DitConfig {
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    /// `in_channels` = `out_channels` (no learned σ).
    pub action_dim: usize,
    /// Actions per chunk, T (`future_action_window_size + 1`).
    pub horizon: usize,
    /// Width of the condition (the LLM's hidden size).
    pub cond_dim: usize,
}

impl DitConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }

    /// Tokens per sequence: the condition and the T actions.
    pub fn tokens(&self) -> usize {
        self.horizon + 1
    }

    fn layer_shape(&self) -> LayerShape {
        LayerShape {
            hidden: self.hidden,
            heads: self.heads,
            kv_heads: self.heads,
            head_dim: self.head_dim(),
            intermediate: self.mlp_hidden,
            mlp: MlpKind::Plain,
            rope: false,
        }
    }

    /// The sizes of the DiT under `prefix` (`action_model.net`): width and action dim from
    /// `x_embedder`, T from `positional_embedding`, the condition width from `z_embedder`,
    /// depth from the count of `blocks.N`, the MLP from `blocks.0.mlp.fc1`; `heads(depth,
    /// hidden)` gives the head count the shapes cannot tell. Shapes that disagree with each
    /// other are an error naming the tensor.
    pub fn from_checkpoint(
        ckpt: &Checkpoint,
        prefix: &str,
        heads: impl FnOnce(usize, usize) -> Result<usize, ModelError>,
    ) -> Result<Self, ModelError> {
        let shape = |n: &str| -> Result<Vec<usize>, ModelError> {
            Ok(ckpt.get(&format!("{prefix}.{n}"))?.shape().to_vec())
        };
        let bad = |n: &str, expected: &str, found: &[usize]| ModelError::Input {
            what: format!("{}: tensor `{prefix}.{n}`", ckpt.path().display()),
            expected: expected.to_string(),
            found: format!("shape {found:?}"),
        };
        let x = shape("x_embedder.linear.weight")?;
        let [hidden, action_dim] = x[..] else {
            return Err(bad("x_embedder.linear.weight", "[hidden, action_dim]", &x));
        };
        let pos = shape("positional_embedding")?;
        let horizon = match pos[..] {
            [t1, h] if h == hidden && t1 >= 2 => t1 - 1,
            _ => {
                return Err(bad(
                    "positional_embedding",
                    &format!("[T + 1, {hidden}] (the width of x_embedder)"),
                    &pos,
                ))
            }
        };
        let z = shape("z_embedder.linear.weight")?;
        let cond_dim = match z[..] {
            [h, c] if h == hidden => c,
            _ => {
                return Err(bad(
                    "z_embedder.linear.weight",
                    &format!("[{hidden}, cond_dim]"),
                    &z,
                ))
            }
        };
        let depth = (0..)
            .take_while(|i| ckpt.contains(&format!("{prefix}.blocks.{i}.attn.qkv.weight")))
            .count();
        if depth == 0 {
            return Err(ModelError::Input {
                what: format!("{}: `{prefix}.blocks`", ckpt.path().display()),
                expected: "at least one DiT block (`blocks.0.attn.qkv.weight`)".into(),
                found: "none".into(),
            });
        }
        let fc1 = shape("blocks.0.mlp.fc1.weight")?;
        let mlp_hidden = match fc1[..] {
            [m, h] if h == hidden => m,
            _ => {
                return Err(bad(
                    "blocks.0.mlp.fc1.weight",
                    &format!("[mlp, {hidden}]"),
                    &fc1,
                ))
            }
        };
        let heads = heads(depth, hidden)?;
        Ok(Self {
            hidden,
            depth,
            heads,
            mlp_hidden,
            action_dim,
            horizon,
            cond_dim,
        })
    }
}

/// One `DiTBlock`: `{prefix}.attn.{qkv,proj}`, `{prefix}.mlp.{fc1,fc2}` (the norms have no
/// parameters).
#[derive(Clone, Debug)]
struct DitBlock {
    index: usize,
    /// q, k, v: zero-copy row thirds of the fused `attn.qkv` weight and bias.
    qkv: [Linear; 3],
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
}

impl DitBlock {
    fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        index: usize,
        cfg: &DitConfig,
    ) -> Result<Self, ModelError> {
        let (h, m) = (cfg.hidden, cfg.mlp_hidden);
        Ok(Self {
            index,
            qkv: Linear::load_fused_qkv(ckpt, &format!("{prefix}.attn.qkv"), h)?,
            proj: Linear::load(ckpt, &format!("{prefix}.attn.proj"), h, h, true)?,
            fc1: Linear::load(ckpt, &format!("{prefix}.mlp.fc1"), m, h, true)?,
            fc2: Linear::load(ckpt, &format!("{prefix}.mlp.fc2"), h, m, true)?,
        })
    }

    /// The block on the residual stream `x` (`n` sequences of `cfg.tokens()` rows).
    fn forward(
        &self,
        device: &Device,
        cfg: &DitConfig,
        n: usize,
        x: &mut Tensor,
        ws: &mut DitWorkspace,
    ) -> Result<(), ModelError> {
        let (h, m, t) = (cfg.hidden, cfg.mlp_hidden, cfg.tokens());
        let rows = n * t;
        let err = |what: &str| ModelError::kernel(format!("dit.blocks.{}.{what}", self.index));
        for buf in [
            &mut ws.normed,
            &mut ws.q,
            &mut ws.k,
            &mut ws.v,
            &mut ws.attn,
            &mut ws.branch,
        ] {
            buf.resize(device, &[rows, h])?;
        }
        ws.mlp.resize(device, &[rows, m])?;

        ops::layer_norm(device, x.view(), None, None, LN_EPS, ws.normed.view_mut())
            .map_err(err("norm1"))?;
        for (lin, out) in self.qkv.iter().zip([&mut ws.q, &mut ws.k, &mut ws.v]) {
            lin.forward(device, ws.normed.view(), None, out.view_mut())
                .map_err(err("attn.qkv"))?;
        }
        let params = AttentionParams::new(
            Heads::dense(cfg.heads, cfg.heads, cfg.head_dim()),
            Mask::Full,
        );
        // The batch's sequences attend independently: one part each (on the CPU, one per
        // thread), since a 17-token attention is too short to split across threads.
        ws.attn_parts.resize_with(n, Tensor::default);
        let (q, k, v) = (&ws.q, &ws.k, &ws.v);
        let parts: Vec<_> = ws.attn_parts.iter_mut().enumerate().collect();
        let results = device.map_parts(parts, |d, (s, out)| -> Result<(), ModelError> {
            let r = s * t..(s + 1) * t;
            out.resize(d, &[t, h])?;
            ops::attention(
                d,
                &params,
                q.rows(r.clone())?,
                k.rows(r.clone())?,
                v.rows(r)?,
                out.view_mut(),
                None,
                None,
            )
            .map_err(err("attn"))
        });
        results.into_iter().collect::<Result<(), _>>()?;
        for (s, out) in ws.attn_parts.iter().enumerate() {
            ops::copy(device, out.view(), ws.attn.rows_mut(s * t..(s + 1) * t)?)
                .map_err(err("attn"))?;
        }
        self.proj
            .forward(device, ws.attn.view(), None, ws.branch.view_mut())
            .map_err(err("attn.proj"))?;
        ops::add(device, x.view_mut(), ws.branch.view()).map_err(err("attn.residual"))?;

        ops::layer_norm(device, x.view(), None, None, LN_EPS, ws.normed.view_mut())
            .map_err(err("norm2"))?;
        self.fc1
            .forward(device, ws.normed.view(), None, ws.mlp.view_mut())
            .map_err(err("mlp.fc1"))?;
        ops::activate(device, Activation::GeluTanh, ws.mlp.view_mut()).map_err(err("mlp.act"))?;
        self.fc2
            .forward(device, ws.mlp.view(), None, ws.branch.view_mut())
            .map_err(err("mlp.fc2"))?;
        ops::add(device, x.view_mut(), ws.branch.view()).map_err(err("mlp.residual"))?;
        Ok(())
    }
}

impl Module for DitBlock {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.qkv.visit(v)?;
        self.proj.visit(v)?;
        self.fc1.visit(v)?;
        self.fc2.visit(v)
    }
}

/// Scratch of the DiT, reused across calls (buffers grow, never shrink).
#[derive(Debug, Default, Clone)]
pub struct DitWorkspace {
    x: Tensor,
    normed: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    attn: Tensor,
    /// Each sequence's attention output, computed as its own part.
    attn_parts: Vec<Tensor>,
    branch: Tensor,
    mlp: Tensor,
    c: Tensor,
    x_emb: Tensor,
    out: Tensor,
}

/// The loaded DiT (`{prefix}` = `action_model.net`).
#[derive(Clone, Debug)]
pub struct Dit {
    cfg: DitConfig,
    x_embedder: Linear,
    t_mlp: [Linear; 2],
    z_embedder: Linear,
    /// The learned unconditional condition, `1 × cond_dim`.
    uncondition: Weight,
    /// `(T+1) × H`.
    positional_embedding: Weight,
    blocks: Vec<DitBlock>,
    final_linear: Linear,
}

impl Dit {
    /// Loads every tensor the forward pass reads (`history_embedder` is dead: upstream
    /// asserts no action history).
    pub fn load(ckpt: &Checkpoint, prefix: &str, cfg: DitConfig) -> Result<Self, ModelError> {
        if cfg.heads == 0 || !cfg.hidden.is_multiple_of(cfg.heads) {
            return Err(ModelError::Input {
                what: "DiT heads".into(),
                expected: format!("a divisor of the width {}", cfg.hidden),
                found: cfg.heads.to_string(),
            });
        }
        let (h, a, c) = (cfg.hidden, cfg.action_dim, cfg.cond_dim);
        let name = |n: &str| format!("{prefix}.{n}");
        let blocks = (0..cfg.depth)
            .map(|i| DitBlock::load(ckpt, &name(&format!("blocks.{i}")), i, &cfg))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            x_embedder: Linear::load(ckpt, &name("x_embedder.linear"), h, a, true)?,
            t_mlp: [
                Linear::load(ckpt, &name("t_embedder.mlp.0"), h, FREQUENCY_DIM, true)?,
                Linear::load(ckpt, &name("t_embedder.mlp.2"), h, h, true)?,
            ],
            z_embedder: Linear::load(ckpt, &name("z_embedder.linear"), h, c, true)?,
            uncondition: param::load(ckpt, &name("z_embedder.uncondition"), &[1, c], Role::Values)?,
            positional_embedding: param::load(
                ckpt,
                &name("positional_embedding"),
                &[cfg.tokens(), h],
                Role::Values,
            )?,
            blocks,
            final_linear: Linear::load(ckpt, &name("final_layer.linear"), a, h, true)?,
            cfg,
        })
    }

    pub fn config(&self) -> &DitConfig {
        &self.cfg
    }

    /// The learned unconditional condition, `1 × cond_dim` (CFG's second half).
    pub fn uncondition(&self) -> &Weight {
        &self.uncondition
    }

    /// `TimestepEmbedder.timestep_embedding(t, 256)`: `freqs_i = exp(−ln(10000)·i/128)`,
    /// `[cos(t·f), sin(t·f)]`, in f32 as upstream computes it.
    pub fn timestep_features(t: usize) -> Vec<f32> {
        let half = FREQUENCY_DIM / 2;
        let scale = -(MAX_PERIOD.ln() as f32);
        let args: Vec<f32> = (0..half)
            .map(|i| t as f32 * (scale * i as f32 / half as f32).exp())
            .collect();
        args.iter()
            .map(|a| a.cos())
            .chain(args.iter().map(|a| a.sin()))
            .collect()
    }

    /// `t_embedder(t)`, `1 × H`. It depends on the model timestep only, so a sampler
    /// computes it once per timestep of its schedule, not once per call.
    pub fn timestep_embedding(&self, device: &Device, t: usize) -> Result<Tensor, ModelError> {
        let h = self.cfg.hidden;
        let err = |what: &'static str| ModelError::kernel(format!("dit.{what}"));
        let features = Tensor::from_f32(vec![1, FREQUENCY_DIM], &Self::timestep_features(t))?;
        let mut hidden = Tensor::zeros(device, &[1, h])?;
        let mut emb = Tensor::zeros(device, &[1, h])?;
        self.t_mlp[0]
            .forward(device, features.view(), None, hidden.view_mut())
            .map_err(err("t_embedder.mlp.0"))?;
        ops::activate(device, Activation::Silu, hidden.view_mut())
            .map_err(err("t_embedder.act"))?;
        self.t_mlp[1]
            .forward(device, hidden.view(), None, emb.view_mut())
            .map_err(err("t_embedder.mlp.2"))?;
        Ok(emb)
    }

    /// `z_embedder(z)` of each condition row (`n × cond_dim` → `n × H` into `out`, n = 1 or
    /// 2: `[cognition; uncondition]` for guidance). The conditions do not change over a
    /// sample's steps, so a sampler embeds them once per sample.
    pub fn embed_conditions(
        &self,
        device: &Device,
        z: View<'_>,
        out: &mut Tensor,
    ) -> Result<(), ModelError> {
        let (n, c) = (z.row_count(), self.cfg.cond_dim);
        if z.cols() != c || n == 0 {
            return Err(ModelError::Input {
                what: "DiT conditions".into(),
                expected: format!("n ≥ 1 rows × {c}"),
                found: format!("{n} × {}", z.cols()),
            });
        }
        out.resize(device, &[n, self.cfg.hidden])?;
        self.z_embedder
            .forward(device, z, None, out.view_mut())
            .map_err(ModelError::kernel("dit.z_embedder"))
    }

    /// The network's ε for `x_t` (`T × action_dim`) given the timestep's embedding `t_emb`
    /// (`1 × H`, [`Dit::timestep_embedding`]) and the embedded conditions `z_emb` (`n × H`,
    /// [`Dit::embed_conditions`]), once per condition row, into `out` (`n·T × action_dim`,
    /// sequence `s` at rows `s·T ..`).
    pub fn eps(
        &self,
        device: &Device,
        t_emb: View<'_>,
        z_emb: View<'_>,
        x_t: View<'_>,
        ws: &mut DitWorkspace,
        out: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let cfg = &self.cfg;
        let (h, a, tok) = (cfg.hidden, cfg.action_dim, cfg.tokens());
        let n = z_emb.row_count();
        if x_t.row_count() != cfg.horizon
            || x_t.cols() != a
            || z_emb.cols() != h
            || t_emb.shape() != (1, h)
            || n == 0
        {
            return Err(ModelError::Input {
                what: "DiT input".into(),
                expected: format!(
                    "x_t {} × {a}, a 1 × {h} timestep embedding and n × {h} conditions",
                    cfg.horizon
                ),
                found: format!(
                    "x_t {} × {}, timestep {:?}, conditions {n} × {}",
                    x_t.row_count(),
                    x_t.cols(),
                    t_emb.shape(),
                    z_emb.cols()
                ),
            });
        }
        let err = |what: &'static str| ModelError::kernel(format!("dit.{what}"));
        // c = z_embedder(z) + t_embedder(t), one row per sequence.
        ws.c.resize(device, &[n, h])?;
        ops::copy(device, z_emb, ws.c.view_mut()).map_err(err("c"))?;
        for s in 0..n {
            ops::add(device, ws.c.rows_mut(s..s + 1)?, t_emb).map_err(err("c"))?;
        }
        // X = [c; x_embedder(x_t)] + positional_embedding, per sequence.
        ws.x_emb.resize(device, &[cfg.horizon, h])?;
        self.x_embedder
            .forward(device, x_t, None, ws.x_emb.view_mut())
            .map_err(err("x_embedder"))?;
        let mut x = std::mem::take(&mut ws.x);
        x.resize(device, &[n * tok, h])?;
        for s in 0..n {
            let r0 = s * tok;
            ops::copy(device, ws.c.rows(s..s + 1)?, x.rows_mut(r0..r0 + 1)?).map_err(err("cat"))?;
            ops::copy(device, ws.x_emb.view(), x.rows_mut(r0 + 1..r0 + tok)?)
                .map_err(err("cat"))?;
            ops::add_values(
                device,
                x.rows_mut(r0..r0 + tok)?,
                &self.positional_embedding,
            )
            .map_err(err("positional_embedding"))?;
        }
        let result = self
            .blocks
            .iter()
            .try_for_each(|b| b.forward(device, cfg, n, &mut x, ws));
        ws.x = x;
        result?;
        // ε = final_layer(LN(X))[:, 1:].
        ws.normed.resize(device, &[n * tok, h])?;
        ops::layer_norm(
            device,
            ws.x.view(),
            None,
            None,
            LN_EPS,
            ws.normed.view_mut(),
        )
        .map_err(err("final_layer.norm"))?;
        ws.out.resize(device, &[n * tok, a])?;
        self.final_linear
            .forward(device, ws.normed.view(), None, ws.out.view_mut())
            .map_err(err("final_layer.linear"))?;
        let mut out = out;
        let t_len = cfg.horizon;
        for s in 0..n {
            let dst = out.reborrow().rows(s * t_len..(s + 1) * t_len)?;
            ops::copy(device, ws.out.rows(s * tok + 1..(s + 1) * tok)?, dst)
                .map_err(err("output"))?;
        }
        Ok(())
    }

    /// FLOPs of one [`Dit::eps`] call over `n` sequences (the timestep and condition
    /// embeddings are not part of it).
    pub fn flops(&self, n: usize) -> u64 {
        let cfg = &self.cfg;
        let (h, tok) = (cfg.hidden, cfg.tokens());
        let rows = n * tok;
        let embed = linear_flops(cfg.horizon, cfg.action_dim, h) + (n * h) as u64;
        let block = n as u64 * layer_flops(&cfg.layer_shape(), tok, tok, cfg.heads, cfg.mlp_hidden)
            + 2 * (rows * h) as u64; // the residual adds
        embed + block * cfg.depth as u64 + linear_flops(rows, h, cfg.action_dim)
    }

    /// FLOPs of [`Dit::embed_conditions`] over `n` conditions.
    pub fn condition_flops(&self, n: usize) -> u64 {
        linear_flops(n, self.cfg.cond_dim, self.cfg.hidden)
    }
}

impl Module for Dit {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.x_embedder.visit(v)?;
        self.t_mlp.visit(v)?;
        self.z_embedder.visit(v)?;
        self.uncondition.visit(v)?;
        self.positional_embedding.visit(v)?;
        self.blocks.visit(v)?;
        self.final_linear.visit(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestep_features_put_cosines_first() {
        let f = Dit::timestep_features(90);
        assert_eq!(f.len(), FREQUENCY_DIM);
        // i = 0: frequency 1, so cos(90) then (at 128) sin(90).
        assert!((f[0] - 90f32.cos()).abs() < 1e-6);
        assert!((f[128] - 90f32.sin()).abs() < 1e-6);
        // The last frequency is 10000^(−127/128).
        let last = 90.0 * 10000f64.powf(-127.0 / 128.0);
        assert!((f[127] as f64 - last.cos()).abs() < 1e-5);
        assert_eq!(Dit::timestep_features(0)[..128], [1.0; 128]);
    }
}
