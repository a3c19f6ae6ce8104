//! The tiny demo π0.5 against an independent naive f64 reference of the Gemma prefix and the
//! flow-matching expert (written from `docs/architectures.md`, reading the tensors by
//! their checkpoint names), plus layout equivalence, determinism, sparsity and snapshots.

use ecovla_checkpoint::{Checkpoint, LoadOptions, NameRemap};
use ecovla_core::eap::{DevicePattern, GroupStructure, PruningPattern};
use ecovla_core::model::{ActionExpert, Backbone, LlmPass};
use ecovla_core::observation::{Observation, RgbImage};
use ecovla_kernels::{Device, Tensor};
use ecovla_nn::sampling::flow::euler_times;
use ecovla_pi05::demo::{write_demo, DEMO_DIMS};
use ecovla_pi05::model::time_embedding;
use ecovla_pi05::{build_model, Pi05Backbone, Pi05Checkpoint, Pi05Expert, PrefixLayout};

const P: &str = "paligemma_with_expert.paligemma.model.language_model";
const E: &str = "paligemma_with_expert.gemma_expert.model";

fn image(w: usize, h: usize, seed: u8) -> RgbImage {
    RgbImage {
        width: w,
        height: h,
        data: (0..w * h * 3)
            .map(|i| ((i * 7 + (i / (3 * w)) * 13) as u8).wrapping_add(seed))
            .collect(),
    }
}

fn obs() -> Observation {
    Observation {
        images: vec![image(224, 224, 0), image(320, 240, 91)],
        state: vec![0.1, -0.4, 0.7, 0.0, 0.3, -0.9, 0.5, 1.2],
        prompt: "pick up the black bowl and place it on the plate".into(),
    }
}

struct Fixture {
    _dir: tempfile::TempDir,
    weights: Checkpoint,
    backbone: Pi05Backbone,
    expert: Pi05Expert,
}

fn fixture(seed: u64) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    write_demo(dir.path(), seed, &DEMO_DIMS).unwrap();
    let ckpt = Pi05Checkpoint::open(dir.path(), None).unwrap();
    let (backbone, expert) = build_model(&Device::cpu(Some(2)), ckpt).unwrap();
    let opts = LoadOptions::default().remap(NameRemap::new().strip_prefix("model."));
    let weights = Checkpoint::open_with(dir.path().join("model.safetensors"), &opts).unwrap();
    Fixture {
        _dir: dir,
        weights,
        backbone,
        expert,
    }
}

// ---- naive f64 reference ----------------------------------------------------------------

struct R<'a>(&'a Checkpoint);

impl R<'_> {
    fn w(&self, n: &str) -> Vec<f64> {
        self.0
            .get(n)
            .unwrap()
            .to_f32_vec()
            .unwrap()
            .into_iter()
            .map(f64::from)
            .collect()
    }
    /// `x[m × in] · Wᵀ (+ b)`.
    fn lin(&self, x: &[f64], name: &str, bias: bool) -> Vec<f64> {
        let t = self.0.get(&format!("{name}.weight")).unwrap();
        let (o, i) = (t.shape()[0], t.shape()[1]);
        let w = self.w(&format!("{name}.weight"));
        let b = if bias {
            self.w(&format!("{name}.bias"))
        } else {
            vec![0.0; o]
        };
        x.chunks(i)
            .flat_map(|r| {
                (0..o)
                    .map(|j| b[j] + (0..i).map(|k| r[k] * w[j * i + k]).sum::<f64>())
                    .collect::<Vec<_>>()
            })
            .collect()
    }
}

fn rms(x: &[f64], d: usize) -> Vec<f64> {
    x.chunks(d)
        .flat_map(|r| {
            let s = 1.0 / (r.iter().map(|v| v * v).sum::<f64>() / d as f64 + 1e-6).sqrt();
            r.iter().map(move |v| v * s).collect::<Vec<_>>()
        })
        .collect()
}

fn gelu_tanh(x: f64) -> f64 {
    0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
}

fn silu(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}

/// Rotate-half RoPE of every `hd`-wide head of `x` (`rows × heads·hd`).
fn rope(x: &mut [f64], hd: usize, pos: &[i64]) {
    let half = hd / 2;
    let row = x.len() / pos.len();
    for (r, &p) in pos.iter().enumerate() {
        for h in 0..row / hd {
            let base = r * row + h * hd;
            for i in 0..half {
                let f = 1.0 / 10000f64.powf(2.0 * i as f64 / hd as f64);
                let (c, s) = ((p as f64 * f).cos(), (p as f64 * f).sin());
                let (a, b) = (x[base + i], x[base + i + half]);
                x[base + i] = a * c - b * s;
                x[base + i + half] = b * c + a * s;
            }
        }
    }
}

