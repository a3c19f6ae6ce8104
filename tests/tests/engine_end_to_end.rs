//! The engine end to end on a small VLA assembled from the core building blocks: patch
//! embedding over the synthetic cameras, two bidirectional Llama layers, and a seeded
//! iterative action expert. Exercises the trigger on known phases, sync ≡ interleaved,
//! determinism by seed, the `none`/`wanda` baselines, calibration and the pruning dump.

use std::collections::HashMap;
use std::path::Path;

use ecovla_checkpoint::Checkpoint;
use ecovla_core::config::{Config, OrchestrationMode, PruningMethod};
use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::engine::{write_calibration, EcoPolicy, EngineSettings};
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::{
    enumerate_blocks, prepare, ActionChunk, ActionExpert, Backbone, BackboneFlops, LlmPass,
    ModelError, ModelSummary, Policy, PrunableBlock,
};
use ecovla_core::observation::Observation;
use ecovla_core::report::{PassMode, RunSummary, StepReport};
use ecovla_episode::{Phase, PhaseKind, SyntheticConfig, SyntheticEpisode};
use ecovla_kernels::ops::{self, Mask, PatchGrid, Rope};
use ecovla_kernels::{Device, Packing, Role, Tensor, View};
use ecovla_nn::{
    param, AttentionContext, DecoderLayer, DecoderLayerConfig, LayerWorkspace, Linear,
};

const IMG: usize = 32; // cameras are box-downsampled to IMG × IMG
const PATCH: usize = 8;
const HIDDEN: usize = 32;
const HEADS: usize = 4;
const INTER: usize = 64;
const LAYERS: usize = 2;
const STATE: usize = 8;
const HORIZON: usize = 4;
const ACT: usize = 3;

fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// Writes the tiny model's weights (HF-style names) as one safetensors file.
fn write_model(dir: &Path) -> Checkpoint {
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = vec![
        (
            "vision.patch_embed.weight".into(),
            vec![HIDDEN, 3, PATCH, PATCH],
            values(HIDDEN * 3 * PATCH * PATCH, 1, 0.05),
        ),
        (
            "vision.patch_embed.bias".into(),
            vec![HIDDEN],
            values(HIDDEN, 2, 0.1),
        ),
        (
            "state_proj.weight".into(),
            vec![HIDDEN, STATE],
            values(HIDDEN * STATE, 3, 0.3),
        ),
        (
            "head.weight".into(),
            vec![HORIZON * ACT, HIDDEN],
            values(HORIZON * ACT * HIDDEN, 4, 0.3),
        ),
    ];
    for l in 0..LAYERS {
        let p = format!("llm.layers.{l}");
        let seed = 100 * (l as u64 + 1);
        let shapes: [(&str, Vec<usize>); 9] = [
            ("input_layernorm.weight", vec![HIDDEN]),
            ("post_attention_layernorm.weight", vec![HIDDEN]),
            ("self_attn.q_proj.weight", vec![HIDDEN, HIDDEN]),
            ("self_attn.k_proj.weight", vec![HIDDEN, HIDDEN]),
            ("self_attn.v_proj.weight", vec![HIDDEN, HIDDEN]),
            ("self_attn.o_proj.weight", vec![HIDDEN, HIDDEN]),
            ("mlp.gate_proj.weight", vec![INTER, HIDDEN]),
            ("mlp.up_proj.weight", vec![INTER, HIDDEN]),
            ("mlp.down_proj.weight", vec![HIDDEN, INTER]),
        ];
        for (i, (name, shape)) in shapes.into_iter().enumerate() {
            let n = shape.iter().product();
            let v = if name.contains("norm") {
                values(n, seed + i as u64, 0.2)
                    .iter()
                    .map(|x| 1.0 + x)
                    .collect()
            } else {
                values(n, seed + i as u64, 0.35)
            };
            tensors.push((format!("{p}.{name}"), shape, v));
        }
    }
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(n, s, v)| (n, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views: Vec<_> = bytes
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

struct TinyBackbone {
    device: Device,
    patch: Linear,
    state_proj: Linear,
    layers: Vec<DecoderLayer>,
    blocks: Vec<BlockDescriptor>,
    ws: LayerWorkspace,
    cameras: usize,
}

struct Prepared {
    features: Tensor,
    state: Vec<f32>,
}

/// The final hidden state, mean over tokens.
struct Hidden(Vec<f32>);

impl TinyBackbone {
    fn new(ckpt: &'static Checkpoint, device: &Device, cameras: usize) -> Self {
        let cfg = DecoderLayerConfig::llama(HIDDEN, HEADS, HEADS, INTER, 1e-5);
        let mut layers: Vec<DecoderLayer> = (0..LAYERS)
            .map(|l| DecoderLayer::load(ckpt, &format!("llm.layers.{l}"), l, cfg).unwrap())
            .collect();
        let blocks = enumerate_blocks(&mut layers).unwrap();
        let patch_w = ckpt
            .get("vision.patch_embed.weight")
            .unwrap()
            .reshape(vec![HIDDEN, 3 * PATCH * PATCH])
            .unwrap();
        let mut patch = Linear::from_weights(
            param::from_tensor("vision.patch_embed.weight", patch_w, Role::Linear).unwrap(),
            Some(param::load(ckpt, "vision.patch_embed.bias", &[HIDDEN], Role::Values).unwrap()),
        );
        let mut state_proj = Linear::load(ckpt, "state_proj", HIDDEN, STATE, false).unwrap();
        prepare(&mut layers, device, Packing::InPlace).unwrap();
        prepare(&mut patch, device, Packing::InPlace).unwrap();
        prepare(&mut state_proj, device, Packing::InPlace).unwrap();
        Self {
            device: device.clone(),
            patch,
            state_proj,
            layers,
            blocks,
            ws: LayerWorkspace::default(),
            cameras,
        }
    }

    fn tokens_per_camera() -> usize {
        (IMG / PATCH) * (IMG / PATCH)
    }

    fn shape() -> LayerShape {
        LayerShape {
            hidden: HIDDEN,
            heads: HEADS,
            kv_heads: HEADS,
            head_dim: HIDDEN / HEADS,
            intermediate: INTER,
            mlp: MlpKind::Gated,
            rope: true,
        }
    }
}

impl Backbone for TinyBackbone {
    type Prepared = Prepared;
    type Output = Hidden;

    fn prepare(&mut self, obs: &Observation) -> Result<Prepared, ModelError> {
        let tpc = Self::tokens_per_camera();
        let dev = &self.device;
        let mut features = Tensor::zeros(dev, &[self.cameras * tpc, HIDDEN])?;
        let grid = PatchGrid {
            channels: 3,
            height: IMG,
            width: IMG,
            patch: PATCH,
        };
        for (c, img) in obs.images.iter().enumerate().take(self.cameras) {
            // Box-downsample to IMG × IMG, CHW in [0, 1].
            let (fx, fy) = (img.width / IMG, img.height / IMG);
            let mut chw = vec![0.0f32; 3 * IMG * IMG];
            for y in 0..IMG {
                for x in 0..IMG {
                    for ch in 0..3 {
                        let mut acc = 0.0;
                        for dy in 0..fy {
                            for dx in 0..fx {
                                acc += img.pixel(x * fx + dx, y * fy + dy)[ch] as f32;
                            }
                        }
                        chw[ch * IMG * IMG + y * IMG + x] = acc / (fx * fy) as f32 / 255.0;
                    }
                }
            }
            let (w, b) = self.patch.weights();
            ops::patch_embed(
                dev,
                View::host(&chw, IMG)?,
                &grid,
                w,
                b,
                features.rows_mut(c * tpc..(c + 1) * tpc)?,
            )
            .map_err(ModelError::kernel("vision.patch_embed"))?;
        }
        Ok(Prepared {
            features,
            state: obs.state.clone(),
        })
    }

    fn vision_features<'a>(&self, p: &'a Prepared) -> View<'a> {
        p.features.view()
    }

    fn prunable_blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn forward(&mut self, p: &Prepared, mut pass: LlmPass<'_>) -> Result<Hidden, ModelError> {
        let tokens = p.features.view().row_count();
        let s = tokens + 1;
        let dev = &self.device;
        let mut x = Tensor::zeros(dev, &[s, HIDDEN])?;
        ops::copy(dev, p.features.view(), x.rows_mut(0..tokens)?)
            .map_err(ModelError::kernel("input"))?;
        self.state_proj
            .forward(
                dev,
                View::host(&p.state, STATE)?,
                None,
                x.rows_mut(tokens..s)?,
            )
            .map_err(ModelError::kernel("state_proj"))?;
        let positions: Vec<i64> = (0..s as i64).collect();
        let rope = Rope::new(dev, &positions, HIDDEN / HEADS, 10000.0)
            .map_err(ModelError::kernel("rope"))?;
        let ctx = AttentionContext::new(Some(&rope), Mask::Full);
        for layer in &self.layers {
            layer.forward(dev, &mut x, &ctx, &mut pass, &mut self.ws)?;
        }
        let mut mean = vec![0.0; HIDDEN];
        for row in x.to_f32_vec()?.chunks_exact(HIDDEN) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += v / s as f32;
            }
        }
        Ok(Hidden(mean))
    }

    fn flops(&self, p: &Prepared, pattern: Option<&PruningPattern>) -> BackboneFlops {
        let tokens = p.features.view().row_count();
        let s = tokens + 1;
        let shape = Self::shape();
        let kept = |b: &dyn PrunableBlock, all: usize| {
            pattern
                .zip(b.id())
                .and_then(|(p, id)| p.kept(id.index()))
                .map_or(all, |k| k.len())
        };
        let llm = self
            .layers
            .iter()
            .map(|l| layer_flops(&shape, s, s, kept(&l.attn, HEADS), kept(&l.mlp, INTER)))
            .sum();
        BackboneFlops {
            vision: linear_flops(tokens, 3 * PATCH * PATCH, HIDDEN),
            llm,
        }
    }

    fn summary(&self) -> ModelSummary {
        ModelSummary {
            adapter: "tiny-test".into(),
            description: "patch embed + 2 Llama layers + iterative head".into(),
            dims: vec![("hidden".into(), HIDDEN), ("layers".into(), LAYERS)],
            prunable_blocks: self.blocks.len(),
            prunable_groups: self.blocks.iter().map(|b| b.structure.groups()).sum(),
        }
    }
}

