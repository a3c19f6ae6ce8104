//! The π0.5 model (`vla-architectures.md` §2.2–§2.5, §4.3, §7.12–§7.19):
//!
//! - [`Pi05Backbone`]: per camera slot `resize_with_pad` → SigLIP → `multi_modal_projector`
//!   (raw output, no scaling), the prompt tokens, and the Gemma prefix pass (embeddings
//!   × √width, bidirectional over valid tokens, positions `cumsum(valid) − 1`). Its output is
//!   the per-layer post-RoPE K/V cache ([`PrefixCache`]).
//! - [`Pi05Expert`]: flow matching, 10 Euler steps t = f32(1 + k·dt), dt = −0.1 (LeRobot's
//!   sequence, §7.19: 1.0, 0.9, …, 0.1 as f32), `x ← x + dt·v`; each step runs the Gemma
//!   expert with adaRMSNorm over `action_in_proj(x_t)`, attending to `[prefix K/V ; own k/v]`
//!   with positions `n_valid_prefix + 0..H`. The modulations (scale, shift, gate per norm) are
//!   precomputed per step at load: the time embedding (sin half first, periods
//!   `4e-3·(4/4e-3)^linspace(0,1,D/2)`, in f64 from the f32 t, §7.17) → `time_mlp_in` → SiLU →
//!   `time_mlp_out` → SiLU → each norm's `dense`.
//!
//! Layout ([`PrefixLayout`]): `Compact` (the default) runs only the valid prefix tokens — no
//! masked cameras, no text padding — which gives the same K/V at valid positions and the same
//! actions as `Padded`, the reference's fixed layout (every camera slot, masked ones as all −1
//! images, text padded to `tokenizer_max_length`, padding excluded by a key mask).

use std::sync::Arc;

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::flops::{
    attention_flops, layer_flops, linear_flops, mlp_flops, LayerShape, MlpKind,
};
use ecovla_core::model::{
    ActionChunk, ActionExpert, Backbone, BackboneFlops, BlockPass, FeatureView, LlmPass,
    ModelError, ModelSummary, PrunableBlock,
};
use ecovla_core::observation::Observation;
use ecovla_kernels::cpu::activation::{activate, Activation};
use ecovla_kernels::cpu::attention::{Mask, PackedKv};
use ecovla_kernels::cpu::norm::{ada_rms_norm, gated_residual_add};
use ecovla_kernels::cpu::rope::RopeTable;
use ecovla_kernels::cpu::{Cpu, GateActivation};
use ecovla_kernels::tensor::Tensor;
use ecovla_nn::preprocess::resize_with_pad_signed;
use ecovla_nn::vision::siglip::SiglipWorkspace;
use ecovla_nn::{
    AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace, DecoderLayer,
    DecoderLayerConfig, GatedMlpBlock, LayerWorkspace, Linear, SiglipVision,
};

use crate::checkpoint::{Pi05Checkpoint, EXPERT, PALIGEMMA};
use crate::config::{GemmaSize, Pi05Config};
use crate::error::Pi05Error;
use crate::norm::{NormStats, Quantiles};
use crate::prompt::{PromptBuilder, PromptTokens};

const RMS_EPS: f32 = 1e-6;
const ROPE_THETA: f32 = 10_000.0;

/// Which prefix positions are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PrefixLayout {
    /// Valid tokens only.
    #[default]
    Compact,
    /// The reference's fixed layout with masks.
    Padded,
}

/// A prepared observation.
pub struct Pi05Prepared {
    pub tokens: PromptTokens,
    pub normalized_state: Vec<f32>,
    /// Per camera slot: present?
    pub camera_valid: Vec<bool>,
    /// Slots run through SigLIP (Compact: the valid ones; Padded: all), in slot order.
    pub computed_slots: Vec<usize>,
    /// `[3 × S × S]` per computed slot.
    pub pixels: Vec<f32>,
    /// SigLIP features of the computed slots, `tokens × vision_hidden`.
    pub features: Vec<f32>,
    /// Projector output of the computed slots, `tokens × width`.
    pub projected: Vec<f32>,
    /// SigLIP features of the valid cameras only (what the trigger compares).
    pub valid_features: Vec<f32>,
}

/// The backbone's output: post-RoPE K and V of every prefix layer.
#[derive(Debug, Clone, PartialEq)]
pub struct PrefixCache {
    /// Per layer `(k, v)`, each `tokens × head_dim` (one K/V head).
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
    pub tokens: usize,
    /// Valid prefix positions (the suffix positions start here).
    pub n_valid: usize,
    /// Per-key validity (Padded layout only).
    pub key_valid: Option<Vec<bool>>,
}

