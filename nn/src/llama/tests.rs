//! FastV in the Llama pass: the kept set is the top of layer K − 1's last-position
//! attention row (recomputed here in f64 from the weights), and the shortened layers give
//! exactly what a dense run gives when the dropped tokens are removed from the input of
//! layers ≥ K with their original position ids.

use std::collections::HashMap;

use ecovla_core::eap::EnergySet;
use ecovla_core::eap::{BlockKind, DevicePattern, GroupStructure, PruningPattern};
use ecovla_core::flops::{layer_flops, layer_flops_reading};
use ecovla_core::model::{enumerate_blocks, prepare};
use ecovla_core::tokens::{FastV, ReusePlan, TokenMethod, VisualTokens, VlaCache};
use ecovla_kernels::Packing;

use super::*;
use crate::demo::{self, TensorSet};

const HIDDEN: usize = 32;
const HEADS: usize = 4;
const LAYERS: usize = 4;
const INTERMEDIATE: usize = 48;
const VOCAB: usize = 16;
/// `[BOS, camera 0: 1..6, camera 1: 6..11, text 11..13, last 13]`.
const SEQ: usize = 14;

struct Fixture {
    llm: Llama,
    weights: HashMap<String, Vec<f32>>,
    device: Device,
    _dir: tempfile::TempDir,
}

fn fixture(attention: Attention) -> Fixture {
    let mut t = TensorSet::default();
    demo::llama(&mut t, 3, "m", VOCAB, HIDDEN, LAYERS, INTERMEDIATE);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    t.write(&path).unwrap();
    let ckpt = Checkpoint::open(&path).unwrap();
    let cfg = LlamaConfig {
        hidden_size: HIDDEN,
        intermediate_size: INTERMEDIATE,
        num_hidden_layers: LAYERS,
        num_attention_heads: HEADS,
        vocab_size: VOCAB,
        ..LlamaConfig::default()
    };
    let mut llm = Llama::load(&ckpt, "m", &cfg, attention).unwrap();
    let device = Device::cpu(Some(2));
    prepare(&mut llm, &device, Packing::InPlace).unwrap();
    let weights = t.tensors.into_iter().map(|(n, _, v)| (n, v)).collect();
    Fixture {
        llm,
        weights,
        device,
        _dir: dir,
    }
}

fn visual() -> VisualTokens {
    VisualTokens::new(vec![1..6, 6..11]).unwrap()
}

fn fastv(layer: usize, ratio: f64) -> TokenReduction {
    TokenReduction::new(TokenMethod::FastV(FastV { layer, ratio }), visual())
}

fn input(device: &Device) -> Tensor {
    let mut s = 0x5EED_u64;
    let v: Vec<f32> = (0..SEQ * HIDDEN)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    let mut x = Tensor::default();
    x.resize(device, &[SEQ, HIDDEN]).unwrap();
    ops::copy(
        device,
        Tensor::from_f32(vec![SEQ, HIDDEN], &v).unwrap().view(),
        x.view_mut(),
    )
    .unwrap();
    x
}