/// Three seeded refinement iterations towards a linear readout: x ← x − ½(x − W·h).
struct IterativeHead {
    head: Linear,
    device: Device,
    rng: u64,
}

impl ActionExpert for IterativeHead {
    type Input = Hidden;

    fn predict(&mut self, h: &Hidden) -> Result<ActionChunk, ModelError> {
        let n = HORIZON * ACT;
        let mut target = Tensor::zeros(&self.device, &[1, n])?;
        self.head
            .forward(
                &self.device,
                View::host(&h.0, HIDDEN)?,
                None,
                target.view_mut(),
            )
            .map_err(ModelError::kernel("head"))?;
        let target = target.to_f32_vec()?;
        self.rng = self.rng.wrapping_mul(6364136223846793005).wrapping_add(1);
        let mut x = values(n, self.rng, 1.0);
        for _ in 0..3 {
            for (xi, t) in x.iter_mut().zip(&target) {
                *xi -= 0.5 * (*xi - t);
            }
        }
        Ok(ActionChunk {
            horizon: HORIZON,
            dim: ACT,
            actions: x.iter().map(|v| v * 2.0).collect(),
            normalized: x,
        })
    }

    fn flops(&self, _: &Hidden) -> u64 {
        linear_flops(1, HIDDEN, HORIZON * ACT)
    }

    fn reset(&mut self, seed: u64) {
        self.rng = seed;
    }
}

fn checkpoint() -> &'static Checkpoint {
    use std::sync::OnceLock;
    static CKPT: OnceLock<(tempfile::TempDir, Checkpoint)> = OnceLock::new();
    &CKPT
        .get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let ckpt = write_model(dir.path());
            (dir, ckpt)
        })
        .1
}