/// Vision, projector, prompt and the Gemma prefix.
pub struct Pi05Backbone {
    cpu: Arc<Cpu>,
    cfg: Pi05Config,
    vision: SiglipVision,
    projector: Linear,
    embed: Tensor,
    layers: Vec<DecoderLayer>,
    blocks: Vec<BlockDescriptor>,
    prompt: PromptBuilder,
    state_stats: Option<Quantiles>,
    pub layout: PrefixLayout,
    description: String,
    ws: LayerWorkspace,
    /// One SigLIP workspace per image run in parallel.
    vws: Vec<SiglipWorkspace>,
    /// A one-thread context on the same ISA, for the per-image vision passes.
    solo: Cpu,
    _keep: Option<tempfile::TempDir>,
}

fn gemma_layer_cfg(g: &GemmaSize) -> DecoderLayerConfig {
    DecoderLayerConfig::gemma(g.width, g.heads, 1, g.head_dim, g.mlp, RMS_EPS)
}

fn gemma_shape(g: &GemmaSize) -> LayerShape {
    LayerShape {
        hidden: g.width,
        heads: g.heads,
        kv_heads: 1,
        head_dim: g.head_dim,
        intermediate: g.mlp,
        mlp: MlpKind::Gated,
        rope: true,
    }
}

/// The token embedding: `embed_tokens` when present, else the tied `lm_head` (§7.20).
fn embedding(ckpt: &Checkpoint, cfg: &Pi05Config) -> Result<Tensor, Pi05Error> {
    let embed = format!("{PALIGEMMA}.model.language_model.embed_tokens.weight");
    let head = format!("{PALIGEMMA}.lm_head.weight");
    let name = if ckpt.contains(&embed) {
        embed
    } else if ckpt.contains(&head) {
        head
    } else {
        return Err(Pi05Error::Checkpoint(CheckpointError::MissingTensors {
            file: ckpt.path().to_path_buf(),
            names: vec![format!("{embed} (or the tied {head})")],
        }));
    };
    ckpt.weight(&name, &[cfg.vocab, cfg.prefix.width])?;
    Ok(ckpt.get(&name)?.clone())
}

