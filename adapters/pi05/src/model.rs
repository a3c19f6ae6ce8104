//! The π0.5 model (`docs/architectures.md`, π0.5):
//!
//! - [`Pi05Backbone`]: per camera slot `resize_with_pad` → SigLIP → `multi_modal_projector`
//!   (raw output, no scaling), the prompt tokens, and the Gemma prefix pass (embeddings
//!   × √width, bidirectional over valid tokens, positions `cumsum(valid) − 1`). Its output is
//!   the per-layer post-RoPE K/V cache ([`PrefixCache`]).
//! - [`Pi05Expert`]: flow matching, 10 Euler steps t = f32(1 + k·dt), dt = −0.1 (LeRobot's
//!   sequence: 1.0, 0.9, …, 0.1 as f32), `x ← x + dt·v`; each step runs the Gemma
//!   expert with adaRMSNorm over `action_in_proj(x_t)`, attending to `[prefix K/V ; own k/v]`
//!   with positions `n_valid_prefix + 0..H`. The modulations (scale, shift, gate per norm) are
//!   precomputed per step at load: the time embedding (sin half first, periods
//!   `4e-3·(4/4e-3)^linspace(0,1,D/2)`, in f64 from the f32 t) → `time_mlp_in` → SiLU →
//!   `time_mlp_out` → SiLU → each norm's `dense`.
//!
//! Layout ([`PrefixLayout`]): `Compact` (the default) runs only the valid prefix tokens — no
//! masked cameras, no text padding — which gives the same K/V at valid positions and the same
//! actions as `Padded`, the reference's fixed layout (every camera slot, masked ones as all −1
//! images, text padded to `tokenizer_max_length`, padding excluded by a key mask).
//!
//! A token reduction (FastV, `docs/pruning.md#visual-token-reduction-tokens`) drops image
//! tokens from the prefix after layer K − 1, ranked by the attention of the last valid
//! prefix position; from layer K on the prefix layers — and so the K/V caches the expert
//! reads at those layers — hold only the kept tokens, at their original positions.
//! VLA-Cache instead keeps every layer's keys over the whole prefix: a reused image token's
//! keys and values are last step's, so the expert still reads all of them.

use std::sync::Arc;

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::flops::{
    attention_flops, attention_maps_flops, layer_flops, linear_flops, mlp_flops, LayerShape,
    MlpKind,
};
use ecovla_core::model::{
    enumerate_blocks, prepare, ActionChunk, ActionExpert, Backbone, BackboneFlops, BlockPass,
    LlmPass, ModelError, ModelSummary, Module, ModuleVisitor, PrunableBlock,
};
use ecovla_core::observation::{Observation, RgbImage};
use ecovla_core::tokens::{KeptTokens, PatchFrame, Probe, TokenReduction, VisualTokens};
use ecovla_kernels::ops::{self, Activation, GateActivation, KvCache, Mask, Rope};
use ecovla_kernels::{Device, Packing, Role, Tensor, View, ViewMut, Weight};
use ecovla_nn::preprocess::resize_with_pad_signed;
use ecovla_nn::reuse::{ReuseSequence, ReuseState};
use ecovla_nn::sampling::flow::euler_times;
use ecovla_nn::sampling::{EulerSampler, NoiseSource};
use ecovla_nn::vision::siglip::SiglipWorkspace;
use ecovla_nn::{
    keep_tokens, param, AttentionBlock, AttentionConfig, AttentionContext, AttentionWorkspace,
    DecoderLayer, DecoderLayerConfig, GatedMlpBlock, LayerOutputs, LayerWorkspace, Linear,
    SiglipVision,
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
    /// `[3 × S × S]` per computed slot (host memory: what goes up to the device).
    pub pixels: Vec<f32>,
    /// SigLIP features of the computed slots, `tokens × vision_hidden`.
    pub features: Tensor,
    /// Projector output of the computed slots, `tokens × width`.
    pub projected: Tensor,
    /// SigLIP features of the valid cameras only (what the trigger compares).
    pub valid_features: Tensor,
}

/// A `[3 × size × size]` image in [−1, 1] back to 8-bit RGB (HWC).
fn signed_chw_to_rgb(pixels: &[f32], size: usize) -> RgbImage {
    let plane = size * size;
    let data = (0..plane)
        .flat_map(|i| (0..3).map(move |c| (i, c)))
        .map(|(i, c)| {
            ((pixels[c * plane + i] + 1.0) * 127.5)
                .round()
                .clamp(0.0, 255.0) as u8
        })
        .collect();
    RgbImage {
        width: size,
        height: size,
        data,
    }
}

