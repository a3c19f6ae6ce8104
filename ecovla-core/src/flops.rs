//! Analytic FLOPs accounting (the paper's FLOPs column): a multiply-add counts 2.
//!
//! A transformer decoder layer over `S` query tokens attending to `S_k` keys, with `h` kept
//! query heads of size `d_h` (of `H`), `H_kv` key/value heads, hidden size `D` and `c` kept
//! intermediate channels (of `C`):
//!
//! ```text
//! q        2·S·D·h·d_h
//! k, v     2·2·S·D·h_kv·d_h      h_kv = h (MHA: pruned with q) or H_kv (GQA/MQA)
//! RoPE     3·S·(h + h_kv)·d_h    (rotate-half: a multiply-add and a multiply per element)
//! scores   2·S·S_k·h·d_h
//! softmax  5·S·S_k·h             (max, subtract, exp, sum, divide)
//! values   2·S·S_k·h·d_h
//! o        2·S·h·d_h·D
//! MLP      gated: 2·S·D·c·2 + 2·S·c·D + 2·S·c (activation and product); plain: 2·S·D·c·2 + S·c
//! norms    2 × 4·S·D             (square-sum, rsqrt-scale, weight)
//! ```
//! Norms and elementwise terms are small but counted, so dense and sparse totals are exact
//! for the formula, not for a particular kernel.
//!
//! A layer of which only `R ≤ S` rows are read (the last layer, when the expert reads a few
//! positions' hidden states, or none of them but the K/V cache) computes k, v, RoPE on k and
//! the input norm over all `S` tokens, and everything else over the `R` rows: `S` becomes
//! `R` in the q, RoPE-on-q, scores, softmax, values, o, MLP and second-norm terms.

/// How a layer's MLP is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MlpKind {
    /// gate/up → activation ⊙ → down (SwiGLU, GeGLU).
    Gated,
    /// fc1 → activation → fc2 (ViT, DiT).
    Plain,
}

/// The dimensions of one decoder layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerShape {
    pub hidden: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub intermediate: usize,
    pub mlp: MlpKind,
    /// Whether the layer applies RoPE to q and k.
    pub rope: bool,
}

impl LayerShape {
    /// MHA: key/value heads are pruned together with the query heads.
    pub fn is_mha(&self) -> bool {
        self.kv_heads == self.heads
    }
}

/// FLOPs of one layer over `seq` query tokens and `keys` keys, with `kept_heads` query
/// heads and `kept_channels` MLP channels.
pub fn layer_flops(
    shape: &LayerShape,
    seq: usize,
    keys: usize,
    kept_heads: usize,
    kept_channels: usize,
) -> u64 {
    layer_flops_reading(shape, seq, seq, keys, kept_heads, kept_channels)
}

/// [`layer_flops`] of a layer over `seq` tokens of which only `rows` are read (see the
/// module docs; `rows = seq`: the whole layer, `0`: its keys and values only).
pub fn layer_flops_reading(
    shape: &LayerShape,
    seq: usize,
    rows: usize,
    keys: usize,
    kept_heads: usize,
    kept_channels: usize,
) -> u64 {
    let norms = norm_flops(shape, seq) / 2 + norm_flops(shape, rows) / 2;
    let attention = match rows {
        0 => key_value_flops(shape, seq, kept_heads),
        _ => attention_flops_reading(shape, seq, rows, keys, kept_heads),
    };
    attention + mlp_flops(shape, rows, kept_channels) + norms
}

/// The attention half: projections, RoPE, scores, softmax, values.
pub fn attention_flops(shape: &LayerShape, seq: usize, keys: usize, kept_heads: usize) -> u64 {
    attention_flops_reading(shape, seq, seq, keys, kept_heads)
}

/// [`attention_flops`] with k and v over `seq` tokens and the rest over `rows` query rows.
pub fn attention_flops_reading(
    shape: &LayerShape,
    seq: usize,
    rows: usize,
    keys: usize,
    kept_heads: usize,
) -> u64 {
    let o = 2 * (rows * kept_heads * shape.head_dim * shape.hidden) as u64;
    attention_maps_flops(shape, seq, rows, keys, kept_heads) + o
}

/// [`attention_flops_reading`] without `o`: the attention of `rows` query rows over `keys`
/// keys, with k and v over `seq` tokens (a layer of which only the keys, values and some
/// rows' attention maps are read).
pub fn attention_maps_flops(
    shape: &LayerShape,
    seq: usize,
    rows: usize,
    keys: usize,
    kept_heads: usize,
) -> u64 {
    let (r, sk, d, dh) = (
        rows as u64,
        keys as u64,
        shape.hidden as u64,
        shape.head_dim as u64,
    );
    let h = kept_heads as u64;
    let q = 2 * r * d * h * dh;
    let rope_q = if shape.rope { 3 * r * h * dh } else { 0 };
    let scores = 2 * r * sk * h * dh;
    let softmax = 5 * r * sk * h;
    let values = 2 * r * sk * h * dh;
    key_value_flops(shape, seq, kept_heads) + q + rope_q + scores + softmax + values
}