/// Builds the backbone and the expert of a checkpoint.
pub fn build_model(
    cpu: Arc<Cpu>,
    ckpt: Pi05Checkpoint,
) -> Result<(Pi05Backbone, Pi05Expert), Pi05Error> {
    let cfg = ckpt.config.clone();
    let m = &ckpt.model;
    let vision = SiglipVision::load(
        m,
        &format!("{PALIGEMMA}.model.vision_tower.vision_model"),
        cfg.siglip(),
    )?;
    let projector = Linear::load(
        m,
        &format!("{PALIGEMMA}.model.multi_modal_projector.linear"),
        cfg.prefix.width,
        cfg.vision.hidden,
        true,
    )?;
    let embed = embedding(m, &cfg)?;
    let lcfg = gemma_layer_cfg(&cfg.prefix);
    let layers = (0..cfg.prefix.depth)
        .map(|l| {
            DecoderLayer::load(
                m,
                &format!("{PALIGEMMA}.model.language_model.layers.{l}"),
                l,
                lcfg,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let blocks = layers
        .iter()
        .flat_map(|l| [l.attn.descriptor().clone(), l.mlp.descriptor().clone()])
        .collect();
    let expert = Pi05Expert::load(cpu.clone(), m, &cfg, &ckpt.norm)?;
    let prompt = PromptBuilder::new(
        ckpt.tokenizer,
        ckpt.tokenizer_file.clone(),
        cfg.max_token_len,
        cfg.discrete_state_input,
    );
    let description = format!(
        "π0.5 ({}): SigLIP {}×{}, Gemma prefix {}×{}, expert {}×{}, {} cameras, chunk {}×{}, {} Euler steps",
        ckpt.dir.display(),
        cfg.vision.layers,
        cfg.vision.hidden,
        cfg.prefix.depth,
        cfg.prefix.width,
        cfg.expert.depth,
        cfg.expert.width,
        cfg.cameras.len(),
        cfg.chunk_size,
        expert.robot_dim,
        cfg.num_steps
    );
    let solo = Cpu::with_isa(cpu.isa(), Some(1))
        .map_err(ModelError::kernel("the one-thread vision context"))?;
    let backbone = Pi05Backbone {
        cpu,
        vision,
        projector,
        embed,
        layers,
        blocks,
        prompt,
        state_stats: ckpt.norm.state.clone(),
        layout: PrefixLayout::Compact,
        description,
        ws: LayerWorkspace::default(),
        vws: Vec::new(),
        solo,
        _keep: ckpt._keep,
        cfg,
    };
    Ok((backbone, expert))
}

/// Position ids `cumsum(valid) − 1` (pad tokens repeat the last valid position).
pub fn positions_from_mask(valid: &[bool]) -> Vec<i64> {
    let mut c = 0i64;
    valid
        .iter()
        .map(|&v| {
            c += i64::from(v);
            c - 1
        })
        .collect()
}

impl Pi05Backbone {
    pub fn config(&self) -> &Pi05Config {
        &self.cfg
    }

    pub fn prompt(&self) -> &PromptBuilder {
        &self.prompt
    }

    pub(crate) fn set_description(&mut self, d: String) {
        self.description = d;
    }

    fn patches(&self) -> usize {
        self.cfg.siglip().num_patches()
    }

    /// The state normalized with the state quantiles (unchanged without them).
    pub fn normalize_state(&self, state: &[f32]) -> Vec<f32> {
        let mut s = state.to_vec();
        if let Some(q) = &self.state_stats {
            q.normalize(&mut s);
        }
        s
    }

    /// The prefix rows (`tokens × width`), their validity, from a prepared observation.
    fn assemble(&self, p: &Pi05Prepared) -> Result<(Vec<f32>, Vec<bool>), ModelError> {
        let w = self.cfg.prefix.width;
        let n = self.patches();
        let mut x = p.projected.clone();
        let mut valid: Vec<bool> = p
            .computed_slots
            .iter()
            .flat_map(|&s| std::iter::repeat_n(p.camera_valid[s], n))
            .collect();
        let scale = (w as f32).sqrt();
        let view = self.embed.weight_view().expect("float checked at load");
        let mut row = vec![0.0f32; w];
        for (&id, &v) in p.tokens.ids.iter().zip(&p.tokens.valid) {
            if !v && self.layout == PrefixLayout::Compact {
                continue;
            }
            if id < 0 || id as usize >= self.cfg.vocab {
                return Err(ModelError::Input {
                    what: "token id".into(),
                    expected: format!("0 ≤ id < {}", self.cfg.vocab),
                    found: id.to_string(),
                });
            }
            view.read_into(id as usize * w, &mut row);
            x.extend(row.iter().map(|v| v * scale));
            valid.push(v);
        }
        Ok((x, valid))
    }

    /// Prompt tokens, SigLIP features and their projection for one observation.
    fn encode(&mut self, obs: &Observation) -> Result<Pi05Prepared, ModelError> {
        let slots = self.cfg.cameras.len();
        if obs.images.len() > slots {
            return Err(ModelError::Input {
                what: "observation images".into(),
                expected: format!(
                    "at most {slots} (one per camera slot: {})",
                    self.cfg.cameras.join(", ")
                ),
                found: obs.images.len().to_string(),
            });
        }
        obs.check_images(true)?;
        // An empty (0×0) image or a missing trailing one: the camera is absent.
        let camera_valid: Vec<bool> = (0..slots)
            .map(|s| {
                obs.images
                    .get(s)
                    .is_some_and(|i| i.width > 0 && i.height > 0)
            })
            .collect();
        if !camera_valid.iter().any(|v| *v) {
            return Err(ModelError::Input {
                what: "observation images".into(),
                expected: "at least one present camera".into(),
                found: "none".into(),
            });
        }
        if let Some(d) = self.cfg.state_dim {
            if self.prompt.discrete_state && obs.state.len() != d {
                return Err(ModelError::Input {
                    what: "observation state".into(),
                    expected: format!("{d} values (observation.state)"),
                    found: obs.state.len().to_string(),
                });
            }
        }
        let normalized_state = self.normalize_state(&obs.state);
        let tokens = self
            .prompt
            .tokens(&obs.prompt, &normalized_state)
            .map_err(ModelError::from)?;
        let computed_slots: Vec<usize> = (0..slots)
            .filter(|&s| camera_valid[s] || self.layout == PrefixLayout::Padded)
            .collect();
        let size = self.cfg.image_size;
        let px = 3 * size * size;
        let (n, dv, w) = (
            self.patches(),
            self.cfg.vision.hidden,
            self.cfg.prefix.width,
        );
        let mut pixels = vec![-1.0f32; computed_slots.len() * px];
        let mut features = vec![0.0f32; computed_slots.len() * n * dv];
        for (i, &s) in computed_slots.iter().enumerate() {
            if camera_valid[s] {
                resize_with_pad_signed(&obs.images[s], size, &mut pixels[i * px..(i + 1) * px]);
            }
        }
        // Several cameras on several threads: one image per thread, each on a one-thread
        // context (SigLIP's GEMMs at M = 256 scale poorly across threads; whole images
        // scale well). The kernels' results do not depend on the thread count.
        let images = computed_slots.len();
        if images > 1 && self.cpu.threads() > 1 {
            self.vws.resize_with(images, SiglipWorkspace::default);
            let (vision, solo) = (&self.vision, &self.solo);
            let results: Vec<Result<(), ModelError>> = self.cpu.pool().install(|| {
                use rayon::prelude::*;
                pixels
                    .par_chunks(px)
                    .zip(features.par_chunks_mut(n * dv))
                    .zip(self.vws.par_iter_mut())
                    .map(|((img, out), ws)| vision.forward(solo, img, ws, out))
                    .collect()
            });
            results.into_iter().collect::<Result<(), _>>()?;
        } else {
            self.vws.resize_with(1, SiglipWorkspace::default);
            for (img, out) in pixels.chunks(px).zip(features.chunks_mut(n * dv)) {
                self.vision.forward(&self.cpu, img, &mut self.vws[0], out)?;
            }
        }
        let rows = computed_slots.len() * n;
        let mut projected = vec![0.0f32; rows * w];
        self.projector
            .forward(&self.cpu, &features, rows, None, &mut projected)
            .map_err(ModelError::kernel("multi_modal_projector"))?;
        let valid_features = computed_slots
            .iter()
            .enumerate()
            .filter(|(_, &s)| camera_valid[s])
            .flat_map(|(i, _)| features[i * n * dv..(i + 1) * n * dv].iter().copied())
            .collect();
        Ok(Pi05Prepared {
            tokens,
            normalized_state,
            camera_valid,
            computed_slots,
            pixels,
            features,
            projected,
            valid_features,
        })
    }

    /// The prefix pass: its K/V cache, layer by layer.
    fn prefix(
        &mut self,
        p: &Pi05Prepared,
        mut pass: LlmPass<'_>,
    ) -> Result<PrefixCache, ModelError> {
        let (mut x, valid) = self.assemble(p)?;
        let s = valid.len();
        let positions = positions_from_mask(&valid);
        let rope = RopeTable::new(&positions, self.cfg.prefix.head_dim, ROPE_THETA)
            .map_err(ModelError::kernel("prefix.rope"))?;
        let padded = self.layout == PrefixLayout::Padded;
        let mut ctx = AttentionContext::new(Some(&rope), Mask::Full);
        if padded {
            ctx.key_valid = Some(&valid);
        }
        let mut layers = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.iter().enumerate() {
            let (a, m) = pass.layer(2 * l);
            layer.forward(&self.cpu, &mut x, s, &ctx, a, m, &mut self.ws)?;
            layers.push((self.ws.attention.k.clone(), self.ws.attention.v.clone()));
        }
        Ok(PrefixCache {
            layers,
            tokens: s,
            n_valid: valid.iter().filter(|v| **v).count(),
            key_valid: padded.then_some(valid),
        })
    }
}

impl Backbone for Pi05Backbone {
    type Prepared = Pi05Prepared;
    type Output = PrefixCache;

    fn prepare(&mut self, obs: &Observation) -> Result<Pi05Prepared, ModelError> {
        // On the pool, so the kernels' parallel loops do not cross threads (`Cpu::pool`).
        let cpu = self.cpu.clone();
        cpu.pool().install(|| self.encode(obs))
    }

    fn vision_features<'a>(&self, p: &'a Pi05Prepared) -> FeatureView<'a> {
        let dim = self.cfg.vision.hidden;
        FeatureView {
            data: &p.valid_features,
            tokens: p.valid_features.len() / dim,
            dim,
        }
    }

    fn prunable_blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn forward(&mut self, p: &Pi05Prepared, pass: LlmPass<'_>) -> Result<PrefixCache, ModelError> {
        // On the pool, so the kernels' parallel loops do not cross threads (`Cpu::pool`).
        let cpu = self.cpu.clone();
        cpu.pool().install(|| self.prefix(p, pass))
    }

    fn flops(&self, p: &Pi05Prepared, pattern: Option<&PruningPattern>) -> BackboneFlops {
        let text = match self.layout {
            PrefixLayout::Compact => p.tokens.n_valid(),
            PrefixLayout::Padded => p.tokens.ids.len(),
        };
        let kept = |b: usize| pattern.and_then(|p| p.kept(b)).map(<[u32]>::len);
        let slots = p.computed_slots.len();
        BackboneFlops {
            vision: vision_flops(&self.cfg, slots),
            llm: prefix_flops(&self.cfg.prefix, slots * self.patches(), text, kept),
        }
    }

    fn summary(&self) -> ModelSummary {
        let c = &self.cfg;
        ModelSummary {
            adapter: crate::ADAPTER_NAME.into(),
            description: self.description.clone(),
            dims: vec![
                ("vision_hidden".into(), c.vision.hidden),
                ("vision_layers".into(), c.vision.layers),
                ("vision_heads".into(), c.vision.heads),
                ("patches_per_image".into(), self.patches()),
                ("camera_slots".into(), c.cameras.len()),
                ("width".into(), c.prefix.width),
                ("layers".into(), c.prefix.depth),
                ("heads".into(), c.prefix.heads),
                ("kv_heads".into(), 1),
                ("head_dim".into(), c.prefix.head_dim),
                ("intermediate".into(), c.prefix.mlp),
                ("vocab".into(), c.vocab),
                ("expert_width".into(), c.expert.width),
                ("expert_intermediate".into(), c.expert.mlp),
                ("chunk".into(), c.chunk_size),
                ("steps".into(), c.num_steps),
                ("max_token_len".into(), c.max_token_len),
            ],
            prunable_blocks: self.blocks.len(),
            prunable_groups: self.blocks.iter().map(|b| b.structure.groups()).sum(),
        }
    }

    fn intermediates(&self, p: &Pi05Prepared, out: &PrefixCache) -> Vec<(String, Tensor)> {
        let mut v = Vec::new();
        let mut push = |name: &str, t: Result<Tensor, _>| {
            if let Ok(t) = t {
                v.push((name.to_string(), t));
            }
        };
        let n_tok = p.tokens.n_valid();
        push(
            "tokens.ids",
            Tensor::from_i64(vec![n_tok], &p.tokens.ids[..n_tok]),
        );
        let (dv, w) = (self.cfg.vision.hidden, self.cfg.prefix.width);
        push(
            "vision.features",
            Tensor::from_f32(vec![p.features.len() / dv, dv], &p.features),
        );
        push(
            "projector.out",
            Tensor::from_f32(vec![p.projected.len() / w, w], &p.projected),
        );
        let hd = self.cfg.prefix.head_dim;
        if let (Some(first), Some(last)) = (out.layers.first(), out.layers.last()) {
            let last_l = out.layers.len() - 1;
            for (l, (k, vv)) in [(0, first), (last_l, last)] {
                push(
                    &format!("prefix.kv.layer{l}.k"),
                    Tensor::from_f32(vec![out.tokens, hd], k),
                );
                push(
                    &format!("prefix.kv.layer{l}.v"),
                    Tensor::from_f32(vec![out.tokens, hd], vv),
                );
            }
        }
        v
    }
}

/// SigLIP over `slots` images and the `multi_modal_projector`.
pub fn vision_flops(cfg: &Pi05Config, slots: usize) -> u64 {
    let siglip = cfg.siglip();
    slots as u64 * siglip.flops()
        + linear_flops(
            slots * siglip.num_patches(),
            cfg.vision.hidden,
            cfg.prefix.width,
        )
}

/// The Gemma prefix over `image_tokens + text` tokens: the embedding scale, each layer (its
/// attention with `kept(2l)` query heads, its MLP with `kept(2l+1)` channels; `None`: all)
/// and its two norms.
pub fn prefix_flops(
    g: &GemmaSize,
    image_tokens: usize,
    text: usize,
    kept: impl Fn(usize) -> Option<usize>,
) -> u64 {
    let shape = gemma_shape(g);
    let seq = image_tokens + text;
    (0..g.depth)
        .map(|l| {
            layer_flops(
                &shape,
                seq,
                seq,
                kept(2 * l).unwrap_or(g.heads),
                kept(2 * l + 1).unwrap_or(g.mlp),
            ) + 2 * (seq * g.width) as u64
        })
        .sum::<u64>()
        + (text * g.width) as u64
}

/// `steps` Euler steps of the expert over `horizon` action tokens attending to
/// `prefix_tokens` cached keys plus their own: `action_in_proj`, the layers with their
/// adaRMSNorms and gated residuals, the final norm, `action_out_proj` and the update.
pub fn expert_flops(
    g: &GemmaSize,
    horizon: usize,
    prefix_tokens: usize,
    model_dim: usize,
    steps: usize,
) -> u64 {
    let shape = gemma_shape(g);
    let h = horizon;
    let layer = attention_flops(&shape, h, prefix_tokens + h, g.heads)
        + mlp_flops(&shape, h, g.mlp)
        + 2 * 6 * (h * g.width) as u64;
    let step = linear_flops(h, model_dim, g.width)
        + layer * g.depth as u64
        + 4 * (h * g.width) as u64
        + linear_flops(h, g.width, model_dim)
        + 2 * (h * model_dim) as u64;
    step * steps as u64
}

/// One expert layer.
struct ExpertLayer {
    attn: AttentionBlock,
    mlp: GatedMlpBlock,
}

/// Per Euler step: `[scale | shift | gate]` of every norm (2 per layer, then the final).
struct StepModulation {
    t: f32,
    norms: Vec<Vec<f32>>,
}

/// The per-prediction state of the expert's Euler steps (see [`Pi05Expert::suffix_pass`]).
struct SuffixPass {
    rope: RopeTable,
    /// Per layer, the prefix K/V cache packed for the attention kernel.
    prefix_kv: Vec<PackedKv>,
    key_valid: Option<Vec<bool>>,
    hs: Vec<f32>,
    normed: Vec<f32>,
    branch: Vec<f32>,
    attn: AttentionWorkspace,
    scratch: Vec<f32>,
}

/// What one sampling run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// `H × action_dim` (model dims, 32 for the real model), normalized.
    pub normalized: Vec<f32>,
    /// The velocity of the first Euler step.
    pub velocity0: Vec<f32>,
    pub noise: Vec<f32>,
}