fn config(method: &str, mode: &str, extra: &str) -> Config {
    let text = format!(
        "[model]\nadapter = \"tiny-test\"\nseed = 3\n[pruning]\nmethod = \"{method}\"\nratio = 0.25\n{extra}\n[pruning.eap]\nsensitivity = 10\nwindow = 16\n[orchestration]\nmode = \"{mode}\"\n"
    );
    Config::parse(&text, Path::new("test.toml")).unwrap()
}

fn policy(cfg: &Config) -> EcoPolicy<TinyBackbone, IterativeHead> {
    let device = Device::cpu(Some(2));
    let ckpt = checkpoint();
    let backbone = TinyBackbone::new(ckpt, &device, 2);
    let settings = EngineSettings::from_config(cfg, backbone.prunable_blocks()).unwrap();
    let mut head = Linear::load(ckpt, "head", HORIZON * ACT, HIDDEN, false).unwrap();
    prepare(&mut head, &device, Packing::InPlace).unwrap();
    let expert = IterativeHead {
        head,
        device: device.clone(),
        rng: 0,
    };
    EcoPolicy::new(backbone, expert, device, settings).unwrap()
}

fn episode(phases: Vec<Phase>) -> SyntheticEpisode {
    let mut c = SyntheticConfig::standard(11);
    c.width = 64;
    c.height = 64;
    c.phases = phases;
    SyntheticEpisode::new(c)
}

fn run(p: &mut impl Policy, e: &SyntheticEpisode) -> Vec<(ActionChunk, StepReport)> {
    (0..e.len())
        .map(|t| {
            let out = p.step(&e.frame(t)).unwrap();
            (out.actions, out.report)
        })
        .collect()
}

/// The report without wall times.
fn untimed(r: &StepReport) -> StepReport {
    let mut r = r.clone();
    r.latency_ms = Default::default();
    r
}

#[test]
fn sync_and_interleaved_give_identical_actions_patterns_and_reports() {
    let e = SyntheticEpisode::new({
        let mut c = SyntheticConfig::standard(5);
        c.width = 64;
        c.height = 64;
        c
    });
    let mut a = policy(&config("eap", "sync", ""));
    let mut b = policy(&config("eap", "interleaved", ""));
    a.set_recording(true);
    b.set_recording(true);
    let ra = run(&mut a, &e);
    let rb = run(&mut b, &e);
    for (t, (x, y)) in ra.iter().zip(&rb).enumerate() {
        assert_eq!(x.0, y.0, "actions differ at step {t}");
        assert_eq!(untimed(&x.1), untimed(&y.1), "reports differ at step {t}");
    }
    assert_eq!(a.records(), b.records());
    assert_eq!(a.pattern(), b.pattern());
    let triggers = ra.iter().filter(|r| r.1.triggered).count();
    assert!(
        triggers >= 2,
        "the episode re-prunes at least once after step 0"
    );
}

#[test]
fn trigger_fires_at_the_cut_and_near_sensitivity_during_stills() {
    use PhaseKind::*;
    let e = episode(vec![
        Phase {
            kind: Still,
            steps: 120,
        },
        Phase {
            kind: Cut,
            steps: 40,
        },
    ]);
    let mut p = policy(&config("eap", "interleaved", ""));
    let r = run(&mut p, &e);
    let cut = e.cut_frames()[0];
    assert!(r[0].1.triggered && r[0].1.mode == PassMode::Dense);
    assert!(
        r[cut].1.triggered,
        "the cut frame triggers: s = {:?}, q = {:?}",
        r[cut].1.similarity, r[cut].1.threshold
    );
    let cut_s = r[cut].1.similarity.unwrap();
    let still_min = r[2..cut]
        .iter()
        .map(|x| x.1.similarity.unwrap())
        .fold(f64::MAX, f64::min);
    assert!(
        cut_s < still_min,
        "the cut is less similar ({cut_s}) than any still frame ({still_min})"
    );
    // Still frames (after the window has filled): sensitivity 10% → rate near 0.1.
    let still = &r[17..cut];
    let rate = still.iter().filter(|x| x.1.triggered).count() as f64 / still.len() as f64;
    assert!(
        (0.02..=0.25).contains(&rate),
        "still-phase trigger rate {rate}"
    );
    // Sparse steps use the pattern and cost fewer FLOPs.
    let sparse: Vec<_> = r.iter().filter(|x| x.1.mode == PassMode::Sparse).collect();
    assert!(!sparse.is_empty());
    for s in &sparse {
        assert!(s.1.flops < s.1.flops_detail.dense_total);
        assert!(s.1.kept_fraction < 1.0);
        assert!(s.1.pattern_generation >= 1);
    }
    let summary = RunSummary::from_steps(&r.iter().map(|x| x.1.clone()).collect::<Vec<_>>());
    assert_eq!(summary.steps, 160);
    assert!(summary.flops.sparse_median.unwrap() < summary.flops.dense);
}