/// MQA: `q` (`s × H·hd`) over keys `k`, `v` (`n × hd`).
fn mqa(q: &[f64], k: &[f64], v: &[f64], hd: usize) -> Vec<f64> {
    let n = k.len() / hd;
    let heads = q.len() / hd / (q.len() / hd).max(1);
    let _ = heads;
    let mut out = vec![0.0; q.len()];
    for (qi, qrow) in q.chunks(hd).enumerate() {
        let sc: Vec<f64> = (0..n)
            .map(|j| (0..hd).map(|e| qrow[e] * k[j * hd + e]).sum::<f64>() / (hd as f64).sqrt())
            .collect();
        let m = sc.iter().cloned().fold(f64::MIN, f64::max);
        let ex: Vec<f64> = sc.iter().map(|s| (s - m).exp()).collect();
        let z: f64 = ex.iter().sum();
        for e in 0..hd {
            out[qi * hd + e] = (0..n).map(|j| ex[j] / z * v[j * hd + e]).sum();
        }
    }
    out
}

fn mlp(r: &R, x: &[f64], p: &str) -> Vec<f64> {
    let g = r.lin(x, &format!("{p}.mlp.gate_proj"), false);
    let u = r.lin(x, &format!("{p}.mlp.up_proj"), false);
    let a: Vec<f64> = g.iter().zip(&u).map(|(g, u)| gelu_tanh(*g) * u).collect();
    r.lin(&a, &format!("{p}.mlp.down_proj"), false)
}

/// The prefix (compact: valid rows `x`), returns per-layer (k, v).
fn ref_prefix(
    r: &R,
    mut x: Vec<f64>,
    d: usize,
    hd: usize,
    layers: usize,
) -> Vec<(Vec<f64>, Vec<f64>)> {
    let s = x.len() / d;
    let pos: Vec<i64> = (0..s as i64).collect();
    let mut kv = Vec::new();
    for l in 0..layers {
        let p = format!("{P}.layers.{l}");
        let g = r.w(&format!("{p}.input_layernorm.weight"));
        let n: Vec<f64> = rms(&x, d)
            .iter()
            .enumerate()
            .map(|(i, v)| v * (1.0 + g[i % d]))
            .collect();
        let mut q = r.lin(&n, &format!("{p}.self_attn.q_proj"), false);
        let mut k = r.lin(&n, &format!("{p}.self_attn.k_proj"), false);
        let v = r.lin(&n, &format!("{p}.self_attn.v_proj"), false);
        rope(&mut q, hd, &pos);
        rope(&mut k, hd, &pos);
        let a = mqa(&q, &k, &v, hd);
        let o = r.lin(&a, &format!("{p}.self_attn.o_proj"), false);
        x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
        let g = r.w(&format!("{p}.post_attention_layernorm.weight"));
        let n: Vec<f64> = rms(&x, d)
            .iter()
            .enumerate()
            .map(|(i, v)| v * (1.0 + g[i % d]))
            .collect();
        let m = mlp(r, &n, &p);
        x.iter_mut().zip(&m).for_each(|(a, b)| *a += b);
        kv.push((k, v));
    }
    kv
}

/// adaRMS: `(scale, shift, gate)` of `dense(cond)`.
fn ada(r: &R, cond: &[f64], name: &str, w: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let m = r.lin(cond, &format!("{name}.dense"), true);
    (m[..w].to_vec(), m[w..2 * w].to_vec(), m[2 * w..].to_vec())
}

fn modulate(x: &[f64], w: usize, sc: &[f64], sh: &[f64]) -> Vec<f64> {
    rms(x, w)
        .iter()
        .enumerate()
        .map(|(i, v)| v * (1.0 + sc[i % w]) + sh[i % w])
        .collect()
}

