//! The attention half of a decoder layer as a prunable block: q/k/v → attention → o.
//!
//! Groups are query heads. Head `h` is rows `h·d … h·d+d−1` of `q_proj` and the same
//! columns of `o_proj` (`vla-architectures.md` §4.1, §4.3). With MHA the k/v rows of the
//! head go with it; with GQA/MQA every k/v head stays (only query heads are pruned).
//! The EAP energy is taken at the o_proj input (attention output, heads × head_dim).

use ecovla_kernels::cpu::attention::{
    attention, attention_with_prefix, AttentionParams, HeadLayout, KvHeads, Mask, PackedKv,
};
use ecovla_kernels::cpu::rope::{apply_rope, RopeTable};
use ecovla_kernels::cpu::Cpu;
use ecovla_kernels::KernelError;

use crate::linear::{Linear, TransposedLinear};
use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::eap::{BlockDescriptor, BlockKind, FinalWeightStats, GroupStructure};
use ecovla_core::model::{BlockPass, ModelError, PrunableBlock};

/// Dimensions and biases of an attention block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionConfig {
    pub hidden: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// q/k/v projections carry a bias (SigLIP, DiT), Llama and Gemma do not.
    pub qkv_bias: bool,
    pub o_bias: bool,
}

impl AttentionConfig {
    pub fn is_mha(&self) -> bool {
        self.heads == self.kv_heads
    }
}

/// What an attention call needs besides its own weights.
#[derive(Clone, Copy)]
pub struct AttentionContext<'a> {
    /// RoPE for the block's own tokens (applied to q and k); `None`: no rotary embedding.
    pub rope: Option<&'a RopeTable>,
    pub mask: Mask<'a>,
    /// Per-key validity over all keys (prefix keys first).
    pub key_valid: Option<&'a [bool]>,
    /// Keys/values in front of the block's own (π0.5's expert reads the prefix cache),
    /// post-RoPE, packed once ([`PackedKv::pack`]) for all the calls that read them.
    pub prefix_kv: Option<&'a PackedKv>,
    /// Softmax scale; `None`: `1/sqrt(head_dim)`.
    pub scale: Option<f32>,
}

impl<'a> AttentionContext<'a> {
    /// Self-attention over the block's own tokens.
    pub fn new(rope: Option<&'a RopeTable>, mask: Mask<'a>) -> Self {
        Self {
            rope,
            mask,
            key_valid: None,
            prefix_kv: None,
            scale: None,
        }
    }
}

/// Scratch buffers of one attention call, reused across calls (they grow, never shrink).
#[derive(Debug, Default, Clone)]
pub struct AttentionWorkspace {
    rows: Vec<u32>,
    q: Vec<f32>,
    /// Post-RoPE keys of the block's own tokens after a call (for a K/V cache).
    pub k: Vec<f32>,
    /// Values of the block's own tokens after a call.
    pub v: Vec<f32>,
    out: Vec<f32>,
}

/// q/k/v → attention → o over checkpoint weights.
#[derive(Clone)]
pub struct AttentionBlock {
    cfg: AttentionConfig,
    q: Linear,
    k: Linear,
    v: Linear,
    o: TransposedLinear,
    descriptor: BlockDescriptor,
}