/// The k and v projections of `seq` tokens and RoPE on k (MHA: `kept_heads` k/v heads).
pub fn key_value_flops(shape: &LayerShape, seq: usize, kept_heads: usize) -> u64 {
    let (s, d, dh) = (seq as u64, shape.hidden as u64, shape.head_dim as u64);
    let h_kv = if shape.is_mha() {
        kept_heads as u64
    } else {
        shape.kv_heads as u64
    };
    let kv = 2 * 2 * s * d * h_kv * dh;
    let rope = if shape.rope { 3 * s * h_kv * dh } else { 0 };
    kv + rope
}

/// The MLP half.
pub fn mlp_flops(shape: &LayerShape, seq: usize, kept_channels: usize) -> u64 {
    let (s, d, c) = (seq as u64, shape.hidden as u64, kept_channels as u64);
    match shape.mlp {
        MlpKind::Gated => 2 * s * d * c * 2 + 2 * s * c * d + 2 * s * c,
        MlpKind::Plain => 2 * s * d * c + 2 * s * c * d + s * c,
    }
}

/// The two norms of a pre-norm layer.
pub fn norm_flops(shape: &LayerShape, seq: usize) -> u64 {
    2 * 4 * seq as u64 * shape.hidden as u64
}

/// A dense linear layer `[S × in] → [S × out]` with bias.
pub fn linear_flops(seq: usize, inputs: usize, outputs: usize) -> u64 {
    (2 * inputs as u64 + 1) * seq as u64 * outputs as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    const LLAMA7B: LayerShape = LayerShape {
        hidden: 4096,
        heads: 32,
        kv_heads: 32,
        head_dim: 128,
        intermediate: 11008,
        mlp: MlpKind::Gated,
        rope: true,
    };

    #[test]
    fn llama_layer_matches_a_hand_count() {
        let (s, d, c, hd) = (10u64, 4096u64, 11008u64, 128u64);
        let h = 32u64;
        let want = 4 * 2 * s * d * d // q, k, v, o
            + 3 * s * 2 * h * hd // rope on q and k
            + 2 * 2 * s * s * h * hd + 5 * s * s * h // scores, values, softmax
            + 3 * 2 * s * d * c + 2 * s * c // mlp
            + 8 * s * d; // norms
        assert_eq!(layer_flops(&LLAMA7B, 10, 10, 32, 11008), want);
    }

    #[test]
    fn mha_pruning_shrinks_kv_but_mqa_keeps_it() {
        let dense = attention_flops(&LLAMA7B, 7, 7, 32);
        let half = attention_flops(&LLAMA7B, 7, 7, 16);
        assert_eq!(2 * half, dense, "MHA attention scales with kept heads");

        let gemma = LayerShape {
            hidden: 2048,
            heads: 8,
            kv_heads: 1,
            head_dim: 256,
            intermediate: 16384,
            mlp: MlpKind::Gated,
            rope: true,
        };
        let (s, d, dh) = (5u64, 2048u64, 256u64);
        let kv = 2 * 2 * s * d * dh;
        let rope_kv = 3 * s * dh;
        let f8 = attention_flops(&gemma, 5, 5, 8);
        let f4 = attention_flops(&gemma, 5, 5, 4);
        // The single KV head's projections and RoPE do not shrink.
        assert_eq!(f8 - kv - rope_kv, 2 * (f4 - kv - rope_kv));
    }

    #[test]
    fn a_layer_read_at_some_rows_counts_them_and_the_keys_of_all() {
        let (s, r, d, c, hd, h) = (10u64, 3u64, 4096u64, 11008u64, 128u64, 32u64);
        let want = 2 * 2 * s * d * d + 3 * s * h * hd // k, v and RoPE on k: every token
            + 2 * 2 * r * d * d + 3 * r * h * hd // q, o and RoPE on q: the read rows
            + 2 * 2 * r * s * h * hd + 5 * r * s * h // scores, values, softmax
            + 3 * 2 * r * d * c + 2 * r * c // mlp
            + 4 * s * d + 4 * r * d; // the input norm over all, the second over the rows
        assert_eq!(layer_flops_reading(&LLAMA7B, 10, 3, 10, 32, 11008), want);
        assert_eq!(
            layer_flops_reading(&LLAMA7B, 10, 10, 10, 32, 11008),
            layer_flops(&LLAMA7B, 10, 10, 32, 11008)
        );
        let kv_only = 2 * 2 * s * d * d + 3 * s * h * hd + 4 * s * d;
        assert_eq!(layer_flops_reading(&LLAMA7B, 10, 0, 10, 32, 11008), kv_only);
    }

    #[test]
    fn mlp_is_linear_in_kept_channels() {
        assert_eq!(
            mlp_flops(&LLAMA7B, 605, 11008),
            2 * mlp_flops(&LLAMA7B, 605, 5504)
        );
        assert_eq!(linear_flops(3, 4, 5), (2 * 4 + 1) * 3 * 5);
    }
}
