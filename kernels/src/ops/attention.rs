//! Scaled dot-product attention over one device: heads (MHA/GQA/MQA, pruned query heads),
//! masks, padding, a prefix K/V cache packed once ([`KvCache`]), and two optional outputs:
//! the energy of the o_proj input (EAP) and the attention one query row gives every key
//! ([`ReceivedAttention`], FastV).

use super::host_indices;
use crate::cpu::attention::{
    attention as cpu_attention, attention_with_prefix as cpu_attention_with_prefix,
    AttentionParams as CpuParams, HeadLayout, KvHeads, Mask, PackedKv,
    ReceivedAttention as CpuReceived,
};
use crate::device::{Backend, Device};
use crate::indices::Indices;
use crate::tensor::{View, ViewMut};
use crate::wgpu::attention::{self as gpu_attention, GpuKv};
use crate::KernelError;

/// The head structure of one call: the unpruned model's heads, the present query heads
/// (original indices, ascending; all when `None`), and which k/v heads the buffers hold.
#[derive(Clone, Copy, Debug)]
pub struct Heads<'a> {
    pub n_q_heads: usize,
    pub n_kv_heads: usize,
    pub head_dim: usize,
    pub q_heads: Option<&'a Indices>,
    pub kv: KvHeads,
}

impl Heads<'_> {
    /// All heads present; `n_kv_heads` = `n_q_heads` (MHA), a divisor (GQA) or 1 (MQA).
    pub fn dense(n_q_heads: usize, n_kv_heads: usize, head_dim: usize) -> Self {
        Heads {
            n_q_heads,
            n_kv_heads,
            head_dim,
            q_heads: None,
            kv: KvHeads::All,
        }
    }

    fn cpu(&self) -> HeadLayout<'_> {
        HeadLayout {
            n_q_heads: self.n_q_heads,
            n_kv_heads: self.n_kv_heads,
            head_dim: self.head_dim,
            q_heads: host_indices(self.q_heads),
            kv: self.kv,
        }
    }
}

/// Everything but the tensors. Layouts: `q`, `out` are `[Sq × (Hq_present · d)]`, `k`, `v`
/// `[Sk × (Hkv_present · d)]` (token-major, the projections' natural output). A query row
/// with no admissible key produces an all-zero output row.
#[derive(Clone, Copy, Debug)]
pub struct AttentionParams<'a> {
    pub heads: Heads<'a>,
    pub mask: Mask<'a>,
    /// Per-key validity (`false`: padding, never attended), over all keys.
    pub key_valid: Option<&'a [bool]>,
    /// Softmax scale; `None`: `1/sqrt(head_dim)`.
    pub scale: Option<f32>,
}

impl<'a> AttentionParams<'a> {
    /// No padding, default scale.
    pub fn new(heads: Heads<'a>, mask: Mask<'a>) -> Self {
        AttentionParams {
            heads,
            mask,
            key_valid: None,
            scale: None,
        }
    }
}

/// The attention some query rows give each key, averaged over the present heads:
/// `out[r·Sk + j] = (1/H) Σ_p P_p[queries[r], j]` over all `Sk` keys of the call (prefix
/// keys first), one row of `out` per query; zeros for a fully masked row. FastV ranks
/// visual tokens by one such row, VLA-Cache reads the text rows' maps.
pub struct ReceivedAttention<'a> {
    pub queries: &'a [usize],
    pub out: ViewMut<'a>,
}

/// Keys and values packed once for every call that attends them (a prefix K/V cache that
/// each Euler step of a flow-matching expert reads).
#[derive(Clone, Debug)]
pub struct KvCache {
    form: KvForm,
}

/// A cache in the form of the device it was packed for: the CPU microkernel's panels, or
/// GPU copies of `k` and `v` as given (token-major), which the GPU kernel reads in place.
#[derive(Clone, Debug)]
enum KvForm {
    Cpu(PackedKv),
    Gpu(GpuKv),
}

impl KvCache {
    /// Packs `k`, `v` (`[Sk × (n_kv_heads · head_dim)]` each) for `device`: the CPU's
    /// microkernel panels, or on a GPU copies in device memory that the kernel reads in
    /// place (the cache does not borrow `k` and `v`).
    pub fn pack(
        device: &Device,
        n_kv_heads: usize,
        head_dim: usize,
        k: View<'_>,
        v: View<'_>,
    ) -> Result<KvCache, KernelError> {
        const OP: &str = "KvCache::pack";
        match device.backend() {
            Backend::Wgpu(g) => {
                let sk = k.row_count();
                let (ks, vs) = (k.gpu_f32(g, OP, "k")?, v.gpu_f32(g, OP, "v")?);
                Ok(KvCache {
                    form: KvForm::Gpu(GpuKv::pack(g, n_kv_heads, head_dim, &ks, &vs, sk)?),
                })
            }
            Backend::Cpu(c) => {
                let sk = k.row_count();
                let (ks, vs) = (k.host_f32(OP, "k")?, v.host_f32(OP, "v")?);
                Ok(KvCache {
                    form: KvForm::Cpu(PackedKv::pack(&c.cpu, n_kv_heads, head_dim, ks, vs, sk)?),
                })
            }
        }
    }

    /// Keys held.
    pub fn tokens(&self) -> usize {
        match &self.form {
            KvForm::Cpu(p) => p.tokens(),
            KvForm::Gpu(p) => p.tokens(),
        }
    }
}

/// A cache packed for another kind of device than the one the call runs on.
fn cache_elsewhere(op: &'static str, packed_for: &str, runs_on: &str) -> KernelError {
    KernelError::Operand {
        op,
        operand: "prefix",
        detail: format!(
            "a KvCache packed for {packed_for} where the op runs on {runs_on} (pack it with the call's device)"
        ),
    }
}