/// Layer `l`'s attention from the last position over every key, averaged over heads, in
/// f64 from the weights: RMSNorm, q/k projections, RoPE (rotate-half, θ = 10⁴), softmax.
/// The last position sees every key under either mask.
fn reference_row(f: &Fixture, x: &[f32], l: usize) -> Vec<f64> {
    let w = |n: &str| &f.weights[&format!("m.layers.{l}.{n}")];
    let hd = HIDDEN / HEADS;
    let normed: Vec<Vec<f64>> = (0..SEQ)
        .map(|t| {
            let row = &x[t * HIDDEN..(t + 1) * HIDDEN];
            let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / HIDDEN as f64;
            let inv = 1.0 / (ms + 1e-6).sqrt();
            let g = w("input_layernorm.weight");
            (0..HIDDEN)
                .map(|k| row[k] as f64 * inv * g[k] as f64)
                .collect()
        })
        .collect();
    let project = |wm: &[f32], t: usize| -> Vec<f64> {
        (0..HIDDEN)
            .map(|o| {
                (0..HIDDEN)
                    .map(|k| normed[t][k] * wm[o * HIDDEN + k] as f64)
                    .sum()
            })
            .collect()
    };
    let rope = |v: &mut [f64], pos: usize| {
        for h in 0..HEADS {
            let head = &mut v[h * hd..(h + 1) * hd];
            for i in 0..hd / 2 {
                let a = pos as f64 * 10000f64.powf(-2.0 * i as f64 / hd as f64);
                let (x1, x2) = (head[i], head[i + hd / 2]);
                head[i] = x1 * a.cos() - x2 * a.sin();
                head[i + hd / 2] = x2 * a.cos() + x1 * a.sin();
            }
        }
    };
    let last = SEQ - 1;
    let mut q = project(w("self_attn.q_proj.weight"), last);
    rope(&mut q, last);
    let keys: Vec<Vec<f64>> = (0..SEQ)
        .map(|t| {
            let mut k = project(w("self_attn.k_proj.weight"), t);
            rope(&mut k, t);
            k
        })
        .collect();
    let mut row = vec![0.0; SEQ];
    for h in 0..HEADS {
        let s: Vec<f64> = keys
            .iter()
            .map(|k| {
                (0..hd).map(|c| q[h * hd + c] * k[h * hd + c]).sum::<f64>() / (hd as f64).sqrt()
            })
            .collect();
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = s.iter().map(|v| (v - m).exp()).sum();
        for (r, v) in row.iter_mut().zip(&s) {
            *r += (v - m).exp() / z / HEADS as f64;
        }
    }
    row
}

/// Runs layers `from..to` of `f.llm` on `x` over positions `positions`.
fn run_layers(
    f: &mut Fixture,
    x: &mut Tensor,
    positions: &[i64],
    layers: std::ops::Range<usize>,
    pass: &mut LlmPass<'_>,
) {
    let rope = Rope::new(&f.device, positions, HIDDEN / HEADS, 10000.0).unwrap();
    let mask = match f.llm.attention {
        Attention::Bidirectional => Mask::Full,
        Attention::Causal => Mask::Causal { offset: 0 },
    };
    let ctx = AttentionContext::new(Some(&rope), mask);
    for layer in &f.llm.layers[layers] {
        layer
            .forward(&f.device, x, &ctx, pass, &mut f.llm.ws)
            .unwrap();
    }
}

