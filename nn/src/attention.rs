//! The attention half of a decoder layer as a prunable block: q/k/v → attention → o.
//!
//! Groups are query heads. Head `h` is rows `h·d … h·d+d−1` of `q_proj` and the same
//! columns of `o_proj` (`docs/pruning.md`). With MHA the k/v rows of the head go with it;
//! with GQA/MQA every k/v head stays (only query heads are pruned). The EAP energy is taken
//! at the o_proj input (attention output, heads × head_dim). FastV's token score (the
//! attention one query gives every key, [`AttentionContext::received_from`]) comes out of
//! the same kernel call.

use ecovla_checkpoint::Checkpoint;
use ecovla_core::eap::{
    BlockDescriptor, BlockId, BlockKind, FinalWeightStats, GroupStructure, KeptGroups,
};
use ecovla_core::model::{BlockPass, Module, ModuleVisitor, PrunableBlock};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{
    self, AttentionParams, Heads, KvCache, KvHeads, LinearProduct, Mask, ReceivedAttention, Rope,
};
use ecovla_kernels::{Device, Indices, KernelError, Tensor, View, ViewMut};

use crate::linear::{Linear, TransposedLinear};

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
#[derive(Clone)]
pub struct AttentionContext<'a> {
    /// RoPE for the block's own tokens (applied to q and k); `None`: no rotary embedding.
    pub rope: Option<&'a Rope>,
    pub mask: Mask<'a>,
    /// Per-key validity over all keys (prefix keys first).
    pub key_valid: Option<&'a [bool]>,
    /// Keys/values in front of the block's own (π0.5's expert reads the prefix cache),
    /// post-RoPE, packed once ([`KvCache::pack`]) for all the calls that read them.
    pub prefix_kv: Option<&'a KvCache>,
    /// Softmax scale; `None`: `1/sqrt(head_dim)`.
    pub scale: Option<f32>,
    /// Query rows whose attention to every key, averaged over the present heads, the call
    /// also writes into [`AttentionWorkspace::received`] (one row of keys each; FastV's
    /// last position, VLA-Cache's text rows); empty: none. Indices count from the first of
    /// [`AttentionContext::queries`] when it names some.
    pub received_from: &'a [usize],
    /// The block's own tokens are some positions of a longer sequence whose keys and values
    /// are [`AttentionWorkspace::whole_k`] / `whole_v` (VLA-Cache: the other rows are last
    /// step's): the call writes its tokens' keys and values there and attends them all.
    /// The mask indexes that whole sequence.
    pub whole_sequence: Option<WholeSequence<'a>>,
    /// Only these rows of the block's tokens produce output; keys and values still come
    /// from every row. `None`: every row.
    pub queries: Option<QueryRows<'a>>,
}

/// The rows of a block's tokens that produce output ([`AttentionContext::queries`]): the
/// rows anything downstream reads, e.g. the action slots of the last layer.
#[derive(Clone)]
pub struct QueryRows<'a> {
    pub rows: std::ops::Range<usize>,
    /// RoPE for those rows' positions (applied to q); `None`: no rotary embedding.
    pub rope: Option<&'a Rope>,
}

/// Where a block's tokens sit in a whole sequence ([`AttentionContext::whole_sequence`]).
#[derive(Clone, Copy, Debug)]
pub struct WholeSequence<'a> {
    /// The position of each of the block's rows, ascending.
    pub rows: &'a [usize],
    /// The whole sequence's length. When `rows` covers it all, the cached keys and values
    /// are (re)shaped for this call; otherwise they must already have its shape, or hold
    /// every head (a dense pass wrote them) when this call's MHA heads are pruned: then the
    /// kept heads' columns are taken from them.
    pub len: usize,
}

impl<'a> AttentionContext<'a> {
    /// Self-attention over the block's own tokens.
    pub fn new(rope: Option<&'a Rope>, mask: Mask<'a>) -> Self {
        Self {
            rope,
            mask,
            key_valid: None,
            prefix_kv: None,
            scale: None,
            received_from: &[],
            whole_sequence: None,
            queries: None,
        }
    }
}

/// Scratch tensors of one attention call, reused across calls (they grow, never shrink).
#[derive(Debug, Default, Clone)]
pub struct AttentionWorkspace {
    q: Tensor,
    /// Post-RoPE keys of the block's own tokens after a call (for a K/V cache).
    pub k: Tensor,
    /// Values of the block's own tokens after a call.
    pub v: Tensor,
    out: Tensor,
    /// After a call with [`AttentionContext::received_from`]: one row of keys per query.
    pub received: Tensor,
    /// Keys and values of a whole sequence ([`AttentionContext::whole_sequence`]).
    pub whole_k: Tensor,
    pub whole_v: Tensor,
    /// The kept heads' columns of a cache that holds every head, before they replace it.
    kept_heads: Tensor,
}