fn cpu_params<'a>(p: &'a AttentionParams<'a>) -> CpuParams<'a> {
    CpuParams {
        layout: p.heads.cpu(),
        mask: p.mask,
        key_valid: p.key_valid,
        scale: p.scale,
    }
}

/// `out = softmax(scale · q kᵀ + mask) v` per present head (`Sq` = rows of `q`, `Sk` = rows
/// of `k`); with `energy` (`Hq_present · d` values), also `energy[c] += Σ_i out[i, c]²`;
/// with `received` (`Sk` values), the [`ReceivedAttention`] of its query row.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    device: &Device,
    params: &AttentionParams<'_>,
    q: View<'_>,
    k: View<'_>,
    v: View<'_>,
    out: ViewMut<'_>,
    energy: Option<ViewMut<'_>>,
    received: Option<ReceivedAttention<'_>>,
) -> Result<(), KernelError> {
    match device.backend() {
        Backend::Wgpu(g) => {
            const OP: &str = "attention";
            let o = gpu_operands(g, OP, q, k, v, out, energy, received)?;
            gpu_attention::attention(g, OP, &cpu_params(params), None, o)
        }
        Backend::Cpu(c) => {
            let h = HostOperands::of("attention", q, k, v, out, energy, received)?;
            let p = cpu_params(params);
            let (qs, ks, vs) = (h.q, h.k, h.v);
            cpu_attention(
                &c.cpu, &p, qs, ks, vs, h.sq, h.sk, h.out, h.energy, h.received,
            )
        }
    }
}

/// [`attention`] over the keys of `prefix` followed by the block's own keys `k`, `v`; masks,
/// `key_valid` and causal offsets index the `prefix.tokens() + Sk` keys in that order.
#[allow(clippy::too_many_arguments)]
pub fn attention_with_prefix(
    device: &Device,
    params: &AttentionParams<'_>,
    q: View<'_>,
    prefix: &KvCache,
    k: View<'_>,
    v: View<'_>,
    out: ViewMut<'_>,
    energy: Option<ViewMut<'_>>,
    received: Option<ReceivedAttention<'_>>,
) -> Result<(), KernelError> {
    match device.backend() {
        Backend::Wgpu(g) => {
            const OP: &str = "attention_with_prefix";
            let o = gpu_operands(g, OP, q, k, v, out, energy, received)?;
            let KvForm::Gpu(kv) = &prefix.form else {
                return Err(cache_elsewhere(OP, "the CPU", "a GPU"));
            };
            gpu_attention::attention(g, OP, &cpu_params(params), Some(kv), o)
        }
        Backend::Cpu(c) => {
            let h = HostOperands::of("attention_with_prefix", q, k, v, out, energy, received)?;
            let p = cpu_params(params);
            let KvForm::Cpu(kv) = &prefix.form else {
                return Err(cache_elsewhere("attention_with_prefix", "a GPU", "the CPU"));
            };
            let (qs, ks, vs) = (h.q, h.k, h.v);
            cpu_attention_with_prefix(
                &c.cpu, &p, qs, kv, ks, vs, h.sq, h.sk, h.out, h.energy, h.received,
            )
        }
    }
}

/// One attention call's operands as host slices (the CPU backend's view of them), with
/// the query and key row counts.
struct HostOperands<'a> {
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    out: &'a mut [f32],
    energy: Option<&'a mut [f32]>,
    received: Option<CpuReceived<'a>>,
    sq: usize,
    sk: usize,
}

impl<'a> HostOperands<'a> {
    fn of(
        op: &'static str,
        q: View<'a>,
        k: View<'a>,
        v: View<'a>,
        out: ViewMut<'a>,
        energy: Option<ViewMut<'a>>,
        received: Option<ReceivedAttention<'a>>,
    ) -> Result<Self, KernelError> {
        Ok(HostOperands {
            sq: q.row_count(),
            sk: k.row_count(),
            q: q.host_f32(op, "q")?,
            k: k.host_f32(op, "k")?,
            v: v.host_f32(op, "v")?,
            out: out.host_f32(op, "out")?,
            energy: energy.map(|e| e.host_f32(op, "energy")).transpose()?,
            received: received
                .map(|r| {
                    let out = r.out.host_f32(op, "received")?;
                    Ok::<_, KernelError>(CpuReceived {
                        queries: r.queries,
                        out,
                    })
                })
                .transpose()?,
        })
    }
}

/// One attention call's operands on a GPU: device tensors in place, host data uploaded
/// (host outputs are read back when the op finishes).
#[allow(clippy::too_many_arguments)]
fn gpu_operands<'a>(
    g: &std::sync::Arc<crate::wgpu::Gpu>,
    op: &'static str,
    q: View<'a>,
    k: View<'a>,
    v: View<'a>,
    out: ViewMut<'a>,
    energy: Option<ViewMut<'a>>,
    received: Option<ReceivedAttention<'a>>,
) -> Result<gpu_attention::Operands<'a>, KernelError> {
    Ok(gpu_attention::Operands {
        sq: q.row_count(),
        sk: k.row_count(),
        q: q.gpu_f32(g, op, "q")?,
        k: k.gpu_f32(g, op, "k")?,
        v: v.gpu_f32(g, op, "v")?,
        out: out.gpu_f32(g, op, "out")?,
        energy: energy.map(|e| e.gpu_f32(g, op, "energy")).transpose()?,
        received: received
            .map(|r| Ok::<_, KernelError>((r.queries, r.out.gpu_f32(g, op, "received")?)))
            .transpose()?,
    })
}