fn final_norm(f: &Fixture, x: &Tensor) -> Vec<f32> {
    let mut out = Tensor::default();
    let (s, d) = x.view().shape();
    out.resize(&f.device, &[s, d]).unwrap();
    ops::rms_norm(
        &f.device,
        x.view(),
        Gain::Mul(&f.llm.norm),
        f.llm.shape.rms_eps,
        out.view_mut(),
    )
    .unwrap();
    out.to_f32_vec().unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn check_fastv(attention: Attention, layer: usize, ratio: f64) {
    let mut f = fixture(attention);
    let dev = f.device.clone();
    let x0 = input(&dev);

    // The reduced pass.
    let mut x = x0.clone();
    let mut tokens = fastv(layer, ratio);
    let mut last = Tensor::default();
    f.llm
        .forward(&dev, &mut x, LlmPass::Dense, &mut tokens, None, &mut last)
        .unwrap();
    let kept = tokens.kept().unwrap().clone();

    // The kept set: the top ⌈(1 − R)·10⌉ visual tokens of layer K − 1's last-row attention.
    let mut xr = x0.clone();
    let all: Vec<i64> = (0..SEQ as i64).collect();
    run_layers(&mut f, &mut xr, &all, 0..layer - 1, &mut LlmPass::Dense);
    let row = reference_row(&f, &xr.to_f32_vec().unwrap(), layer - 1);
    let mut ranked: Vec<usize> = (1..11).collect();
    ranked.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
    let keep = 10 - (ratio * 10.0).floor() as usize;
    assert!(
        row[ranked[keep - 1]] - row[ranked[keep]] > 1e-4,
        "the fixture's cut is not a near-tie"
    );
    let mut want_visual = ranked[..keep].to_vec();
    want_visual.sort_unstable();
    assert_eq!(
        kept.visual, want_visual,
        "{attention:?} K={layer} R={ratio}"
    );
    let want_positions: Vec<usize> = std::iter::once(0)
        .chain(want_visual.iter().copied())
        .chain(11..SEQ)
        .collect();
    assert_eq!(kept.positions, want_positions);
    assert_eq!(kept.layer, layer);

    // The shortened layers: exactly the dense layers ≥ K on the kept rows at their
    // original positions.
    run_layers(&mut f, &mut xr, &all, layer - 1..layer, &mut LlmPass::Dense);
    assert_eq!(
        bits(&xr.to_f32_vec().unwrap()),
        bits(&x.to_f32_vec().unwrap())
    );
    let mut short = Tensor::default();
    short.resize(&dev, &[kept.positions.len(), HIDDEN]).unwrap();
    ops::select_rows(&dev, xr.view(), &kept.positions, short.view_mut()).unwrap();
    let positions: Vec<i64> = kept.positions.iter().map(|&p| p as i64).collect();
    let mut want = short.clone();
    run_layers(
        &mut f,
        &mut want,
        &positions,
        layer..LAYERS,
        &mut LlmPass::Dense,
    );
    let got = last.to_f32_vec().unwrap();
    assert_eq!(bits(&got), bits(&final_norm(&f, &want)), "{attention:?}");

    // A position-id mistake (renumbering the kept rows 0..n) changes the result: the
    // comparison above would catch it.
    let renumbered: Vec<i64> = (0..kept.positions.len() as i64).collect();
    let mut wrong = short;
    run_layers(
        &mut f,
        &mut wrong,
        &renumbered,
        layer..LAYERS,
        &mut LlmPass::Dense,
    );
    assert_ne!(bits(&got), bits(&final_norm(&f, &wrong)));

    // FLOPs: layers < K over 14 tokens, layers ≥ K over the kept ones, plus the probe row.
    let shape = f.llm.shape.layer_shape();
    let n = kept.positions.len();
    let want_flops: u64 = (0..LAYERS)
        .map(|l| {
            let s = if l < layer { SEQ } else { n };
            layer_flops(&shape, s, s, HEADS, INTERMEDIATE)
        })
        .sum::<u64>()
        + 2 * (SEQ * HIDDEN) as u64
        + 4 * (n * HIDDEN) as u64;
    assert_eq!(
        f.llm.flops_tokens(SEQ, None, Some(&kept), None, false),
        want_flops
    );
    assert!(
        f.llm.flops_tokens(SEQ, None, Some(&kept), None, false)
            < f.llm.flops(SEQ, None, None, false)
    );
}

#[test]
fn fastv_bidirectional_keeps_the_most_attended_visual_tokens_and_their_positions() {
    check_fastv(Attention::Bidirectional, 2, 0.5);
    check_fastv(Attention::Bidirectional, 1, 0.75);
}

#[test]
fn fastv_causal_keeps_the_most_attended_visual_tokens_and_their_positions() {
    check_fastv(Attention::Causal, 2, 0.5);
    check_fastv(Attention::Causal, 3, 0.3);
}

#[test]
fn fastv_composes_with_a_sparse_channel_pattern() {
    let mut f = fixture(Attention::Bidirectional);
    let dev = f.device.clone();
    let blocks = enumerate_blocks(&mut f.llm).unwrap();
    let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
    let mut pattern = PruningPattern::dense(&structures);
    for (b, s) in structures.iter().enumerate().skip(2) {
        let kept: Vec<u32> = (0..s.groups() as u32).filter(|g| g % 4 != 1).collect();
        pattern.set_kept(b, &kept);
    }
    let device_pattern = {
        let mut p = DevicePattern::dense(&dev, &structures);
        p.update(&pattern);
        p
    };
    let x0 = input(&dev);
    let mut x = x0.clone();
    let mut tokens = fastv(2, 0.5);
    let mut last = Tensor::default();
    f.llm
        .forward(
            &dev,
            &mut x,
            LlmPass::Sparse(&device_pattern),
            &mut tokens,
            None,
            &mut last,
        )
        .unwrap();
    let kept = tokens.kept().unwrap().clone();

    let mut want = x0;
    let all: Vec<i64> = (0..SEQ as i64).collect();
    run_layers(
        &mut f,
        &mut want,
        &all,
        0..2,
        &mut LlmPass::Sparse(&device_pattern),
    );
    let mut short = Tensor::default();
    short.resize(&dev, &[kept.positions.len(), HIDDEN]).unwrap();
    ops::select_rows(&dev, want.view(), &kept.positions, short.view_mut()).unwrap();
    let positions: Vec<i64> = kept.positions.iter().map(|&p| p as i64).collect();
    run_layers(
        &mut f,
        &mut short,
        &positions,
        2..LAYERS,
        &mut LlmPass::Sparse(&device_pattern),
    );
    assert_eq!(
        bits(&last.to_f32_vec().unwrap()),
        bits(&final_norm(&f, &short))
    );
    assert!(
        f.llm
            .flops_tokens(SEQ, Some(&pattern), Some(&kept), None, false)
            < f.llm.flops_tokens(SEQ, None, Some(&kept), None, false)
    );
}

#[test]
fn a_fastv_layer_outside_the_model_is_an_error_naming_the_key() {
    let mut f = fixture(Attention::Causal);
    let dev = f.device.clone();
    let mut x = input(&dev);
    let mut last = Tensor::default();
    let e = f
        .llm
        .forward(
            &dev,
            &mut x,
            LlmPass::Dense,
            &mut fastv(LAYERS, 0.5),
            None,
            &mut last,
        )
        .unwrap_err();
    assert!(e.to_string().contains("tokens.fastv.layer"), "{e}");
}

// VLA-Cache: the reusing pass against dense passes.

/// `[BOS, camera 0: 1..6, camera 1: 6..11, text 11..13, last 13]`, text rows 11..14.
fn vla_cache(plan: ReusePlan) -> TokenReduction {
    let method = TokenMethod::VlaCache(VlaCache {
        locations: plan.cuts.iter().map(|c| c.0).collect(),
        attention_layer: 1,
        ..VlaCache::default()
    });
    TokenReduction::new(method, visual().with_text(11..SEQ)).with_plan(plan)
}

fn plan(cuts: &[(usize, &[usize])], stamp: u64, reuse_from: Option<u64>) -> ReusePlan {
    ReusePlan {
        cuts: cuts.iter().map(|(l, r)| (*l, r.to_vec())).collect(),
        stat_rows: (11..SEQ).collect(),
        stamp,
        reuse_from,
    }
}

/// The final-norm rows of a pass over `x0`.
fn output(
    f: &mut Fixture,
    x0: &Tensor,
    pass: LlmPass<'_>,
    tokens: &mut TokenReduction,
) -> Vec<f32> {
    let dev = f.device.clone();
    let (mut x, mut last) = (x0.clone(), Tensor::default());
    f.llm
        .forward(&dev, &mut x, pass, tokens, None, &mut last)
        .unwrap();
    last.to_f32_vec().unwrap()
}

fn dense_output(f: &mut Fixture, x0: &Tensor) -> Vec<f32> {
    output(f, x0, LlmPass::Dense, &mut TokenReduction::none())
}

fn reuse_pass(f: &mut Fixture, x0: &Tensor, tokens: &mut TokenReduction) -> Vec<f32> {
    output(f, x0, LlmPass::Dense, tokens)
}

fn rows_of(v: &[f32], rows: &[usize]) -> Vec<f32> {
    rows.iter()
        .flat_map(|&r| v[r * HIDDEN..(r + 1) * HIDDEN].iter().copied())
        .collect()
}

/// On an unchanged input the cached keys and values are exactly what a dense pass computes,
/// so the recomputed rows equal the dense pass's, bit for bit: a mistake in the position
/// ids, the mask over the whole sequence, the rows the keys are written to, or the layer
/// a cached key comes from would show.
fn check_unchanged_input_reuse(attention: Attention) {
    let mut f = fixture(attention);
    let x0 = input(&f.device);
    let dense = dense_output(&mut f, &x0);

    // The first pass reuses nothing and equals the dense pass.
    let mut first = vla_cache(plan(&[(1, &[]), (2, &[])], 7, None));
    let got = reuse_pass(&mut f, &x0, &mut first);
    assert_eq!(
        bits(&got),
        bits(&dense),
        "{attention:?}: the pass that fills the cache"
    );

    // Then 3 tokens leave at layer 1 and 6 (the 3 again) at layer 2.
    let cuts: [(usize, &[usize]); 2] = [(1, &[2, 7, 9]), (2, &[1, 2, 5, 7, 9, 10])];
    let mut second = vla_cache(plan(&cuts, 8, Some(7)));
    let got = reuse_pass(&mut f, &x0, &mut second);
    let kept = second.kept().unwrap().clone();
    let want_rows: Vec<usize> = (0..SEQ).filter(|p| !cuts[1].1.contains(p)).collect();
    assert_eq!(kept.positions, want_rows);
    assert_eq!(kept.visual, [3, 4, 6, 8]);
    assert_eq!((kept.layer, kept.earlier.clone()), (2, vec![(1, SEQ - 3)]));
    assert_eq!(
        bits(&got),
        bits(&rows_of(&dense, &want_rows)),
        "{attention:?}: the recomputed rows"
    );

    // The maps: 4 layers × 3 text rows × 14 keys, each row a distribution.
    let (_, maps) = second.reuse_record().unwrap();
    assert_eq!(maps.len(), LAYERS * 3 * SEQ);
    for row in maps.chunks_exact(SEQ) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    // Layer 0's text rows against the reference in f64 (the last row sees every key).
    let last_row = &maps[2 * SEQ..3 * SEQ];
    let want = reference_row(&f, &x0.to_f32_vec().unwrap(), 0);
    for (g, w) in last_row.iter().zip(&want) {
        assert!((f64::from(*g) - w).abs() < 1e-5, "{g} vs {w}");
    }

    // FLOPs: queries over the rows each layer runs on, keys over the whole sequence, and
    // the 3 text rows' maps at every layer.
    let shape = f.llm.shape.layer_shape();
    let hd = HIDDEN / HEADS;
    let want_flops: u64 = (0..LAYERS)
        .map(|l| {
            let s = [SEQ, SEQ - 3, SEQ - 6, SEQ - 6][l];
            layer_flops(&shape, s, SEQ, HEADS, INTERMEDIATE) + (2 * 3 * SEQ * hd * HEADS) as u64
        })
        .sum::<u64>()
        + 4 * ((SEQ - 6) * HIDDEN) as u64;
    assert_eq!(
        f.llm.flops_tokens(SEQ, None, Some(&kept), None, false),
        want_flops
    );
}

#[test]
fn vla_cache_on_an_unchanged_bidirectional_input_recomputes_the_dense_rows_exactly() {
    check_unchanged_input_reuse(Attention::Bidirectional);
}

#[test]
fn vla_cache_on_an_unchanged_causal_input_recomputes_the_dense_rows_exactly() {
    check_unchanged_input_reuse(Attention::Causal);
}

#[test]
fn vla_cache_reads_the_cache_only_for_the_pass_that_wrote_it() {
    let mut f = fixture(Attention::Causal);
    let x_a = input(&f.device);
    let mut x_b = x_a.clone();
    ops::scale(&f.device, x_b.rows_mut(1..11).unwrap(), 0.5).unwrap();
    let dense_b = dense_output(&mut f, &x_b);
    reuse_pass(&mut f, &x_a, &mut vla_cache(plan(&[(2, &[])], 1, None)));
    let cuts: [(usize, &[usize]); 1] = [(2, &[3, 4, 8])];
    let rows: Vec<usize> = (0..SEQ).filter(|p| !cuts[0].1.contains(p)).collect();

    // A plan naming another pass recomputes everything: the dense result.
    let mut stale = vla_cache(plan(&cuts, 2, Some(99)));
    assert_eq!(bits(&reuse_pass(&mut f, &x_b, &mut stale)), bits(&dense_b));
    assert_eq!(stale.kept().unwrap().visual.len(), 10);

    // The cache now holds pass 2 (x_b's keys): reusing them on x_b is exact again ...
    let mut served = vla_cache(plan(&cuts, 3, Some(2)));
    let got = reuse_pass(&mut f, &x_b, &mut served);
    assert_eq!(bits(&got), bits(&rows_of(&dense_b, &rows)));

    // ... while x_a's keys, reused on x_b, change the recomputed rows.
    reuse_pass(&mut f, &x_a, &mut vla_cache(plan(&[(2, &[])], 4, None)));
    let mut across = vla_cache(plan(&cuts, 5, Some(4)));
    let got = reuse_pass(&mut f, &x_b, &mut across);
    assert_ne!(bits(&got), bits(&rows_of(&dense_b, &rows)));
}

/// A dense pass's cache serves a sparse pass, which takes its kept heads' columns (MHA).
/// With only the last layer's heads pruned every earlier layer's hidden states are the
/// dense ones, so the dense pass's keys and values at the last layer are exactly what the
/// sparse pass computes for the reused rows: the recomputed rows equal the sparse pass's
/// without reuse, bit for bit. Taking the first heads, or the kept ones in another order,
/// would show.
#[test]
fn vla_cache_from_a_dense_pass_serves_a_pass_with_pruned_heads() {
    for attention in [Attention::Bidirectional, Attention::Causal] {
        let mut f = fixture(attention);
        let dev = f.device.clone();
        let blocks = enumerate_blocks(&mut f.llm).unwrap();
        let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
        let last_attention = blocks
            .iter()
            .position(|b| b.layer == LAYERS - 1 && b.kind == BlockKind::Attention)
            .unwrap();
        let mut pattern = PruningPattern::dense(&structures);
        pattern.set_kept(last_attention, &[1, 3]);
        let mut sparse = DevicePattern::dense(&dev, &structures);
        sparse.update(&pattern);
        let x0 = input(&dev);
        let want = output(
            &mut f,
            &x0,
            LlmPass::Sparse(&sparse),
            &mut TokenReduction::none(),
        );

        reuse_pass(
            &mut f,
            &x0,
            &mut vla_cache(plan(&[(1, &[]), (2, &[])], 7, None)),
        );
        let cuts: [(usize, &[usize]); 2] = [(1, &[2, 7, 9]), (2, &[1, 2, 5, 7, 9, 10])];
        let rows: Vec<usize> = (0..SEQ).filter(|p| !cuts[1].1.contains(p)).collect();
        let mut from_dense = vla_cache(plan(&cuts, 8, Some(7)));
        let got = output(&mut f, &x0, LlmPass::Sparse(&sparse), &mut from_dense);
        assert_eq!(from_dense.kept().unwrap().positions, rows);
        assert_eq!(
            bits(&got),
            bits(&rows_of(&want, &rows)),
            "{attention:?}: reusing a dense pass's keys"
        );

        // The cache now holds the sparse pass's heads: the next sparse pass reads it as is.
        let mut again = vla_cache(plan(&cuts, 9, Some(8)));
        let got = output(&mut f, &x0, LlmPass::Sparse(&sparse), &mut again);
        assert_eq!(
            bits(&got),
            bits(&rows_of(&want, &rows)),
            "{attention:?}: reusing the sparse pass's keys"
        );
    }
}

fn output_reading(
    f: &mut Fixture,
    x0: &Tensor,
    pass: LlmPass<'_>,
    tokens: &mut TokenReduction,
    read: Range<usize>,
) -> Vec<f32> {
    let dev = f.device.clone();
    let (mut x, mut last) = (x0.clone(), Tensor::default());
    f.llm
        .forward(&dev, &mut x, pass, tokens, Some(read.clone()), &mut last)
        .unwrap();
    assert_eq!(last.view().shape(), (read.len(), HIDDEN));
    last.to_f32_vec().unwrap()
}

/// The last `n` rows of a row-major `? × HIDDEN` buffer.
fn last_rows(v: &[f32], n: usize) -> &[f32] {
    &v[v.len() - n * HIDDEN..]
}

/// Read rows: the last layer computes only them, and they come out exactly as those rows
/// of the whole pass — dense, sparse, after FastV's cut — while a pass collecting energies
/// computes every row, so its energies are those of the whole pass.
#[test]
fn reading_some_rows_gives_exactly_those_rows_of_the_whole_pass() {
    for attention in [Attention::Bidirectional, Attention::Causal] {
        let mut f = fixture(attention);
        let dev = f.device.clone();
        let x0 = input(&dev);
        let blocks = enumerate_blocks(&mut f.llm).unwrap();
        let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
        let mut pattern = PruningPattern::dense(&structures);
        for (b, s) in structures.iter().enumerate() {
            let kept: Vec<u32> = (0..s.groups() as u32).filter(|g| g % 3 != 2).collect();
            pattern.set_kept(b, &kept);
        }
        let mut sparse = DevicePattern::dense(&dev, &structures);
        sparse.update(&pattern);
        let none = || TokenReduction::none();

        let whole = output(&mut f, &x0, LlmPass::Dense, &mut none());
        let whole_sparse = output(&mut f, &x0, LlmPass::Sparse(&sparse), &mut none());
        for read in [11..14, 13..14, 0..1, 4..9, 0..SEQ] {
            let rows = &whole[read.start * HIDDEN..read.end * HIDDEN];
            let got = output_reading(&mut f, &x0, LlmPass::Dense, &mut none(), read.clone());
            assert_eq!(bits(&got), bits(rows), "{attention:?} dense {read:?}");
            let rows = &whole_sparse[read.start * HIDDEN..read.end * HIDDEN];
            let pass = LlmPass::Sparse(&sparse);
            let got = output_reading(&mut f, &x0, pass, &mut none(), read.clone());
            assert_eq!(bits(&got), bits(rows), "{attention:?} sparse {read:?}");
        }

        // After FastV's cut the read positions (never visual) are the kept rows' last.
        for layer in [1, 2, 3] {
            let whole = output(&mut f, &x0, LlmPass::Dense, &mut fastv(layer, 0.5));
            for read in [11..14, 13..14] {
                let got = output_reading(
                    &mut f,
                    &x0,
                    LlmPass::Dense,
                    &mut fastv(layer, 0.5),
                    read.clone(),
                );
                let want = last_rows(&whole, read.len());
                assert_eq!(
                    bits(&got),
                    bits(want),
                    "{attention:?} FastV K={layer} {read:?}"
                );
            }
        }
        let (mut x, mut last) = (x0.clone(), Tensor::default());
        let e = f
            .llm
            .forward(
                &dev,
                &mut x,
                LlmPass::Dense,
                &mut fastv(2, 0.5),
                Some(3..12),
                &mut last,
            )
            .unwrap_err();
        assert!(e.to_string().contains("dropped"), "{e}");
        let e = f
            .llm
            .forward(
                &dev,
                &mut x,
                LlmPass::Dense,
                &mut none(),
                Some(12..SEQ + 1),
                &mut last,
            )
            .unwrap_err();
        assert!(e.to_string().contains("rows read from the LLM"), "{e}");

        // Collecting: every row of the last layer, the same energies as without reading.
        let mut all_rows = EnergySet::new(&structures);
        output(&mut f, &x0, LlmPass::Collect(&mut all_rows), &mut none());
        let mut reading = EnergySet::new(&structures);
        let got = output_reading(
            &mut f,
            &x0,
            LlmPass::Collect(&mut reading),
            &mut none(),
            13..14,
        );
        assert_eq!(
            bits(&got),
            bits(last_rows(&whole, 1)),
            "{attention:?} collecting"
        );
        for b in 0..structures.len() {
            assert_eq!(bits(reading.block(b)), bits(all_rows.block(b)), "block {b}");
        }
    }
}

/// The FLOPs of a pass that reads `r` rows: the last layer's k, v and input norm over every
/// token, the rest of it over the `r` rows, the final norm over them; a collecting pass
/// runs the whole last layer.
#[test]
fn a_pass_reading_some_rows_counts_its_last_layer_over_them() {
    let f = fixture(Attention::Causal);
    let shape = f.llm.shape.layer_shape();
    let (read, r) = (11..14, 3);
    let layers = |last: u64| {
        (0..LAYERS - 1)
            .map(|_| layer_flops(&shape, SEQ, SEQ, HEADS, INTERMEDIATE))
            .sum::<u64>()
            + last
    };
    let reading = layer_flops_reading(&shape, SEQ, r, SEQ, HEADS, INTERMEDIATE);
    let whole = layer_flops(&shape, SEQ, SEQ, HEADS, INTERMEDIATE);
    assert!(reading < whole);
    let norm = |rows: usize| 4 * (rows * HIDDEN) as u64;
    assert_eq!(
        f.llm.flops(SEQ, None, Some(read.clone()), false),
        layers(reading) + norm(r)
    );
    assert_eq!(
        f.llm.flops(SEQ, None, Some(read), true),
        layers(whole) + norm(r)
    );
    assert_eq!(
        f.llm.flops(SEQ, None, None, false),
        layers(whole) + norm(SEQ)
    );
}

/// A VLA-Cache pass that reads some rows computes its last layer over them and the text rows
/// (the span that covers both): the read rows and every layer's attention maps come out
/// exactly as without reading, and the FLOPs count that span.
#[test]
fn vla_cache_reading_some_rows_keeps_its_rows_and_maps() {
    for attention in [Attention::Bidirectional, Attention::Causal] {
        let mut f = fixture(attention);
        let dev = f.device.clone();
        let x0 = input(&dev);
        let cuts: [(usize, &[usize]); 1] = [(2, &[3, 4, 8])];
        let mut runs = Vec::new();
        for read in [None, Some(13..14)] {
            reuse_pass(&mut f, &x0, &mut vla_cache(plan(&[(2, &[])], 1, None)));
            let mut tokens = vla_cache(plan(&cuts, 2, Some(1)));
            let (mut x, mut last) = (x0.clone(), Tensor::default());
            f.llm
                .forward(&dev, &mut x, LlmPass::Dense, &mut tokens, read, &mut last)
                .unwrap();
            let maps = tokens.reuse_record().unwrap().1.to_vec();
            runs.push((
                last.to_f32_vec().unwrap(),
                maps,
                tokens.kept().unwrap().clone(),
            ));
        }
        let (whole, whole_maps, kept) = &runs[0];
        let (got, maps, _) = &runs[1];
        assert_eq!(bits(got), bits(last_rows(whole, 1)), "{attention:?}");
        assert_eq!(bits(maps), bits(whole_maps), "{attention:?} maps");

        // FLOPs: the last layer over the text rows 11..14, which cover the read row.
        assert_eq!(kept.last_layer_span(&(13..14)), 11..14);
        let reading = f
            .llm
            .flops_tokens(SEQ, None, Some(kept), Some(13..14), false);
        let every = f.llm.flops_tokens(SEQ, None, Some(kept), None, false);
        let shape = f.llm.shape.layer_shape();
        let n = kept.positions.len();
        let last = |rows| layer_flops_reading(&shape, n, rows, SEQ, HEADS, INTERMEDIATE);
        let norm = |rows: usize| 4 * (rows * HIDDEN) as u64;
        assert_eq!(every - reading, last(n) - last(3) + norm(n) - norm(1));
    }
}