/// The backbone's output: post-RoPE K and V of every prefix layer, on the device.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    /// Per layer `(k, v)`, each `tokens × head_dim` (one K/V head) — the kept tokens only
    /// from a token reduction's first shortened layer on.
    pub layers: Vec<(Tensor, Tensor)>,
    pub tokens: usize,
    /// Valid prefix positions (the suffix positions start here).
    pub n_valid: usize,
    /// Per-key validity (Padded layout only).
    pub key_valid: Option<Vec<bool>>,
    /// After a token reduction: the first shortened layer, and the kept tokens' validity
    /// (Padded layout only).
    pub reduced: Option<(usize, Option<Vec<bool>>)>,
}

impl PrefixCache {
    /// The keys the expert reads at layer `l`.
    pub fn tokens_at(&self, l: usize) -> usize {
        self.layers
            .get(l)
            .map_or(self.tokens, |(k, _)| k.view().row_count())
    }

    /// The key validity at layer `l` (Padded layout only).
    pub fn key_valid_at(&self, l: usize) -> Option<&[bool]> {
        match &self.reduced {
            Some((first, kv)) if l >= *first => kv.as_deref(),
            _ => self.key_valid.as_deref(),
        }
    }
}

/// Vision, projector, prompt and the Gemma prefix.
pub struct Pi05Backbone {
    device: Device,
    cfg: Pi05Config,
    vision: SiglipVision,
    projector: Linear,
    embed: Weight,
    layers: Vec<DecoderLayer>,
    blocks: Vec<BlockDescriptor>,
    prompt: PromptBuilder,
    state_stats: Option<Quantiles>,
    pub layout: PrefixLayout,
    description: String,
    ws: LayerWorkspace,
    /// VLA-Cache: the prefix layers' keys and values as the last reusing pass left them.
    reuse: ReuseState,
    /// One SigLIP workspace and output per image run in parallel.
    vision_parts: Vec<(SiglipWorkspace, Tensor)>,
    /// The robot's action dimension (the expert's output slice), for the summary.
    robot_dim: usize,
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

/// The token embedding: `embed_tokens` when present, else the tied `lm_head`
/// (`docs/checkpoints.md`).
fn embedding(ckpt: &Checkpoint, cfg: &Pi05Config) -> Result<Weight, Pi05Error> {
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
    Ok(param::load(
        ckpt,
        &name,
        &[cfg.vocab, cfg.prefix.width],
        Role::Table,
    )?)
}

/// Builds the backbone and the expert of a checkpoint, prepared for `device`.
pub fn build_model(
    device: &Device,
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
    let mut layers = (0..cfg.prefix.depth)
        .map(|l| {
            DecoderLayer::load(
                m,
                &format!("{PALIGEMMA}.model.language_model.layers.{l}"),
                l,
                lcfg,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let blocks = enumerate_blocks(&mut layers)?;
    let expert = Pi05Expert::load(device, m, &cfg, &ckpt.norm)?;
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
    let mut backbone = Pi05Backbone {
        device: device.clone(),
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
        reuse: ReuseState::default(),
        vision_parts: Vec::new(),
        robot_dim: expert.robot_dim,
        _keep: ckpt._keep,
        cfg,
    };
    // The parts `Pi05Backbone::visit` visits. The vision tower and its projector always run
    // dense, once per camera per step: packed where that takes no more memory. The prefix
    // is pruned (kept rows gathered per call) and the embedding is a table: in place.
    prepare(&mut backbone.vision, device, Packing::PackIfNoLarger)?;
    prepare(&mut backbone.projector, device, Packing::PackIfNoLarger)?;
    prepare(&mut backbone.embed, device, Packing::InPlace)?;
    prepare(&mut backbone.layers, device, Packing::InPlace)?;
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

    /// FLOPs of a step's vision and prefix pass (see [`prefix_flops`]).
    fn pass_flops(
        &self,
        p: &Pi05Prepared,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
        collecting: bool,
    ) -> BackboneFlops {
        let text = match self.layout {
            PrefixLayout::Compact => p.tokens.n_valid(),
            PrefixLayout::Padded => p.tokens.ids.len(),
        };
        let kept_groups = |b: &dyn PrunableBlock| {
            pattern
                .zip(b.id())
                .and_then(|(p, id)| p.kept(id.index()))
                .map(<[u32]>::len)
        };
        let kept_per_layer: Vec<(Option<usize>, Option<usize>)> = self
            .layers
            .iter()
            .map(|l| (kept_groups(&l.attn), kept_groups(&l.mlp)))
            .collect();
        let slots = p.computed_slots.len();
        let image_tokens = slots * self.patches();
        BackboneFlops {
            vision: vision_flops(&self.cfg, slots),
            llm: prefix_flops(
                &self.cfg.prefix,
                image_tokens,
                text,
                kept,
                collecting,
                |l| kept_per_layer[l],
            ),
        }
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

    /// The prefix rows (`tokens × width`: image tokens, then text embeddings × √width) into
    /// `x`, and their validity.
    fn assemble(&self, p: &Pi05Prepared, x: &mut Tensor) -> Result<Vec<bool>, ModelError> {
        let w = self.cfg.prefix.width;
        let n = self.patches();
        let mut valid: Vec<bool> = p
            .computed_slots
            .iter()
            .flat_map(|&s| std::iter::repeat_n(p.camera_valid[s], n))
            .collect();
        let mut ids = Vec::with_capacity(p.tokens.ids.len());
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
            ids.push(id);
            valid.push(v);
        }
        let image_rows = p.projected.view().row_count();
        let dev = &self.device;
        x.resize(dev, &[image_rows + ids.len(), w])?;
        ops::copy(dev, p.projected.view(), x.rows_mut(0..image_rows)?)
            .map_err(ModelError::kernel("prefix.image_tokens"))?;
        let scale = (w as f32).sqrt();
        ops::embedding(
            dev,
            &self.embed,
            &ids,
            Some(scale),
            x.rows_mut(image_rows..valid.len())?,
        )
        .map_err(ModelError::kernel("prefix.embed_tokens"))?;
        Ok(valid)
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
        let (n, dv) = (self.patches(), self.cfg.vision.hidden);
        let mut pixels = vec![-1.0f32; computed_slots.len() * px];
        for (i, &s) in computed_slots.iter().enumerate() {
            if camera_valid[s] {
                resize_with_pad_signed(&obs.images[s], size, &mut pixels[i * px..(i + 1) * px]);
            }
        }
        // Several cameras: one image per part (on the CPU, one per thread on one-thread
        // devices — SigLIP's M = 256 GEMMs scale poorly across threads, whole images well).
        // The ops' results do not depend on the thread count.
        let images = computed_slots.len();
        self.vision_parts.resize_with(images, Default::default);
        let dev = &self.device;
        let vision = &self.vision;
        let parts: Vec<_> = pixels
            .chunks(px)
            .zip(self.vision_parts.iter_mut())
            .collect();
        let results: Vec<Result<(), ModelError>> = dev.map_parts(parts, |d, (img, (ws, out))| {
            out.resize(d, &[n, dv])?;
            vision.forward(d, View::host(img, size)?, ws, out.view_mut())
        });
        results.into_iter().collect::<Result<(), _>>()?;
        let rows = images * n;
        let mut features = Tensor::zeros(dev, &[rows, dv])?;
        let valid_count = computed_slots.iter().filter(|&&s| camera_valid[s]).count();
        let mut valid_features = Tensor::zeros(dev, &[valid_count * n, dv])?;
        let mut v = 0;
        for (i, &s) in computed_slots.iter().enumerate() {
            let out = self.vision_parts[i].1.view();
            ops::copy(dev, out, features.rows_mut(i * n..(i + 1) * n)?)
                .map_err(ModelError::kernel("vision.features"))?;
            if camera_valid[s] {
                ops::copy(dev, out, valid_features.rows_mut(v * n..(v + 1) * n)?)
                    .map_err(ModelError::kernel("vision.features"))?;
                v += 1;
            }
        }
        let mut projected = Tensor::zeros(dev, &[rows, self.cfg.prefix.width])?;
        self.projector
            .forward(dev, features.view(), None, projected.view_mut())
            .map_err(ModelError::kernel("multi_modal_projector"))?;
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
        tokens: &mut TokenReduction,
    ) -> Result<PrefixCache, ModelError> {
        let mut x = Tensor::default();
        let valid = self.assemble(p, &mut x)?;
        let s = valid.len();
        let positions = positions_from_mask(&valid);
        let padded = self.layout == PrefixLayout::Padded;
        let n_valid = valid.iter().filter(|v| **v).count();
        if let Some(plan) = tokens.reuse_plan(self.layers.len(), s)? {
            // Every layer's keys cover the whole prefix: the expert reads them all.
            let plan = plan.clone();
            let seq = ReuseSequence {
                positions: &positions,
                head_dim: self.cfg.prefix.head_dim,
                rope_theta: ROPE_THETA,
                causal: false,
                key_valid: padded.then_some(&valid[..]),
            };
            let mut layers = Vec::with_capacity(self.layers.len());
            let (dev, ws) = (&self.device, &mut self.ws);
            self.reuse.run(
                dev,
                &self.layers,
                ws,
                &x,
                seq,
                pass,
                tokens,
                plan,
                // The expert reads only the keys and values.
                Some(0..0),
                |_, k, v| {
                    layers.push((k.clone(), v.clone()));
                    Ok(())
                },
            )?;
            return Ok(PrefixCache {
                layers,
                tokens: s,
                n_valid,
                key_valid: padded.then_some(valid),
                reduced: None,
            });
        }
        let probe = tokens.probe(self.layers.len(), s)?;
        let dev = &self.device;
        let rope = Rope::new(dev, &positions, self.cfg.prefix.head_dim, ROPE_THETA)
            .map_err(ModelError::kernel("prefix.rope"))?;
        let mut ctx = AttentionContext::new(Some(&rope), Mask::Full);
        if padded {
            ctx.key_valid = Some(&valid);
        }
        let n_layers = self.layers.len();
        let split = probe.map_or(n_layers, |(l, _)| l + 1);
        let probe_row = probe.map(|(_, q)| [q]);
        let mut layers = Vec::with_capacity(n_layers);
        for (l, layer) in self.layers[..split].iter().enumerate() {
            if l + 1 == split {
                ctx.received_from = probe_row.as_ref().map_or(&[], |r| &r[..]);
            }
            let outputs = last_layer_outputs(l, n_layers);
            layer.forward_reading(dev, &mut x, &ctx, &mut pass, &mut self.ws, outputs)?;
            layers.push((self.ws.attention.k.clone(), self.ws.attention.v.clone()));
        }
        let mut reduced = None;
        if probe.is_some() {
            let mut short = Tensor::default();
            let kept = keep_tokens(dev, tokens, &self.ws, &x, &mut short)?;
            let kept_positions: Vec<i64> = kept.positions.iter().map(|&i| positions[i]).collect();
            let kept_valid: Vec<bool> = kept.positions.iter().map(|&i| valid[i]).collect();
            let rope = Rope::new(dev, &kept_positions, self.cfg.prefix.head_dim, ROPE_THETA)
                .map_err(ModelError::kernel("prefix.rope"))?;
            let mut ctx = AttentionContext::new(Some(&rope), Mask::Full);
            if padded {
                ctx.key_valid = Some(&kept_valid);
            }
            for (l, layer) in self.layers.iter().enumerate().skip(split) {
                let outputs = last_layer_outputs(l, n_layers);
                layer.forward_reading(dev, &mut short, &ctx, &mut pass, &mut self.ws, outputs)?;
                layers.push((self.ws.attention.k.clone(), self.ws.attention.v.clone()));
            }
            reduced = Some((split, padded.then_some(kept_valid)));
        }
        Ok(PrefixCache {
            layers,
            tokens: s,
            n_valid,
            key_valid: padded.then_some(valid),
            reduced,
        })
    }
}

/// What layer `l` of `n_layers` must yield: the expert reads only the prefix's keys and
/// values, so the last layer computes nothing else. (FastV's probe layer is never the last:
/// a probe at the last layer is refused before the pass.)
fn last_layer_outputs(l: usize, n_layers: usize) -> LayerOutputs<'static> {
    if l + 1 == n_layers {
        LayerOutputs::KeysValues
    } else {
        LayerOutputs::All
    }
}

impl Module for Pi05Backbone {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.vision.visit(v)?;
        self.projector.visit(v)?;
        self.embed.visit(v)?;
        self.layers.visit(v)
    }
}

impl Backbone for Pi05Backbone {
    type Prepared = Pi05Prepared;
    type Output = PrefixCache;

    fn prepare(&mut self, obs: &Observation) -> Result<Pi05Prepared, ModelError> {
        let device = self.device.clone();
        device.install(|| self.encode(obs))
    }

    fn vision_features<'a>(&self, p: &'a Pi05Prepared) -> View<'a> {
        p.valid_features.view()
    }