/// q/k/v → attention → o over checkpoint weights.
#[derive(Clone, Debug)]
pub struct AttentionBlock {
    cfg: AttentionConfig,
    q: Linear,
    k: Linear,
    v: Linear,
    o: TransposedLinear,
    descriptor: BlockDescriptor,
    id: Option<BlockId>,
}

impl AttentionBlock {
    /// Loads `{prefix}.{q,k,v,o}_proj` (HF naming).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        layer: usize,
        cfg: AttentionConfig,
    ) -> Result<Self, ModelError> {
        Self::load_named(ckpt, layer, cfg, |p| format!("{prefix}.{p}_proj"))
    }

    /// Loads with explicit tensor prefixes for `q`, `k`, `v`, `o` (architectures whose
    /// names differ, e.g. SigLIP's `out_proj`).
    pub fn load_named(
        ckpt: &Checkpoint,
        layer: usize,
        cfg: AttentionConfig,
        name: impl Fn(&str) -> String,
    ) -> Result<Self, ModelError> {
        let (d, hd) = (cfg.hidden, cfg.head_dim);
        let q = Linear::load(ckpt, &name("q"), cfg.heads * hd, d, cfg.qkv_bias)?;
        let k = Linear::load(ckpt, &name("k"), cfg.kv_heads * hd, d, cfg.qkv_bias)?;
        let v = Linear::load(ckpt, &name("v"), cfg.kv_heads * hd, d, cfg.qkv_bias)?;
        let o = TransposedLinear::load(ckpt, &name("o"), d, cfg.heads * hd, cfg.o_bias)?;
        let stats = FinalWeightStats::from_in_out(&o.weight_t_f32()?, cfg.heads * hd, d);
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
            id: None,
        })
    }

    pub fn config(&self) -> &AttentionConfig {
        &self.cfg
    }

    /// `y = o(attention(q(h), k(h), v(h)))` for the block's own `s` tokens `h` (already
    /// normalized; `s` = rows of `h`): `y` has a row per token, or per row of
    /// [`AttentionContext::queries`] when it names some.
    pub fn forward(
        &self,
        device: &Device,
        h: View<'_>,
        ctx: &AttentionContext<'_>,
        pass: BlockPass<'_>,
        ws: &mut AttentionWorkspace,
        y: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let channels = self.attend(device, h, ctx, pass, ws)?;
        self.o
            .forward(device, ws.out.view(), channels, y)
            .map_err(ModelError::kernel(format!(
                "layer{}.attn.o_proj",
                self.descriptor.layer
            )))
    }

    /// [`AttentionBlock::forward`] up to the attention: the keys and values of every token,
    /// the attention output of the query rows (left in the workspace, not projected) and the
    /// maps [`AttentionContext::received_from`] asks for — all a pass needs from a layer
    /// whose output nothing reads but whose maps and cache something does (π0.5's last
    /// prefix layer under VLA-Cache).
    pub fn attention_only(
        &self,
        device: &Device,
        h: View<'_>,
        ctx: &AttentionContext<'_>,
        pass: BlockPass<'_>,
        ws: &mut AttentionWorkspace,
    ) -> Result<(), ModelError> {
        self.attend(device, h, ctx, pass, ws).map(|_| ())
    }

    /// Everything of [`AttentionBlock::forward`] but `o_proj`; returns the kept heads'
    /// channels, the rows of `o_proj`'s input.
    fn attend<'p>(
        &self,
        device: &Device,
        h: View<'_>,
        ctx: &AttentionContext<'_>,
        pass: BlockPass<'p>,
        ws: &mut AttentionWorkspace,
    ) -> Result<Option<&'p Indices>, ModelError> {
        let cfg = &self.cfg;
        let hd = cfg.head_dim;
        let err =
            |what: &str| ModelError::kernel(format!("layer{}.attn.{what}", self.descriptor.layer));
        let (kept, energy) = pass.split();
        let heads = self.call_heads(kept, ctx)?;
        // Queries of every row read the same input as the keys and values: one call.
        let q_with_kv = ctx.queries.is_none();
        self.project_keys_values(device, h, ctx, &heads, q_with_kv, ws)?;
        let CallHeads {
            channels,
            n_q,
            n_kv,
            kv_pruned,
        } = heads;
        let (h_q, q_rope, mask) = match &ctx.queries {
            None => (h, ctx.rope, ctx.mask),
            Some(QueryRows { rows, rope }) => {
                let mask = ctx
                    .mask
                    .for_queries(rows.clone())
                    .ok_or_else(|| ModelError::Input {
                        what: format!("layer{} query rows", self.descriptor.layer),
                        expected: "rows inside the mask's query groups".into(),
                        found: format!("{rows:?}"),
                    })?;
                (h.rows(rows.clone())?, *rope, mask)
            }
        };
        let (tokens, s) = (h.row_count(), h_q.row_count());
        if !q_with_kv {
            ws.q.resize(device, &[s, n_q * hd])?;
            self.q
                .forward(device, h_q, channels, ws.q.view_mut())
                .map_err(err("q_proj"))?;
        }
        if let Some(rope) = q_rope {
            ops::apply_rope(device, ws.q.view_mut(), n_q, rope).map_err(err("rope(q)"))?;
        }
        let params = AttentionParams {
            heads: Heads {
                n_q_heads: cfg.heads,
                n_kv_heads: cfg.kv_heads,
                head_dim: hd,
                q_heads: kept.map(|k| k.groups()),
                kv: if kv_pruned {
                    KvHeads::SameAsQuery
                } else {
                    KvHeads::All
                },
            },
            mask,
            key_valid: ctx.key_valid,
            scale: ctx.scale,
        };
        ws.out.resize(device, &[s, n_q * hd])?;
        if let Some(WholeSequence { rows, len }) = ctx.whole_sequence {
            if ctx.prefix_kv.is_some() {
                return Err(ModelError::Unsupported {
                    what: "attention over a whole cached sequence".into(),
                    detail: "with a prefix K/V cache too".into(),
                });
            }
            let shape = [len, n_kv * hd];
            if rows.len() == len {
                ws.whole_k.resize(device, &shape)?;
                ws.whole_v.resize(device, &shape)?;
            } else if let Some(kept) = kept.filter(|_| kv_pruned && n_kv < cfg.kv_heads) {
                if ws.whole_k.view().shape() == (len, cfg.kv_heads * hd) {
                    let heads = kept.groups().to_vec();
                    for cache in [&mut ws.whole_k, &mut ws.whole_v] {
                        keep_heads(device, cache, &mut ws.kept_heads, &heads, hd)
                            .map_err(err("cache(heads)"))?;
                    }
                }
            }
            let cached = ws.whole_k.view().shape();
            if cached != (len, n_kv * hd) || rows.len() != tokens {
                return Err(ModelError::Input {
                    what: format!("layer{} cached keys/values", self.descriptor.layer),
                    expected: format!(
                        "{len} × {} (this pass's heads), {tokens} rows placed",
                        n_kv * hd
                    ),
                    found: format!("{} × {}, {} rows", cached.0, cached.1, rows.len()),
                });
            }
            ops::scatter_rows(device, ws.k.view(), rows, ws.whole_k.view_mut())
                .map_err(err("cache(k)"))?;
            ops::scatter_rows(device, ws.v.view(), rows, ws.whole_v.view_mut())
                .map_err(err("cache(v)"))?;
        }
        let (k, v) = match ctx.whole_sequence {
            Some(_) => (ws.whole_k.view(), ws.whole_v.view()),
            None => (ws.k.view(), ws.v.view()),
        };
        let keys = k.row_count() + ctx.prefix_kv.map_or(0, KvCache::tokens);
        let received = match ctx.received_from {
            [] => None,
            queries => {
                ws.received.resize(device, &[queries.len(), keys])?;
                Some(ReceivedAttention {
                    queries,
                    out: ws.received.view_mut(),
                })
            }
        };
        let q = ws.q.view();
        let out = ws.out.view_mut();
        match ctx.prefix_kv {
            None => ops::attention(device, &params, q, k, v, out, energy, received),
            Some(prefix) => {
                ops::attention_with_prefix(device, &params, q, prefix, k, v, out, energy, received)
            }
        }
        .map_err(err("attention"))?;
        Ok(channels)
    }

    /// Only the keys and values of the block's tokens `h` (post-RoPE keys), into
    /// [`AttentionWorkspace::k`] / `v`: all a pass needs from a layer whose output nothing
    /// reads but whose cache something does (π0.5's last prefix layer).
    pub fn keys_values(
        &self,
        device: &Device,
        h: View<'_>,
        ctx: &AttentionContext<'_>,
        pass: BlockPass<'_>,
        ws: &mut AttentionWorkspace,
    ) -> Result<(), ModelError> {
        let heads = self.call_heads(pass.kept(), ctx)?;
        self.project_keys_values(device, h, ctx, &heads, false, ws)
    }

    /// The heads a call with `kept` runs.
    fn call_heads<'p>(
        &self,
        kept: Option<&'p KeptGroups>,
        ctx: &AttentionContext<'_>,
    ) -> Result<CallHeads<'p>, ModelError> {
        let cfg = &self.cfg;
        let n_q = kept.map_or(cfg.heads, |k| k.len());
        let kv_pruned = cfg.is_mha() && kept.is_some();
        if kv_pruned && ctx.prefix_kv.is_some() {
            return Err(ModelError::Unsupported {
                what: "attention with a prefix K/V cache".into(),
                detail: "pruning MHA heads would need the cache pruned the same way".into(),
            });
        }
        Ok(CallHeads {
            channels: kept.map(|k| k.channels()),
            n_q,
            n_kv: if kv_pruned { n_q } else { cfg.kv_heads },
            kv_pruned,
        })
    }

    /// k and v of every token of `h` into `ws.k` / `ws.v`, RoPE applied to k; with
    /// `with_q`, q of every token into `ws.q` too (no RoPE yet), in one call over `h`.
    fn project_keys_values(
        &self,
        device: &Device,
        h: View<'_>,
        ctx: &AttentionContext<'_>,
        heads: &CallHeads<'_>,
        with_q: bool,
        ws: &mut AttentionWorkspace,
    ) -> Result<(), ModelError> {
        let err =
            |what: &str| ModelError::kernel(format!("layer{}.attn.{what}", self.descriptor.layer));
        let hd = self.cfg.head_dim;
        let (s, width) = (h.row_count(), heads.n_kv * hd);
        ws.k.resize(device, &[s, width])?;
        ws.v.resize(device, &[s, width])?;
        let kv_rows = heads.channels.filter(|_| heads.kv_pruned);
        fn product<'a>(
            l: &'a Linear,
            kept: Option<&'a Indices>,
            y: ViewMut<'a>,
        ) -> LinearProduct<'a> {
            let (w, bias) = l.weights();
            LinearProduct { w, bias, kept, y }
        }
        if with_q {
            ws.q.resize(device, &[s, heads.n_q * hd])?;
        }
        let q = with_q.then(|| product(&self.q, heads.channels, ws.q.view_mut()));
        let products = q
            .into_iter()
            .chain([
                product(&self.k, kv_rows, ws.k.view_mut()),
                product(&self.v, kv_rows, ws.v.view_mut()),
            ])
            .collect();
        let what = if with_q { "qkv_proj" } else { "kv_proj" };
        ops::linear_shared_input(device, h, products).map_err(err(what))?;
        if let Some(rope) = ctx.rope {
            ops::apply_rope(device, ws.k.view_mut(), heads.n_kv, rope).map_err(err("rope(k)"))?;
        }
        Ok(())
    }
}