impl AttentionBlock {
    /// Loads `{prefix}.{q,k,v,o}_proj` (HF naming).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        layer: usize,
        cfg: AttentionConfig,
    ) -> Result<Self, CheckpointError> {
        Self::load_named(ckpt, layer, cfg, |p| format!("{prefix}.{p}_proj"))
    }

    /// Loads with explicit tensor prefixes for `q`, `k`, `v`, `o` (architectures whose
    /// names differ, e.g. SigLIP's `out_proj`).
    pub fn load_named(
        ckpt: &Checkpoint,
        layer: usize,
        cfg: AttentionConfig,
        name: impl Fn(&str) -> String,
    ) -> Result<Self, CheckpointError> {
        let (d, hd) = (cfg.hidden, cfg.head_dim);
        let q = Linear::load(ckpt, &name("q"), cfg.heads * hd, d, cfg.qkv_bias)?;
        let k = Linear::load(ckpt, &name("k"), cfg.kv_heads * hd, d, cfg.qkv_bias)?;
        let v = Linear::load(ckpt, &name("v"), cfg.kv_heads * hd, d, cfg.qkv_bias)?;
        let o = TransposedLinear::load(ckpt, &name("o"), d, cfg.heads * hd, cfg.o_bias)?;
        let stats = FinalWeightStats::from_in_out(&o.weight_t_f32(), cfg.heads * hd, d);
        Ok(Self {
            descriptor: BlockDescriptor {
                layer,
                kind: BlockKind::Attention,
                structure: GroupStructure::Heads {
                    heads: cfg.heads,
                    head_dim: hd,
                },
                weight_stats: stats,
            },
            cfg,
            q,
            k,
            v,
            o,
        })
    }

    pub fn config(&self) -> &AttentionConfig {
        &self.cfg
    }

    /// Packs q/k/v/o once for `cpu`'s microkernel (see [`Linear::prepack`]): dense passes
    /// on a context of that ISA skip packing; pruned passes are unchanged.
    pub fn prepack(&mut self, cpu: &Cpu) -> Result<(), KernelError> {
        self.q.prepack(cpu)?;
        self.k.prepack(cpu)?;
        self.v.prepack(cpu)?;
        self.o.prepack(cpu)
    }

    /// `y[s × hidden] = o(attention(q(h), k(h), v(h)))` for the block's own `s` tokens `h`
    /// (already normalized).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        cpu: &Cpu,
        h: &[f32],
        s: usize,
        ctx: &AttentionContext<'_>,
        pass: BlockPass<'_>,
        ws: &mut AttentionWorkspace,
        y: &mut [f32],
    ) -> Result<(), ModelError> {
        let cfg = &self.cfg;
        let hd = cfg.head_dim;
        let err =
            |what: &str| ModelError::kernel(format!("layer{}.attn.{what}", self.descriptor.layer));
        let (kept_heads, energy) = pass.split();
        // Channel rows of the kept heads (q rows, o columns; k/v rows too for MHA).
        let rows = match kept_heads {
            Some(heads) => {
                ws.rows.clear();
                for &h in heads {
                    ws.rows.extend(h * hd as u32..(h + 1) * hd as u32);
                }
                Some(ws.rows.as_slice())
            }
            None => None,
        };
        let n_q = kept_heads.map_or(cfg.heads, <[u32]>::len);
        let kv_pruned = cfg.is_mha() && kept_heads.is_some();
        let n_kv = if kv_pruned { n_q } else { cfg.kv_heads };
        if kv_pruned && ctx.prefix_kv.is_some() {
            return Err(ModelError::Unsupported {
                what: "attention with a prefix K/V cache".into(),
                detail: "pruning MHA heads would need the cache pruned the same way".into(),
            });
        }
        ws.q.resize(s * n_q * hd, 0.0);
        ws.k.resize(s * n_kv * hd, 0.0);
        ws.v.resize(s * n_kv * hd, 0.0);
        let kv_rows = if kv_pruned { rows } else { None };
        self.q
            .forward(cpu, h, s, rows, &mut ws.q)
            .map_err(err("q_proj"))?;
        self.k
            .forward(cpu, h, s, kv_rows, &mut ws.k)
            .map_err(err("k_proj"))?;
        self.v
            .forward(cpu, h, s, kv_rows, &mut ws.v)
            .map_err(err("v_proj"))?;
        if let Some(rope) = ctx.rope {
            apply_rope(cpu, &mut ws.q, n_q, rope).map_err(err("rope(q)"))?;
            apply_rope(cpu, &mut ws.k, n_kv, rope).map_err(err("rope(k)"))?;
        }
        let layout = HeadLayout {
            n_q_heads: cfg.heads,
            n_kv_heads: cfg.kv_heads,
            head_dim: hd,
            q_heads: kept_heads,
            kv: if kv_pruned {
                KvHeads::SameAsQuery
            } else {
                KvHeads::All
            },
        };
        let params = AttentionParams {
            layout,
            mask: ctx.mask,
            key_valid: ctx.key_valid,
            scale: ctx.scale,
        };
        ws.out.resize(s * n_q * hd, 0.0);
        match ctx.prefix_kv {
            None => attention(cpu, &params, &ws.q, &ws.k, &ws.v, s, s, &mut ws.out, energy),
            Some(prefix) => attention_with_prefix(
                cpu,
                &params,
                &ws.q,
                prefix,
                &ws.k,
                &ws.v,
                s,
                s,
                &mut ws.out,
                energy,
            ),
        }
        .map_err(err("attention"))?;
        self.o
            .forward(cpu, &ws.out, s, rows, y)
            .map_err(err("o_proj"))
    }
}

impl PrunableBlock for AttentionBlock {
    fn descriptor(&self) -> &BlockDescriptor {
        &self.descriptor
    }
}