/// The Euler loop from `noise`, returns (x0, velocity0).
fn ref_expert(
    r: &R,
    kv: &[(Vec<f64>, Vec<f64>)],
    n_valid: usize,
    noise: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let (w, hd, h, a) = (
        DEMO_DIMS.expert.width,
        DEMO_DIMS.expert.head_dim,
        DEMO_DIMS.chunk,
        DEMO_DIMS.model_action_dim,
    );
    let pos: Vec<i64> = (0..h as i64).map(|i| n_valid as i64 + i).collect();
    let mut x: Vec<f64> = noise.iter().map(|v| *v as f64).collect();
    let mut v0 = Vec::new();
    for k in 0..10 {
        let t = (1.0 - 0.1 * k as f64) as f32 as f64; // f32(1 + k·dt)
        let half = w / 2;
        let te: Vec<f64> = (0..w)
            .map(|i| {
                let j = i % half;
                let p = 4e-3 * (4.0f64 / 4e-3).powf(j as f64 / (half - 1) as f64);
                let ang = 2.0 * std::f64::consts::PI * t / p;
                if i < half {
                    ang.sin()
                } else {
                    ang.cos()
                }
            })
            .collect();
        let c: Vec<f64> = r
            .lin(&te, "time_mlp_in", true)
            .into_iter()
            .map(silu)
            .collect();
        let cond: Vec<f64> = r
            .lin(&c, "time_mlp_out", true)
            .into_iter()
            .map(silu)
            .collect();
        let mut hs = r.lin(&x, "action_in_proj", true);
        for (l, (pk, pv)) in kv.iter().enumerate() {
            let p = format!("{E}.layers.{l}");
            let (sc, sh, g) = ada(r, &cond, &format!("{p}.input_layernorm"), w);
            let n = modulate(&hs, w, &sc, &sh);
            let mut q = r.lin(&n, &format!("{p}.self_attn.q_proj"), false);
            let mut kk = r.lin(&n, &format!("{p}.self_attn.k_proj"), false);
            let vv = r.lin(&n, &format!("{p}.self_attn.v_proj"), false);
            rope(&mut q, hd, &pos);
            rope(&mut kk, hd, &pos);
            let keys: Vec<f64> = pk.iter().chain(&kk).copied().collect();
            let vals: Vec<f64> = pv.iter().chain(&vv).copied().collect();
            let o = r.lin(
                &mqa(&q, &keys, &vals, hd),
                &format!("{p}.self_attn.o_proj"),
                false,
            );
            hs.iter_mut()
                .zip(&o)
                .enumerate()
                .for_each(|(i, (a, b))| *a += b * g[i % w]);
            let (sc, sh, g) = ada(r, &cond, &format!("{p}.post_attention_layernorm"), w);
            let m = mlp(r, &modulate(&hs, w, &sc, &sh), &p);
            hs.iter_mut()
                .zip(&m)
                .enumerate()
                .for_each(|(i, (a, b))| *a += b * g[i % w]);
        }
        let (sc, sh, _) = ada(r, &cond, &format!("{E}.norm"), w);
        let v = r.lin(&modulate(&hs, w, &sc, &sh), "action_out_proj", true);
        assert_eq!(v.len(), h * a);
        x.iter_mut().zip(&v).for_each(|(xx, vv)| *xx += -0.1 * vv);
        if k == 0 {
            v0 = v;
        }
    }
    (x, v0)
}

fn max_err(got: &[f32], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max)
}

// ---- tests ---------------------------------------------------------------------------------

#[test]
fn euler_times_and_time_embedding() {
    let t = euler_times(10);
    let want: Vec<f32> = (0..10).map(|k| (1.0 + k as f64 * -0.1) as f32).collect();
    assert_eq!(t, want);
    assert_eq!(t[1], 0.9f32);
    let te = time_embedding(0.9, 8, 4e-3, 4.0);
    // sin half first; the first period is 4e-3, the last 4.0.
    let a0 = 2.0 * std::f64::consts::PI * (0.9f32 as f64) / 4e-3;
    let a3 = 2.0 * std::f64::consts::PI * (0.9f32 as f64) / 4.0;
    assert_eq!(te[0], a0.sin() as f32);
    assert_eq!(te[3], a3.sin() as f32);
    assert_eq!(te[4], a0.cos() as f32);
    assert_eq!(te[7], a3.cos() as f32);
}