/// The heads of one call: the kept query heads' channel rows (q rows, o columns; k/v rows
/// too when they are pruned with them, MHA), and how many query and k/v heads run.
struct CallHeads<'p> {
    channels: Option<&'p Indices>,
    n_q: usize,
    n_kv: usize,
    kv_pruned: bool,
}

/// `cache` (`len × heads·d`, head `h` in columns `h·d … h·d+d−1`) becomes its `heads`'
/// columns, in that order: viewed as `len·heads × d`, row `r·heads + h` is row `r`'s head
/// `h`, so one row gather does it on any device.
fn keep_heads(
    device: &Device,
    cache: &mut Tensor,
    spare: &mut Tensor,
    heads: &[u32],
    head_dim: usize,
) -> Result<(), KernelError> {
    let (len, width) = cache.view().shape();
    let all = width / head_dim;
    let picks: Vec<usize> = (0..len)
        .flat_map(|r| heads.iter().map(move |&h| r * all + h as usize))
        .collect();
    spare.resize(device, &[len, heads.len() * head_dim])?;
    let src = cache.view().reshape(len * all, head_dim)?;
    let out = spare.view_mut().reshape(len * heads.len(), head_dim)?;
    ops::select_rows(device, src, &picks, out)?;
    std::mem::swap(cache, spare);
    Ok(())
}

impl PrunableBlock for AttentionBlock {
    fn descriptor(&self) -> &BlockDescriptor {
        &self.descriptor
    }

    fn id(&self) -> Option<BlockId> {
        self.id
    }

    fn set_id(&mut self, id: BlockId) {
        self.id = Some(id);
    }
}

impl Module for AttentionBlock {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        v.block(self)?;
        self.q.visit(v)?;
        self.k.visit(v)?;
        self.v.visit(v)?;
        self.o.visit(v)
    }
}