    fn prunable_blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn forward(&mut self, p: &Pi05Prepared, pass: LlmPass<'_>) -> Result<PrefixCache, ModelError> {
        self.forward_tokens(p, pass, &mut TokenReduction::none())
    }

    fn flops(&self, p: &Pi05Prepared, pattern: Option<&PruningPattern>) -> BackboneFlops {
        self.flops_tokens(p, pattern, None)
    }

    fn reduces_tokens(&self) -> bool {
        true
    }

    /// The image tokens of the present cameras (the first rows of the prefix), per camera,
    /// ranked by the last valid position's attention. A masked camera's tokens (Padded
    /// layout) are not visual tokens: they stay, masked, so both layouts rank and keep the
    /// same tokens.
    fn visual_tokens(&self, p: &Pi05Prepared) -> Result<VisualTokens, ModelError> {
        let n = self.patches();
        let slots = p.computed_slots.len();
        let text_valid = match self.layout {
            PrefixLayout::Compact => p.tokens.n_valid(),
            PrefixLayout::Padded => p.tokens.valid.iter().rposition(|&v| v).map_or(0, |i| i + 1),
        };
        let cameras = p
            .computed_slots
            .iter()
            .enumerate()
            .filter(|&(_, &slot)| p.camera_valid[slot])
            .map(|(i, _)| i * n..(i + 1) * n)
            .collect();
        let visual = VisualTokens::new(cameras)?;
        // VLA-Cache compares the model-input frames (8-bit, as the original's PIL frames).
        let (size, px) = (self.cfg.image_size, 3 * self.cfg.image_size.pow(2));
        let frames = p
            .computed_slots
            .iter()
            .enumerate()
            .filter(|&(_, &slot)| p.camera_valid[slot])
            .map(|(i, _)| PatchFrame {
                image: Arc::new(signed_chw_to_rgb(&p.pixels[i * px..(i + 1) * px], size)),
                patch: self.cfg.patch_size,
            })
            .collect();
        let visual = visual
            .with_text(slots * n..slots * n + text_valid)
            .with_frames(frames)?;
        Ok(match text_valid {
            0 => visual,
            t => visual.with_query(slots * n + t - 1),
        })
    }