#[test]
fn prefix_and_euler_loop_match_the_naive_f64_reference() {
    let mut f = fixture(3);
    let p = f.backbone.prepare(&obs()).unwrap();
    let cache = f.backbone.forward(&p, LlmPass::Dense).unwrap();
    let r = R(&f.weights);
    let g = DEMO_DIMS.prefix;
    // Reference prefix input: the Rust projector output (SigLIP and the projector are
    // checked in ecovla-core) + the valid text tokens' embeddings × √width.
    let embed = r.w("paligemma_with_expert.paligemma.lm_head.weight");
    let mut x: Vec<f64> = p
        .projected
        .to_f32_vec()
        .unwrap()
        .iter()
        .map(|v| *v as f64)
        .collect();
    let scale = (g.width as f32).sqrt() as f64;
    for (&id, &v) in p.tokens.ids.iter().zip(&p.tokens.valid) {
        if v {
            x.extend(
                embed[id as usize * g.width..][..g.width]
                    .iter()
                    .map(|e| e * scale),
            );
        }
    }
    assert_eq!(x.len() / g.width, cache.tokens);
    let kv = ref_prefix(&r, x, g.width, g.head_dim, g.depth);
    for l in [0, g.depth - 1] {
        let ek = max_err(&cache.layers[l].0.to_f32_vec().unwrap(), &kv[l].0);
        let ev = max_err(&cache.layers[l].1.to_f32_vec().unwrap(), &kv[l].1);
        assert!(ek < 2e-4 && ev < 2e-4, "layer {l}: K err {ek}, V err {ev}");
    }
    let noise = f.expert.draw_noise();
    let sample = f.expert.sample_with_noise(&cache, noise.clone()).unwrap();
    let (x0, v0) = ref_expert(&r, &kv, cache.n_valid, &noise);
    let e_v = max_err(&sample.velocity0, &v0);
    let e_x = max_err(&sample.normalized, &x0);
    assert!(e_v < 1e-4, "velocity step 0: {e_v}");
    assert!(e_x < 1e-4, "normalized actions: {e_x}");
    // The sample is not trivial: it moved away from the noise.
    assert!(
        max_err(
            &sample.normalized,
            &noise.iter().map(|v| *v as f64).collect::<Vec<_>>()
        ) > 0.1
    );
}

#[test]
fn padded_layout_gives_the_same_cache_and_actions_as_compact() {
    let mut f = fixture(1);
    // Three slots in the config? The demo has two; drop the second camera to mask it.
    let mut o = obs();
    o.images[1] = RgbImage {
        width: 0,
        height: 0,
        data: vec![],
    };
    let pc = f.backbone.prepare(&o).unwrap();
    let compact = f.backbone.forward(&pc, LlmPass::Dense).unwrap();
    f.backbone.layout = PrefixLayout::Padded;
    let pp = f.backbone.prepare(&o).unwrap();
    let padded = f.backbone.forward(&pp, LlmPass::Dense).unwrap();
    let valid = padded.key_valid.clone().unwrap();
    assert_eq!(padded.tokens, 2 * 256 + 200);
    assert_eq!(compact.tokens, padded.n_valid);
    assert_eq!(compact.n_valid, padded.n_valid);
    for l in 0..compact.layers.len() {
        let hd = DEMO_DIMS.prefix.head_dim;
        let pk: Vec<f32> = padded.layers[l]
            .0
            .to_f32_vec()
            .unwrap()
            .chunks(hd)
            .zip(&valid)
            .filter(|(_, v)| **v)
            .flat_map(|(r, _)| r.iter().copied())
            .collect();
        let e = max_err(
            &compact.layers[l].0.to_f32_vec().unwrap(),
            &pk.iter().map(|v| *v as f64).collect::<Vec<_>>(),
        );
        assert!(e < 1e-5, "layer {l} K at valid positions: {e}");
    }
    let noise = f.expert.draw_noise();
    let a = f.expert.sample_with_noise(&compact, noise.clone()).unwrap();
    let b = f.expert.sample_with_noise(&padded, noise).unwrap();
    let e = max_err(
        &a.normalized,
        &b.normalized.iter().map(|v| *v as f64).collect::<Vec<_>>(),
    );
    assert!(e < 1e-5, "actions compact vs padded: {e}");
}

#[test]
fn seeded_noise_is_deterministic_and_explicit_noise_is_used() {
    let mut f = fixture(0);
    let p = f.backbone.prepare(&obs()).unwrap();
    let cache = f.backbone.forward(&p, LlmPass::Dense).unwrap();
    f.expert.reset(7);
    let a = f.expert.predict(&cache).unwrap();
    f.expert.reset(7);
    let b = f.expert.predict(&cache).unwrap();
    assert_eq!(a, b);
    f.expert.reset(8);
    let c = f.expert.predict(&cache).unwrap();
    assert_ne!(a.actions, c.actions);
    assert_eq!((a.horizon, a.dim), (50, 7));
    f.expert.reset(7);
    let noise = f.expert.draw_noise();
    f.expert.reset(99);
    f.expert.set_next_noise(noise).unwrap();
    assert_eq!(f.expert.predict(&cache).unwrap(), a);
    assert!(f.expert.set_next_noise(vec![0.0; 3]).is_err());
}