#[test]
fn runs_are_deterministic_by_seed() {
    let e = episode(vec![Phase {
        kind: PhaseKind::SlowDrift,
        steps: 12,
    }]);
    let a = run(&mut policy(&config("eap", "interleaved", "")), &e);
    let b = run(&mut policy(&config("eap", "interleaved", "")), &e);
    assert_eq!(
        a.iter().map(|x| &x.0).collect::<Vec<_>>(),
        b.iter().map(|x| &x.0).collect::<Vec<_>>()
    );
    let mut other = config("eap", "interleaved", "");
    other.model.seed = 4;
    let c = run(&mut policy(&other), &e);
    assert_ne!(a[0].0, c[0].0, "the expert's sampler follows the seed");
    // reset() replays the episode identically.
    let mut p = policy(&config("eap", "interleaved", ""));
    let first = run(&mut p, &e);
    p.reset();
    let second = run(&mut p, &e);
    assert_eq!(
        first.iter().map(|x| untimed(&x.1)).collect::<Vec<_>>(),
        second.iter().map(|x| untimed(&x.1)).collect::<Vec<_>>()
    );
}

#[test]
fn none_is_dense_every_step_and_wanda_fixes_one_pattern() {
    let e = episode(vec![Phase {
        kind: PhaseKind::FastMotion,
        steps: 8,
    }]);
    let r = run(&mut policy(&config("none", "interleaved", "")), &e);
    assert!(r
        .iter()
        .all(|x| x.1.mode == PassMode::Dense && x.1.kept_fraction == 1.0));
    assert!(r.iter().all(|x| x.1.flops == x.1.flops_detail.dense_total));

    let mut w = policy(&config("wanda", "interleaved", ""));
    let r = run(&mut w, &e);
    assert!(
        r[0].1.triggered && r[0].1.mode == PassMode::Dense,
        "step 0 calibrates"
    );
    assert!(r[1..]
        .iter()
        .all(|x| x.1.mode == PassMode::Sparse && !x.1.triggered));
    let gens: Vec<u64> = r[1..].iter().map(|x| x.1.pattern_generation).collect();
    assert!(gens.iter().all(|&g| g == gens[0]), "one fixed pattern");
    // 4 heads − ⌊1⌋ = 3, 64 channels − 16 = 48.
    assert_eq!(w.pattern().kept(0).unwrap().len(), 3);
    assert_eq!(w.pattern().kept(1).unwrap().len(), 48);
}