/// The flow-matching action expert.
pub struct Pi05Expert {
    cpu: Arc<Cpu>,
    size: GemmaSize,
    layers: Vec<ExpertLayer>,
    action_in: Linear,
    action_out: Linear,
    steps: Vec<StepModulation>,
    pub horizon: usize,
    /// The model's action dimension (`action_in_proj` columns).
    pub model_dim: usize,
    /// The robot's action dimension (output sliced to it).
    pub robot_dim: usize,
    actions: Quantiles,
    rng: u64,
    next_noise: Option<Vec<f32>>,
    last: Option<Sample>,
}

/// `[sin(2π t/p_i) …, cos(2π t/p_i) …]`, `p_i = min·(max/min)^(i/(D/2−1))`, in f64 from the f32
/// `t`, rounded to f32 (§2.5, §7.17).
pub fn time_embedding(t: f32, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let t = t as f64;
    let mut out = vec![0.0f32; dim];
    for i in 0..half {
        let frac = if half > 1 {
            i as f64 / (half - 1) as f64
        } else {
            0.0
        };
        let period = min_period * (max_period / min_period).powf(frac);
        let a = 2.0 * std::f64::consts::PI / period * t;
        out[i] = a.sin() as f32;
        out[half + i] = a.cos() as f32;
    }
    out
}