#[test]
fn sparse_prefix_changes_actions_and_costs_fewer_flops() {
    let mut f = fixture(2);
    let p = f.backbone.prepare(&obs()).unwrap();
    let dense = f.backbone.forward(&p, LlmPass::Dense).unwrap();
    let structures: Vec<GroupStructure> = f
        .backbone
        .prunable_blocks()
        .iter()
        .map(|b| b.structure)
        .collect();
    let mut pattern = PruningPattern::dense(&structures);
    for (b, s) in structures.iter().enumerate() {
        match s {
            GroupStructure::Heads { .. } => pattern.set_kept(b, &[0, 2, 3, 5, 6, 7]),
            GroupStructure::Channels { channels } => {
                let kept: Vec<u32> = (0..*channels as u32).filter(|c| c % 4 != 1).collect();
                pattern.set_kept(b, &kept)
            }
        }
    }
    let mut on_device = DevicePattern::dense(&Device::cpu(Some(2)), &structures);
    on_device.update(&pattern);
    let sparse = f.backbone.forward(&p, LlmPass::Sparse(&on_device)).unwrap();
    let host = |kv: &(Tensor, Tensor)| (kv.0.to_f32_vec().unwrap(), kv.1.to_f32_vec().unwrap());
    // The single K/V head stays whole: layer-0 K/V are those of the dense pass.
    assert_eq!(host(&sparse.layers[0]), host(&dense.layers[0]));
    assert_ne!(host(&sparse.layers[1]), host(&dense.layers[1]));
    let noise = f.expert.draw_noise();
    let a = f.expert.sample_with_noise(&dense, noise.clone()).unwrap();
    let b = f.expert.sample_with_noise(&sparse, noise).unwrap();
    assert_ne!(a.normalized, b.normalized);
    let fd = f.backbone.flops(&p, None);
    let fs = f.backbone.flops(&p, Some(&pattern));
    assert!(
        fs.llm < fd.llm && fs.vision == fd.vision,
        "{fs:?} vs {fd:?}"
    );
}

#[test]
fn summary_and_prompt_ids_snapshot() {
    let mut f = fixture(0);
    let mut summary = f.backbone.summary();
    // The temporary directory's name is not stable.
    summary.description = summary.description.replace(
        &summary.description
            [summary.description.find('(').unwrap()..=summary.description.find(')').unwrap()],
        "(<dir>)",
    );
    insta::assert_yaml_snapshot!("demo_model_summary", summary);
    let o = obs();
    let s = f.backbone.normalize_state(&o.state);
    let with = f.backbone.prompt().tokens(&o.prompt, &s).unwrap();
    assert_eq!(with.ids.len(), 200);
    let n = with.n_valid();
    assert_eq!(with.ids[0], 2, "BOS");
    assert!(
        with.text.starts_with("Task: pick up the black bowl") && with.text.ends_with(";\nAction: ")
    );
    insta::assert_yaml_snapshot!("demo_prompt_ids_with_state", (&with.text, &with.ids[..n]));
    let dir = tempfile::tempdir().unwrap();
    write_demo(dir.path(), 0, &DEMO_DIMS).unwrap();
    let tok = tokenizers::Tokenizer::from_file(dir.path().join("tokenizer.json")).unwrap();
    let plain =
        ecovla_pi05::prompt::PromptBuilder::new(tok, dir.path().join("tokenizer.json"), 200, false);
    let without = plain.tokens(&o.prompt, &s).unwrap();
    let m = without.n_valid();
    insta::assert_yaml_snapshot!(
        "demo_prompt_ids_without_state",
        (&without.text, &without.ids[..m])
    );
    let _ = f.backbone.prepare(&o).unwrap();
}

#[test]
fn missing_pieces_are_named() {
    let dir = tempfile::tempdir().unwrap();
    write_demo(dir.path(), 0, &DEMO_DIMS).unwrap();
    std::fs::remove_file(dir.path().join("norm_stats.json")).unwrap();
    let e = Pi05Checkpoint::open(dir.path(), None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("normalization statistics"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    write_demo(dir.path(), 0, &DEMO_DIMS).unwrap();
    std::fs::remove_file(dir.path().join("tokenizer.json")).unwrap();
    let e = Pi05Checkpoint::open(dir.path(), None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("tokenizer.json"), "{e}");
}