#[test]
fn the_dump_lets_anyone_recompute_every_pattern() {
    let e = episode(vec![
        Phase {
            kind: PhaseKind::Still,
            steps: 6,
        },
        Phase {
            kind: PhaseKind::Cut,
            steps: 6,
        },
        Phase {
            kind: PhaseKind::Cut,
            steps: 6,
        },
    ]);
    let mut p = policy(&config("eap", "interleaved", ""));
    p.set_recording(true);
    let r = run(&mut p, &e);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dump.safetensors");
    p.write_pruning_dump(&path).unwrap();
    let dump = Checkpoint::open(&path).unwrap();
    let trigger_steps: Vec<u64> = r
        .iter()
        .filter(|x| x.1.triggered)
        .map(|x| x.1.step)
        .collect();
    assert_eq!(trigger_steps.len(), p.records().len());
    for block in p.blocks() {
        let key = block.key();
        let n = dump
            .get(&format!("{key}.weight_norm"))
            .unwrap()
            .to_f32_vec()
            .unwrap();
        for &t in &trigger_steps {
            let g = |q: &str| dump.get(&format!("step{t}.{key}.{q}")).unwrap();
            let (e, prev, fused, score) = (
                g("energy").to_f32_vec().unwrap(),
                g("history_prev").to_f32_vec().unwrap(),
                g("fused").to_f32_vec().unwrap(),
                g("score").to_f32_vec().unwrap(),
            );
            let kept = g("kept").to_i64_vec().unwrap();
            // fused = α·prev + (1−α)·ε with α = 0.7.
            for k in 0..e.len() {
                assert!(
                    (fused[k] - (0.7 * prev[k] + 0.3 * e[k])).abs()
                        <= 1e-5 * (1.0 + fused[k].abs())
                );
            }
            // score from fused and n; kept = the top groups of score.
            let ch: Vec<f32> = fused.iter().zip(&n).map(|(f, n)| f * n).collect();
            let groups = block.structure.groups();
            let want_score: Vec<f32> = ch
                .chunks(ch.len() / groups)
                .map(|h| {
                    if h.len() == 1 {
                        h[0]
                    } else {
                        h.iter().map(|x| x * x).sum::<f32>().sqrt()
                    }
                })
                .collect();
            for (a, b) in score.iter().zip(&want_score) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()));
            }
            let mut order: Vec<usize> = (0..groups).collect();
            order.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
            let mut top: Vec<i64> = order[..kept.len()].iter().map(|&i| i as i64).collect();
            top.sort();
            assert_eq!(kept, top, "step {t} {key}");
        }
    }
}

#[test]
fn calibration_roundtrip_initializes_the_history() {
    let e = episode(vec![Phase {
        kind: PhaseKind::SlowDrift,
        steps: 5,
    }]);
    let mut p = policy(&config("none", "sync", ""));
    let frames: Vec<Observation> = (0..e.len()).map(|t| e.frame(t)).collect();
    let (energies, n) = p.calibrate(&mut frames.into_iter()).unwrap();
    assert_eq!(n, 5);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("calib.safetensors");
    write_calibration(&path, p.blocks(), &energies, n).unwrap();

    let text = format!(
        "[model]\nadapter = \"tiny-test\"\n[pruning]\nmethod = \"eap\"\n[pruning.eap]\ncalibration = \"{}\"\n",
        path.display()
    );
    let cfg = Config::parse(&text, Path::new("c.toml")).unwrap();
    let mut q = policy(&cfg);
    q.set_recording(true);
    q.step(&e.frame(0)).unwrap();
    let rec = &q.records()[0].1;
    for (b, block) in rec.blocks.iter().enumerate() {
        assert_eq!(
            block.history_prev,
            energies.block(b),
            "E^(0) is the calibration mean"
        );
    }
    // A calibration for another model is refused, naming the tensor.
    let bad = dir.path().join("bad.safetensors");
    let mut blocks = p.blocks().to_vec();
    blocks.truncate(1);
    let structures: Vec<_> = blocks.iter().map(|b| b.structure).collect();
    write_calibration(
        &bad,
        &blocks,
        &ecovla_core::eap::EnergySet::new(&structures),
        1,
    )
    .unwrap();
    let text = text.replace(&path.display().to_string(), &bad.display().to_string());
    let cfg = Config::parse(&text, Path::new("c.toml")).unwrap();
    let blocks = policy(&config("none", "sync", "")).blocks().to_vec();
    let err = EngineSettings::from_config(&cfg, &blocks)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("layer0.mlp.energy") && err.contains("layer1.attn.energy"),
        "{err}"
    );
    let _ = (OrchestrationMode::Sync, PruningMethod::Eap);
}