    fn reuses_tokens(&self) -> bool {
        true
    }

    fn forward_tokens(
        &mut self,
        p: &Pi05Prepared,
        pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
    ) -> Result<PrefixCache, ModelError> {
        let device = self.device.clone();
        device.install(|| self.prefix(p, pass, tokens))
    }

    fn flops_tokens(
        &self,
        p: &Pi05Prepared,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
    ) -> BackboneFlops {
        self.pass_flops(p, pattern, kept, false)
    }

    fn flops_collecting(&self, p: &Pi05Prepared, kept: Option<&KeptTokens>) -> BackboneFlops {
        self.pass_flops(p, None, kept, true)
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
                ("action_dim".into(), self.robot_dim),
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
        push("vision.features", Ok(p.features.clone()));
        push("projector.out", Ok(p.projected.clone()));
        if let (Some(first), Some(last)) = (out.layers.first(), out.layers.last()) {
            let last_l = out.layers.len() - 1;
            for (l, (k, vv)) in [(0, first), (last_l, last)] {
                push(&format!("prefix.kv.layer{l}.k"), Ok(k.clone()));
                push(&format!("prefix.kv.layer{l}.v"), Ok(vv.clone()));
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

/// The Gemma prefix over `image_tokens + text` tokens: the embedding scale, each layer
/// `l` (its attention with `kept(l).0` query heads, its MLP with `kept(l).1` channels;
/// `None`: all) and its two norms and residual adds — the last layer's keys and values only
/// (the expert reads nothing else of it; a VLA-Cache pass also its text rows), except in a
/// pass `collecting` energies and as FastV's probe layer (see `Pi05Backbone::prefix`).
pub fn prefix_flops(
    g: &GemmaSize,
    image_tokens: usize,
    text: usize,
    tokens: Option<&KeptTokens>,
    collecting: bool,
    kept: impl Fn(usize) -> (Option<usize>, Option<usize>),
) -> u64 {
    let shape = gemma_shape(g);
    let full = image_tokens + text;
    // The rows whose attention the last layer computes besides its keys and values, when
    // that is all it computes (see `prefix`).
    let last_rows = match tokens {
        _ if collecting => None,
        None => Some(0),
        Some(k) if k.probe == Probe::BeforeCut => (k.layer < g.depth).then_some(0),
        Some(k) => Some(k.last_layer_span(&(0..0)).len()),
    };
    (0..g.depth)
        .map(|l| {
            let (heads, channels) = kept(l);
            let heads = heads.unwrap_or(g.heads);
            let seq = tokens.map_or(full, |k| k.seq_at(l));
            let keys = tokens.map_or(full, |k| k.keys_at(l));
            let probe = tokens.map_or(0, |k| k.probe_flops(l, g.head_dim, heads));
            if let Some(rows) = last_rows.filter(|_| l + 1 == g.depth) {
                // The input norm, k and v, and the maps' rows' attention.
                let norm = 4 * (seq * g.width) as u64;
                return norm + attention_maps_flops(&shape, seq, rows, keys, heads) + probe;
            }
            layer_flops(&shape, seq, keys, heads, channels.unwrap_or(g.mlp))
                + 2 * (seq * g.width) as u64
                + probe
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
    prefix_tokens: impl Fn(usize) -> usize,
    model_dim: usize,
    steps: usize,
) -> u64 {
    let shape = gemma_shape(g);
    let h = horizon;
    let layers: u64 = (0..g.depth)
        .map(|l| {
            attention_flops(&shape, h, prefix_tokens(l) + h, g.heads)
                + mlp_flops(&shape, h, g.mlp)
                + 2 * 6 * (h * g.width) as u64
        })
        .sum();
    let step = linear_flops(h, model_dim, g.width)
        + layers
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

impl Module for ExpertLayer {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.attn.visit(v)?;
        self.mlp.visit(v)
    }
}

/// Per Euler step: the `[scale; shift; gate]` rows (`3 × width`) of every adaRMS norm, on
/// the device.
struct StepModulation {
    t: f32,
    /// Per layer: `input_layernorm`, `post_attention_layernorm`.
    layers: Vec<[Tensor; 2]>,
    /// The expert's final `norm` (its gate is unused).
    last: Tensor,
}

/// `[scale; shift; gate]` of one adaRMS modulation (`3 × width`).
fn modulation(m: &Tensor) -> Result<[View<'_>; 3], ModelError> {
    Ok([m.rows(0..1)?, m.rows(1..2)?, m.rows(2..3)?])
}

/// The per-prediction state of the expert's Euler steps (see [`Pi05Expert::suffix_pass`]).
struct SuffixPass {
    rope: Rope,
    /// Per layer, the prefix K/V cache packed for the attention op.
    prefix_kv: Vec<KvCache>,
    /// Per layer, the validity of `[prefix keys; own keys]` (Padded layout only).
    key_valid: Vec<Option<Vec<bool>>>,
    hs: Tensor,
    normed: Tensor,
    branch: Tensor,
    attn: AttentionWorkspace,
    scratch: Tensor,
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
    device: Device,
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
    noise: NoiseSource,
    last: Option<Sample>,
}

/// `[sin(2π t/p_i) …, cos(2π t/p_i) …]`, `p_i = min·(max/min)^(i/(D/2−1))`, in f64 from the f32
/// `t`, rounded to f32.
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

/// The noise stream of π0.5's expert: its generator starts at `seed ^ NOISE_STREAM`.
pub const NOISE_STREAM: u64 = 0x5049_3035;

impl Pi05Expert {
    fn load(
        device: &Device,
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
        let mut layer_norms = Vec::new();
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
            layer_norms.push([
                dense(&format!("{p}.input_layernorm"))?,
                dense(&format!("{p}.post_attention_layernorm"))?,
            ]);
        }
        let mut final_norm = dense(&format!("{EXPERT}.norm"))?;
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
        prepare(&mut layers, device, Packing::Pack)?;
        prepare(&mut action_in, device, Packing::Pack)?;
        prepare(&mut action_out, device, Packing::Pack)?;
        // The time path runs at load only: its weights are read in place.
        let mut time_in = Linear::load(m, "time_mlp_in", w, w, true)?;
        let mut time_out = Linear::load(m, "time_mlp_out", w, w, true)?;
        prepare(&mut time_in, device, Packing::InPlace)?;
        prepare(&mut time_out, device, Packing::InPlace)?;
        prepare(&mut layer_norms, device, Packing::InPlace)?;
        prepare(&mut final_norm, device, Packing::InPlace)?;
        let robot_dim = cfg
            .action_dim
            .unwrap_or(norm.actions.q01.len())
            .min(model_dim);
        let mut steps = Vec::new();
        let kerr = |what: &'static str| ModelError::kernel(what);
        for t in euler_times(cfg.num_steps) {
            let te = time_embedding(t, w, cfg.min_period, cfg.max_period);
            let mut h = Tensor::zeros(device, &[1, w]).map_err(ModelError::from)?;
            time_in
                .forward(
                    device,
                    View::host(&te, w).map_err(ModelError::from)?,
                    None,
                    h.view_mut(),
                )
                .map_err(kerr("time_mlp_in"))?;
            ops::activate(device, Activation::Silu, h.view_mut()).map_err(kerr("time_mlp_in"))?;
            let mut c = Tensor::zeros(device, &[1, w]).map_err(ModelError::from)?;
            time_out
                .forward(device, h.view(), None, c.view_mut())
                .map_err(kerr("time_mlp_out"))?;
            ops::activate(device, Activation::Silu, c.view_mut()).map_err(kerr("time_mlp_out"))?;
            let modulate = |d: &Linear| -> Result<Tensor, ModelError> {
                let mut o = Tensor::zeros(device, &[3, w])?;
                d.forward(device, c.view(), None, o.view_mut().reshape(1, 3 * w)?)
                    .map_err(kerr("adarms.dense"))?;
                Ok(o)
            };
            let layers = layer_norms
                .iter()
                .map(|[a, b]| Ok([modulate(a)?, modulate(b)?]))
                .collect::<Result<Vec<_>, ModelError>>()?;
            let last = modulate(&final_norm)?;
            steps.push(StepModulation { t, layers, last });
        }
        Ok(Self {
            device: device.clone(),
            size: e,
            layers,
            action_in,
            action_out,
            steps,
            horizon: cfg.chunk_size,
            model_dim,
            robot_dim,
            actions: norm.actions.clone(),
            noise: NoiseSource::new(0, NOISE_STREAM),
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
        self.noise.set_override(noise, self.horizon, self.model_dim)
    }

    /// Standard normal noise from the expert's generator (`ecovla_nn::sampling::noise`).
    pub fn draw_noise(&mut self) -> Vec<f32> {
        self.noise.draw(self.horizon * self.model_dim)
    }

    /// What every Euler step of one prediction shares: the suffix positions' RoPE table
    /// (`n_valid_prefix + 0..H`, the same at every step), the prefix K/V cache packed for
    /// the attention op (once, not at each of the steps), the key mask, the buffers.
    fn suffix_pass(&self, cache: &PrefixCache) -> Result<SuffixPass, ModelError> {
        let (h, w) = (self.horizon, self.size.width);
        let dev = &self.device;
        let positions: Vec<i64> = (0..h as i64).map(|i| cache.n_valid as i64 + i).collect();
        let rope = Rope::new(dev, &positions, self.size.head_dim, ROPE_THETA)
            .map_err(ModelError::kernel("expert.rope"))?;
        let key_valid = (0..cache.layers.len())
            .map(|l| {
                cache.key_valid_at(l).map(|kv| {
                    let mut v = kv.to_vec();
                    v.extend(std::iter::repeat_n(true, h));
                    v
                })
            })
            .collect();
        let prefix_kv = cache
            .layers
            .iter()
            .map(|(k, v)| KvCache::pack(dev, 1, self.size.head_dim, k.view(), v.view()))
            .collect::<Result<_, _>>()
            .map_err(ModelError::kernel("expert.prefix_kv"))?;
        Ok(SuffixPass {
            rope,
            prefix_kv,
            key_valid,
            hs: Tensor::zeros(dev, &[h, w])?,
            normed: Tensor::zeros(dev, &[h, w])?,
            branch: Tensor::zeros(dev, &[h, w])?,
            attn: AttentionWorkspace::default(),
            scratch: Tensor::default(),
        })
    }

    /// The velocity `v(x_t, t)` of step `k`, written to `v` (`H × model_dim`).
    fn velocity(
        &self,
        k: usize,
        x: View<'_>,
        pass: &mut SuffixPass,
        v: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let dev = &self.device;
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
            .forward(dev, x, None, hs.view_mut())
            .map_err(ModelError::kernel("action_in_proj"))?;
        let err = |what: &'static str| ModelError::kernel(format!("expert.{what}"));
        for (l, (layer, [input_norm, post_norm])) in
            self.layers.iter().zip(&step.layers).enumerate()
        {
            let ctx = AttentionContext {
                rope: Some(rope),
                mask: Mask::Full,
                key_valid: key_valid[l].as_deref(),
                prefix_kv: Some(&prefix_kv[l]),
                scale: None,
                received_from: &[],
                whole_sequence: None,
                queries: None,
            };
            let [scale, shift, gate] = modulation(input_norm)?;
            ops::ada_rms_norm(dev, hs.view(), scale, shift, RMS_EPS, normed.view_mut())
                .map_err(err("input_layernorm"))?;
            layer.attn.forward(
                dev,
                normed.view(),
                &ctx,
                BlockPass::Dense,
                attn,
                branch.view_mut(),
            )?;
            ops::gated_residual_add(dev, hs.view_mut(), branch.view(), gate)
                .map_err(err("attn.gate"))?;
            let [scale, shift, gate] = modulation(post_norm)?;
            ops::ada_rms_norm(dev, hs.view(), scale, shift, RMS_EPS, normed.view_mut())
                .map_err(err("post_attention_layernorm"))?;
            layer.mlp.forward(
                dev,
                normed.view(),
                BlockPass::Dense,
                scratch,
                branch.view_mut(),
            )?;
            ops::gated_residual_add(dev, hs.view_mut(), branch.view(), gate)
                .map_err(err("mlp.gate"))?;
        }
        let [scale, shift, _] = modulation(&step.last)?;
        ops::ada_rms_norm(dev, hs.view(), scale, shift, RMS_EPS, normed.view_mut())
            .map_err(err("norm"))?;
        self.action_out
            .forward(dev, normed.view(), None, v)
            .map_err(ModelError::kernel("action_out_proj"))
    }

    /// Integrates from `noise` (t = 1) to t = 0 by LeRobot's Euler steps
    /// (`ecovla_nn::sampling::flow`).
    pub fn sample_with_noise(
        &self,
        cache: &PrefixCache,
        noise: Vec<f32>,
    ) -> Result<Sample, ModelError> {
        let dev = &self.device;
        let mut pass = self.suffix_pass(cache)?;
        let mut x = Tensor::from_f32(vec![self.horizon, self.model_dim], &noise)?.to_device(dev)?;
        let mut velocity0 = vec![0.0f32; noise.len()];
        let mut sampler = EulerSampler::new(self.steps.len())?;
        sampler.sample(dev, &mut x, |k, _t, x, mut v| {
            self.velocity(k, x, &mut pass, v.reborrow())?;
            if k == 0 {
                let host = ViewMut::host(&mut velocity0, self.model_dim)?;
                ops::copy(dev, v.as_view(), host).map_err(ModelError::kernel("velocity"))?;
            }
            Ok(())
        })?;
        Ok(Sample {
            normalized: x.to_f32_vec()?,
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
        let noise = self.noise.next(self.horizon, self.model_dim)?;
        let device = self.device.clone();
        let sample = device.install(|| self.sample_with_noise(cache, noise))?;
        let chunk = self.finish(&sample.normalized);
        self.last = Some(sample);
        Ok(chunk)
    }

    fn flops(&self, cache: &PrefixCache) -> u64 {
        expert_flops(
            &self.size,
            self.horizon,
            |l| cache.tokens_at(l),
            self.model_dim,
            self.steps.len(),
        )
    }

    fn flops_unreduced(&self, cache: &PrefixCache) -> u64 {
        expert_flops(
            &self.size,
            self.horizon,
            |_| cache.tokens,
            self.model_dim,
            self.steps.len(),
        )
    }

    fn reset(&mut self, seed: u64) {
        self.noise.reseed(seed);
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
        self.set_next_noise(noise.to_f32_vec()?)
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

impl Module for Pi05Expert {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.layers.visit(v)?;
        self.action_in.visit(v)?;
        self.action_out.visit(v)
    }
}