/// LeRobot's Euler times: `f32(1 + k·dt)`, `dt = −1/steps` in f64 (§7.19).
pub fn euler_times(steps: usize) -> Vec<f32> {
    let dt = -1.0 / steps as f64;
    (0..steps).map(|k| (1.0 + k as f64 * dt) as f32).collect()
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Pi05Expert {
    fn load(
        cpu: Arc<Cpu>,
        m: &Checkpoint,
        cfg: &Pi05Config,
        norm: &NormStats,
    ) -> Result<Self, Pi05Error> {
        let e = cfg.expert;
        let w = e.width;
        let acfg = AttentionConfig {
            hidden: w,
            heads: e.heads,
            kv_heads: 1,
            head_dim: e.head_dim,
            qkv_bias: false,
            o_bias: false,
        };
        let dense = |p: &str| Linear::load(m, &format!("{p}.dense"), 3 * w, w, true);
        let mut layers = Vec::new();
        let mut norms = Vec::new();
        for l in 0..e.depth {
            let p = format!("{EXPERT}.layers.{l}");
            layers.push(ExpertLayer {
                attn: AttentionBlock::load(m, &format!("{p}.self_attn"), l, acfg)?,
                mlp: GatedMlpBlock::load(
                    m,
                    &format!("{p}.mlp"),
                    l,
                    w,
                    e.mlp,
                    GateActivation::GeluTanh,
                )?,
            });
            norms.push(dense(&format!("{p}.input_layernorm"))?);
            norms.push(dense(&format!("{p}.post_attention_layernorm"))?);
        }
        norms.push(dense(&format!("{EXPERT}.norm"))?);
        let in_name = "action_in_proj.weight";
        let model_dim = match m.get(in_name)?.shape() {
            [rows, cols] if *rows == w => *cols,
            found => {
                return Err(Pi05Error::Checkpoint(CheckpointError::ShapeMismatch {
                    file: m.path().to_path_buf(),
                    tensor: in_name.into(),
                    expected: vec![w, 32],
                    found: found.to_vec(),
                }))
            }
        };
        let mut action_in = Linear::load(m, "action_in_proj", w, model_dim, true)?;
        let mut action_out = Linear::load(m, "action_out_proj", model_dim, w, true)?;
        // The expert is never pruned and runs 10 × its layers per chunk at M = horizon
        // rows: its weights are packed once here instead of on every call.
        let prepack = || ModelError::kernel("expert.prepack");
        for layer in &mut layers {
            layer.attn.prepack(&cpu).map_err(prepack())?;
            layer.mlp.prepack(&cpu).map_err(prepack())?;
        }
        action_in.prepack(&cpu).map_err(prepack())?;
        action_out.prepack(&cpu).map_err(prepack())?;
        let time_in = Linear::load(m, "time_mlp_in", w, w, true)?;
        let time_out = Linear::load(m, "time_mlp_out", w, w, true)?;
        let robot_dim = cfg
            .action_dim
            .unwrap_or(norm.actions.q01.len())
            .min(model_dim);
        let mut steps = Vec::new();
        for t in euler_times(cfg.num_steps) {
            let te = time_embedding(t, w, cfg.min_period, cfg.max_period);
            let mut h = vec![0.0f32; w];
            time_in
                .forward(&cpu, &te, 1, None, &mut h)
                .map_err(ModelError::kernel("time_mlp_in"))?;
            activate(&cpu, Activation::Silu, &mut h);
            let mut c = vec![0.0f32; w];
            time_out
                .forward(&cpu, &h, 1, None, &mut c)
                .map_err(ModelError::kernel("time_mlp_out"))?;
            activate(&cpu, Activation::Silu, &mut c);
            let mods = norms
                .iter()
                .map(|d| {
                    let mut o = vec![0.0f32; 3 * w];
                    d.forward(&cpu, &c, 1, None, &mut o).map(|_| o)
                })
                .collect::<Result<Vec<_>, _>>()
                .map_err(ModelError::kernel("adarms.dense"))?;
            steps.push(StepModulation { t, norms: mods });
        }
        Ok(Self {
            cpu,
            size: e,
            layers,
            action_in,
            action_out,
            steps,
            horizon: cfg.chunk_size,
            model_dim,
            robot_dim,
            actions: norm.actions.clone(),
            rng: 0,
            next_noise: None,
            last: None,
        })
    }

    /// The Euler times in use.
    pub fn times(&self) -> Vec<f32> {
        self.steps.iter().map(|s| s.t).collect()
    }

    /// Uses `noise` (`horizon × model_dim`) as the initial `x_1` of the next prediction
    /// instead of drawing it.
    pub fn set_next_noise(&mut self, noise: Vec<f32>) -> Result<(), ModelError> {
        let want = self.horizon * self.model_dim;
        if noise.len() != want {
            return Err(ModelError::Input {
                what: "initial noise".into(),
                expected: format!("{want} values ({} × {})", self.horizon, self.model_dim),
                found: noise.len().to_string(),
            });
        }
        self.next_noise = Some(noise);
        Ok(())
    }

    /// Standard normal noise from the expert's generator (splitmix64, Box–Muller).
    pub fn draw_noise(&mut self) -> Vec<f32> {
        let n = self.horizon * self.model_dim;
        (0..n)
            .map(|_| {
                let u1 = ((splitmix(&mut self.rng) >> 11) as f64 / (1u64 << 53) as f64).max(1e-300);
                let u2 = (splitmix(&mut self.rng) >> 11) as f64 / (1u64 << 53) as f64;
                ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
            })
            .collect()
    }

    /// What every Euler step of one prediction shares: the suffix positions' RoPE table
    /// (`n_valid_prefix + 0..H`, the same at every step), the prefix K/V cache packed for
    /// the attention kernel (once, not at each of the steps), the key mask, the buffers.
    fn suffix_pass(&self, cache: &PrefixCache) -> Result<SuffixPass, ModelError> {
        let (h, w) = (self.horizon, self.size.width);
        let positions: Vec<i64> = (0..h as i64).map(|i| cache.n_valid as i64 + i).collect();
        let rope = RopeTable::new(&positions, self.size.head_dim, ROPE_THETA)
            .map_err(ModelError::kernel("expert.rope"))?;
        let key_valid = cache.key_valid.as_ref().map(|kv| {
            let mut v = kv.clone();
            v.extend(std::iter::repeat_n(true, h));
            v
        });
        let prefix_kv = cache
            .layers
            .iter()
            .map(|(k, v)| PackedKv::pack(&self.cpu, 1, self.size.head_dim, k, v, cache.tokens))
            .collect::<Result<_, _>>()
            .map_err(ModelError::kernel("expert.prefix_kv"))?;
        Ok(SuffixPass {
            rope,
            prefix_kv,
            key_valid,
            hs: vec![0.0; h * w],
            normed: vec![0.0; h * w],
            branch: vec![0.0; h * w],
            attn: AttentionWorkspace::default(),
            scratch: Vec::new(),
        })
    }

    /// The velocity `v(x_t, t)` of step `k`, written to `v` (`H × model_dim`).
    fn velocity(
        &self,
        k: usize,
        x: &[f32],
        pass: &mut SuffixPass,
        v: &mut [f32],
    ) -> Result<(), ModelError> {
        let (h, w) = (self.horizon, self.size.width);
        let cpu = &self.cpu;
        let step = &self.steps[k];
        let SuffixPass {
            rope,
            prefix_kv,
            key_valid,
            hs,
            normed,
            branch,
            attn,
            scratch,
        } = pass;
        self.action_in
            .forward(cpu, x, h, None, hs)
            .map_err(ModelError::kernel("action_in_proj"))?;
        let err = |what: &'static str| ModelError::kernel(format!("expert.{what}"));
        for (l, layer) in self.layers.iter().enumerate() {
            let ctx = AttentionContext {
                rope: Some(rope),
                mask: Mask::Full,
                key_valid: key_valid.as_deref(),
                prefix_kv: Some(&prefix_kv[l]),
                scale: None,
            };
            let m = &step.norms[2 * l];
            ada_rms_norm(cpu, hs, w, &m[..w], &m[w..2 * w], RMS_EPS, normed)
                .map_err(err("input_layernorm"))?;
            layer
                .attn
                .forward(cpu, normed, h, &ctx, BlockPass::Dense, attn, branch)?;
            gated_residual_add(cpu, hs, branch, &m[2 * w..], w).map_err(err("attn.gate"))?;
            let m = &step.norms[2 * l + 1];
            ada_rms_norm(cpu, hs, w, &m[..w], &m[w..2 * w], RMS_EPS, normed)
                .map_err(err("post_attention_layernorm"))?;
            layer
                .mlp
                .forward(cpu, normed, h, BlockPass::Dense, scratch, branch)?;
            gated_residual_add(cpu, hs, branch, &m[2 * w..], w).map_err(err("mlp.gate"))?;
        }
        let m = step.norms.last().expect("final norm");
        ada_rms_norm(cpu, hs, w, &m[..w], &m[w..2 * w], RMS_EPS, normed).map_err(err("norm"))?;
        self.action_out
            .forward(cpu, normed, h, None, v)
            .map_err(ModelError::kernel("action_out_proj"))
    }

    /// Integrates from `noise` (t = 1) to t = 0: `x ← x + dt·v`, dt = −1/steps (f32).
    pub fn sample_with_noise(
        &self,
        cache: &PrefixCache,
        noise: Vec<f32>,
    ) -> Result<Sample, ModelError> {
        let dt = (-1.0 / self.steps.len() as f64) as f32;
        let mut pass = self.suffix_pass(cache)?;
        let mut x = noise.clone();
        let mut v = vec![0.0f32; x.len()];
        let mut velocity0 = Vec::new();
        for k in 0..self.steps.len() {
            self.velocity(k, &x, &mut pass, &mut v)?;
            x.iter_mut().zip(&v).for_each(|(a, b)| *a += dt * b);
            if k == 0 {
                velocity0 = v.clone();
            }
        }
        Ok(Sample {
            normalized: x,
            velocity0,
            noise,
        })
    }

    /// Slices to the robot's dims and un-normalizes.
    pub fn finish(&self, normalized: &[f32]) -> ActionChunk {
        let (h, d) = (self.horizon, self.robot_dim);
        let mut norm = Vec::with_capacity(h * d);
        let mut actions = Vec::with_capacity(h * d);
        for row in normalized.chunks(self.model_dim) {
            let mut r = row[..d].to_vec();
            norm.extend_from_slice(&r);
            self.actions.unnormalize(&mut r);
            actions.extend(r);
        }
        ActionChunk {
            horizon: h,
            dim: d,
            actions,
            normalized: norm,
        }
    }
}

impl ActionExpert for Pi05Expert {
    type Input = PrefixCache;

    fn predict(&mut self, cache: &PrefixCache) -> Result<ActionChunk, ModelError> {
        let noise = match self.next_noise.take() {
            Some(n) => n,
            None => self.draw_noise(),
        };
        let cpu = self.cpu.clone();
        let sample = cpu
            .pool()
            .install(|| self.sample_with_noise(cache, noise))?;
        let chunk = self.finish(&sample.normalized);
        self.last = Some(sample);
        Ok(chunk)
    }

    fn flops(&self, cache: &PrefixCache) -> u64 {
        expert_flops(
            &self.size,
            self.horizon,
            cache.tokens,
            self.model_dim,
            self.steps.len(),
        )
    }

    fn reset(&mut self, seed: u64) {
        self.rng = seed ^ 0x5049_3035;
        self.next_noise = None;
    }

    /// `noise`: `[H, D]` or `[1, H, D]` (LeRobot's `noise` argument), `D` the model's action
    /// dimension (32 for the real model), any float dtype.
    fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), ModelError> {
        let (h, d) = (self.horizon, self.model_dim);
        let shape = noise.shape();
        let fits = match shape {
            [a, b] => (*a, *b) == (h, d),
            [1, a, b] => (*a, *b) == (h, d),
            _ => false,
        };
        if !fits || !noise.dtype().is_float() {
            return Err(ModelError::Input {
                what: "initial noise".into(),
                expected: format!("a float tensor of shape [{h}, {d}] or [1, {h}, {d}]"),
                found: format!("{} {shape:?}", noise.dtype().name()),
            });
        }
        self.set_next_noise(noise.to_f32_vec())
    }

    fn intermediates(&self, _: &PrefixCache) -> Vec<(String, Tensor)> {
        let Some(s) = &self.last else {
            return Vec::new();
        };
        let shape = vec![self.horizon, self.model_dim];
        [
            ("expert.noise", &s.noise),
            ("expert.velocity.step0", &s.velocity0),
            ("expert.x0", &s.normalized),
        ]
        .into_iter()
        .filter_map(|(n, v)| {
            Tensor::from_f32(shape.clone(), v)
                .ok()
                .map(|t| (n.to_string(), t))
        })
        .collect()
    }
}
