//! The model: [`ExampleBackbone`] (vision encoder + LLM, implements [`Backbone`]) and
//! [`MlpHead`] (implements [`ActionExpert`]).
//!
//! A checkpoint is a directory with `config.json` ([`ExampleConfig`]) and
//! `model.safetensors` whose tensor names follow the Hugging Face convention of the module
//! tree (`llm.layers.0.self_attn.q_proj.weight`, …), so the code that loads a module pushes
//! the same prefixes the file uses:
//!
//! | tensor | shape |
//! | --- | --- |
//! | `vision.patch_embed.weight`, `.bias` | `[V, 3, P, P]`, `[V]` |
//! | `vision.pos_embed` | `[1, T, V]` (`T = (image_size / P)²`) |
//! | `vision.encoder.layers.0.*` | a Llama-style block of width `V` (bidirectional) |
//! | `projector.weight`, `.bias` | `[D, V]`, `[D]` |
//! | `state_proj.weight`, `.bias` | `[D, state_dim]`, `[D]` |
//! | `llm.embed_tokens.weight` | `[256, D]` (byte-level prompt tokens) |
//! | `llm.action_query` | `[D]` |
//! | `llm.layers.{l}.*` | Llama decoder layers of width `D` |
//! | `llm.norm.weight` | `[D]` |
//! | `action_head.fc1.weight`, `.bias` | `[head_hidden, D]`, `[head_hidden]` |
//! | `action_head.fc2.weight`, `.bias` | `[horizon · action_dim, head_hidden]`, `[…]` |
//! | `action_stats.scale`, `action_stats.offset` | `[action_dim]` (un-normalization) |

use std::path::Path;
use std::sync::Arc;

use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::{
    ActionChunk, ActionExpert, Backbone, BackboneFlops, BlockPass, FeatureView, LlmPass,
    ModelError, ModelSummary, PrunableBlock,
};
use ecovla_core::observation::Observation;
use ecovla_kernels::cpu::activation::{activate, Activation};
use ecovla_kernels::cpu::attention::Mask;
use ecovla_kernels::cpu::norm::{rms_norm, RmsWeight};
use ecovla_kernels::cpu::patch_embed::{patch_embed, PatchGrid};
use ecovla_kernels::cpu::rope::RopeTable;
use ecovla_kernels::cpu::Cpu;
use ecovla_kernels::tensor::Tensor;
use ecovla_kernels::MatRef;
use ecovla_nn::{AttentionContext, DecoderLayer, DecoderLayerConfig, LayerWorkspace, Linear};
use serde::{Deserialize, Serialize};

/// `config.json` of a checkpoint (mirrors the file; unknown keys are errors).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExampleConfig {
    pub cameras: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub vision_hidden: usize,
    pub vision_heads: usize,
    pub vision_intermediate: usize,
    pub hidden: usize,
    pub heads: usize,
    pub intermediate: usize,
    pub layers: usize,
    pub state_dim: usize,
    pub head_hidden: usize,
    pub horizon: usize,
    pub action_dim: usize,
    /// Prompt bytes beyond this are dropped.
    pub max_prompt_bytes: usize,
    pub rms_eps: f32,
    pub rope_theta: f32,
}

impl ExampleConfig {
    fn tokens_per_camera(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }

    fn llm_shape(&self) -> LayerShape {
        LayerShape {
            hidden: self.hidden,
            heads: self.heads,
            kv_heads: self.heads,
            head_dim: self.hidden / self.heads,
            intermediate: self.intermediate,
            mlp: MlpKind::Gated,
            rope: true,
        }
    }

    fn vision_shape(&self) -> LayerShape {
        LayerShape {
            hidden: self.vision_hidden,
            heads: self.vision_heads,
            kv_heads: self.vision_heads,
            head_dim: self.vision_hidden / self.vision_heads,
            intermediate: self.vision_intermediate,
            mlp: MlpKind::Gated,
            rope: false,
        }
    }
}

fn input_error(what: &str, expected: impl ToString, found: impl ToString) -> ModelError {
    ModelError::Input {
        what: what.into(),
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

/// Loads the backbone and head from a checkpoint directory.
pub fn load(dir: &Path, cpu: Arc<Cpu>) -> Result<(ExampleBackbone, MlpHead), ModelError> {
    // Opening the weights first gives the checkpoint loader's error (naming the path) for
    // a missing or empty directory.
    let ckpt = Checkpoint::open(dir)?;
    let cfg_path = dir.join("config.json");
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
        input_error(
            "model.path",
            format!("{} (readable)", cfg_path.display()),
            e,
        )
    })?;
    let cfg: ExampleConfig = serde_json::from_str(&text).map_err(|e| {
        input_error(
            "config.json",
            "an ExampleConfig",
            format!("{}: {e}", cfg_path.display()),
        )
    })?;
    if cfg.patch_size == 0 || !cfg.image_size.is_multiple_of(cfg.patch_size) || cfg.heads == 0 {
        return Err(input_error(
            "config.json",
            "image_size a multiple of patch_size, heads ≥ 1",
            format!("{cfg:?}"),
        ));
    }
    let backbone = ExampleBackbone::load(&ckpt, cfg, cpu.clone())?;
    let head = MlpHead::load(&ckpt, cfg, cpu)?;
    Ok((backbone, head))
}

/// Vision encoder + LLM.
pub struct ExampleBackbone {
    cfg: ExampleConfig,
    cpu: Arc<Cpu>,
    patch_weight: Tensor,
    patch_bias: Vec<f32>,
    pos_embed: Vec<f32>,
    encoder: DecoderLayer,
    projector: Linear,
    state_proj: Linear,
    embed_tokens: Vec<f32>,
    action_query: Vec<f32>,
    layers: Vec<DecoderLayer>,
    final_norm: Tensor,
    blocks: Vec<BlockDescriptor>,
    ws: LayerWorkspace,
    description: String,
    /// The demo's temporary directory (its safetensors are memory-mapped).
    _keep: Option<tempfile::TempDir>,
}

/// A preprocessed observation with its visual tokens.
pub struct ExamplePrepared {
    /// `tokens × hidden`: projected visual tokens (what the trigger compares).
    visual: Vec<f32>,
    tokens: usize,
    state: Vec<f32>,
    prompt: Vec<u8>,
}

/// The LLM's final hidden state at the action-query position.
pub struct ExampleHidden(pub Vec<f32>);

impl ExampleBackbone {
    fn load(ckpt: &Checkpoint, cfg: ExampleConfig, cpu: Arc<Cpu>) -> Result<Self, CheckpointError> {
        let (v, d, p) = (cfg.vision_hidden, cfg.hidden, cfg.patch_size);
        let t = cfg.tokens_per_camera();
        ckpt.weight("vision.patch_embed.weight", &[v, 3, p, p])?;
        let enc_cfg = DecoderLayerConfig::llama(
            v,
            cfg.vision_heads,
            cfg.vision_heads,
            cfg.vision_intermediate,
            cfg.rms_eps,
        );
        let llm_cfg =
            DecoderLayerConfig::llama(d, cfg.heads, cfg.heads, cfg.intermediate, cfg.rms_eps);
        let layers = (0..cfg.layers)
            .map(|l| DecoderLayer::load(ckpt, &format!("llm.layers.{l}"), l, llm_cfg))
            .collect::<Result<Vec<_>, _>>()?;
        let blocks = layers
            .iter()
            .flat_map(|l| [l.attn.descriptor().clone(), l.mlp.descriptor().clone()])
            .collect();
        ckpt.weight("llm.norm.weight", &[d])?;
        Ok(Self {
            patch_weight: ckpt.get("vision.patch_embed.weight")?.clone(),
            patch_bias: ckpt
                .get_with_shape("vision.patch_embed.bias", &[v])?
                .to_f32_vec(),
            pos_embed: ckpt
                .get_with_shape("vision.pos_embed", &[1, t, v])?
                .to_f32_vec(),
            encoder: DecoderLayer::load(ckpt, "vision.encoder.layers.0", 0, enc_cfg)?,
            projector: Linear::load(ckpt, "projector", d, v, true)?,
            state_proj: Linear::load(ckpt, "state_proj", d, cfg.state_dim, true)?,
            embed_tokens: ckpt
                .get_with_shape("llm.embed_tokens.weight", &[256, d])?
                .to_f32_vec(),
            action_query: ckpt.get_with_shape("llm.action_query", &[d])?.to_f32_vec(),
            final_norm: ckpt.get("llm.norm.weight")?.clone(),
            layers,
            blocks,
            ws: LayerWorkspace::default(),
            description: format!(
                "example ViT + Llama + MLP head from {}",
                ckpt.path().display()
            ),
            cfg,
            cpu,
            _keep: None,
        })
    }

    /// Keeps the demo's temporary directory alive as long as the model.
    pub(crate) fn keep_alive(&mut self, dir: tempfile::TempDir) {
        self.description = "example ViT + Llama + MLP head, built-in random-weight demo".into();
        self._keep = Some(dir);
    }

    pub fn config(&self) -> &ExampleConfig {
        &self.cfg
    }

    /// Box-resizes an HWC u8 image to `size × size` and maps it to CHW in [-1, 1].
    fn resize_normalize(img: &ecovla_core::observation::RgbImage, size: usize) -> Vec<f32> {
        let mut chw = vec![0.0f32; 3 * size * size];
        let span = |o: usize, n: usize| {
            let a = o * n / size;
            let b = ((o + 1) * n / size).max(a + 1).min(n);
            a..b
        };
        for y in 0..size {
            let ys = span(y, img.height);
            for x in 0..size {
                let xs = span(x, img.width);
                let mut acc = [0.0f32; 3];
                for sy in ys.clone() {
                    for sx in xs.clone() {
                        let px = img.pixel(sx, sy);
                        for c in 0..3 {
                            acc[c] += px[c] as f32;
                        }
                    }
                }
                let n = (ys.len() * xs.len()) as f32;
                for c in 0..3 {
                    chw[c * size * size + y * size + x] = acc[c] / n / 127.5 - 1.0;
                }
            }
        }
        chw
    }
}

impl Backbone for ExampleBackbone {
    type Prepared = ExamplePrepared;
    type Output = ExampleHidden;

    fn prepare(&mut self, obs: &Observation) -> Result<ExamplePrepared, ModelError> {
        if obs.prompt == crate::PANIC_PROMPT {
            panic!("deliberate panic: the prompt is PANIC_PROMPT (the plugin tests' fault-injection hook)");
        }
        let cfg = self.cfg;
        if obs.images.len() != cfg.cameras {
            return Err(input_error(
                "observation.images",
                format!("{} cameras", cfg.cameras),
                obs.images.len(),
            ));
        }
        obs.check_images(false)?;
        if obs.state.len() != cfg.state_dim {
            return Err(input_error(
                "observation.state",
                format!("{} values", cfg.state_dim),
                obs.state.len(),
            ));
        }
        let (v, d, t) = (cfg.vision_hidden, cfg.hidden, cfg.tokens_per_camera());
        let grid = PatchGrid {
            channels: 3,
            height: cfg.image_size,
            width: cfg.image_size,
            patch: cfg.patch_size,
        };
        let weight = MatRef {
            data: self
                .patch_weight
                .weight_view()
                .map_err(|e| input_error("vision.patch_embed.weight", "a float tensor", e))?,
            rows: v,
            cols: 3 * cfg.patch_size * cfg.patch_size,
        };
        let enc_ctx = AttentionContext::new(None, Mask::Full);
        let mut visual = vec![0.0f32; cfg.cameras * t * d];
        let mut patches = vec![0.0f32; t * v];
        for (c, img) in obs.images.iter().enumerate() {
            let chw = Self::resize_normalize(img, cfg.image_size);
            let bias = ecovla_kernels::WeightView::from_f32(&self.patch_bias);
            patch_embed(&self.cpu, &chw, &grid, weight, Some(bias), &mut patches)
                .map_err(ModelError::kernel("vision.patch_embed"))?;
            for (x, p) in patches.iter_mut().zip(&self.pos_embed) {
                *x += p;
            }
            self.encoder.forward(
                &self.cpu,
                &mut patches,
                t,
                &enc_ctx,
                BlockPass::Dense,
                BlockPass::Dense,
                &mut self.ws,
            )?;
            self.projector
                .forward(
                    &self.cpu,
                    &patches,
                    t,
                    None,
                    &mut visual[c * t * d..(c + 1) * t * d],
                )
                .map_err(ModelError::kernel("projector"))?;
        }
        let mut prompt = obs.prompt.as_bytes().to_vec();
        prompt.truncate(cfg.max_prompt_bytes);
        Ok(ExamplePrepared {
            tokens: cfg.cameras * t,
            visual,
            state: obs.state.clone(),
            prompt,
        })
    }

    fn vision_features<'a>(&self, p: &'a ExamplePrepared) -> FeatureView<'a> {
        FeatureView {
            data: &p.visual,
            tokens: p.tokens,
            dim: self.cfg.hidden,
        }
    }

    fn prunable_blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn forward(
        &mut self,
        p: &ExamplePrepared,
        mut pass: LlmPass<'_>,
    ) -> Result<ExampleHidden, ModelError> {
        let d = self.cfg.hidden;
        let s = p.tokens + 1 + p.prompt.len() + 1;
        let mut x = Vec::with_capacity(s * d);
        x.extend_from_slice(&p.visual);
        x.resize((p.tokens + 1) * d, 0.0);
        self.state_proj
            .forward(&self.cpu, &p.state, 1, None, &mut x[p.tokens * d..])
            .map_err(ModelError::kernel("state_proj"))?;
        for &b in &p.prompt {
            x.extend_from_slice(&self.embed_tokens[b as usize * d..(b as usize + 1) * d]);
        }
        x.extend_from_slice(&self.action_query);
        let positions: Vec<i64> = (0..s as i64).collect();
        let rope = RopeTable::new(&positions, d / self.cfg.heads, self.cfg.rope_theta)
            .map_err(ModelError::kernel("rope"))?;
        let ctx = AttentionContext::new(Some(&rope), Mask::Causal { offset: 0 });
        for (l, layer) in self.layers.iter().enumerate() {
            let (attn, mlp) = pass.layer(2 * l);
            layer.forward(&self.cpu, &mut x, s, &ctx, attn, mlp, &mut self.ws)?;
        }
        let last = &x[(s - 1) * d..];
        let mut out = vec![0.0f32; d];
        let w = self
            .final_norm
            .weight_view()
            .map_err(|e| input_error("llm.norm.weight", "a float tensor", e))?;
        rms_norm(
            &self.cpu,
            last,
            d,
            RmsWeight::Mul(w),
            self.cfg.rms_eps,
            &mut out,
        )
        .map_err(ModelError::kernel("llm.norm"))?;
        Ok(ExampleHidden(out))
    }

    fn flops(&self, p: &ExamplePrepared, pattern: Option<&PruningPattern>) -> BackboneFlops {
        let cfg = &self.cfg;
        let t = cfg.tokens_per_camera();
        let per_camera = linear_flops(t, 3 * cfg.patch_size * cfg.patch_size, cfg.vision_hidden)
            + layer_flops(
                &cfg.vision_shape(),
                t,
                t,
                cfg.vision_heads,
                cfg.vision_intermediate,
            )
            + linear_flops(t, cfg.vision_hidden, cfg.hidden);
        let s = p.tokens + 1 + p.prompt.len() + 1;
        let kept = |b: usize, all: usize| pattern.and_then(|p| p.kept(b)).map_or(all, <[u32]>::len);
        let llm = linear_flops(1, cfg.state_dim, cfg.hidden)
            + (0..cfg.layers)
                .map(|l| {
                    // Causal attention: FLOPs counted over the full key range (an upper
                    // bound, the same for dense and sparse passes).
                    layer_flops(
                        &cfg.llm_shape(),
                        s,
                        s,
                        kept(2 * l, cfg.heads),
                        kept(2 * l + 1, cfg.intermediate),
                    )
                })
                .sum::<u64>();
        BackboneFlops {
            vision: per_camera * cfg.cameras as u64,
            llm,
        }
    }

    fn summary(&self) -> ModelSummary {
        let c = &self.cfg;
        ModelSummary {
            adapter: crate::ADAPTER_NAME.into(),
            description: self.description.clone(),
            dims: vec![
                ("cameras".into(), c.cameras),
                ("image_size".into(), c.image_size),
                ("vision_hidden".into(), c.vision_hidden),
                ("hidden".into(), c.hidden),
                ("layers".into(), c.layers),
                ("heads".into(), c.heads),
                ("intermediate".into(), c.intermediate),
                ("horizon".into(), c.horizon),
                ("action_dim".into(), c.action_dim),
            ],
            prunable_blocks: self.blocks.len(),
            prunable_groups: self.blocks.iter().map(|b| b.structure.groups()).sum(),
        }
    }

    fn intermediates(&self, p: &ExamplePrepared, out: &ExampleHidden) -> Vec<(String, Tensor)> {
        let d = self.cfg.hidden;
        let mut v = Vec::new();
        if let Ok(t) = Tensor::from_f32(vec![p.tokens, d], &p.visual) {
            v.push(("vision.features".into(), t));
        }
        let ids: Vec<i64> = p.prompt.iter().map(|&b| b as i64).collect();
        if let Ok(t) = Tensor::from_i64(vec![ids.len()], &ids) {
            v.push(("tokens.ids".into(), t));
        }
        if let Ok(t) = Tensor::from_f32(vec![d], &out.0) {
            v.push(("llm.hidden_last".into(), t));
        }
        v
    }
}

/// `fc2(GELU(fc1(h)))` → normalized actions; `× scale + offset` → robot units.
pub struct MlpHead {
    cfg: ExampleConfig,
    cpu: Arc<Cpu>,
    fc1: Linear,
    fc2: Linear,
    scale: Vec<f32>,
    offset: Vec<f32>,
}

impl MlpHead {
    fn load(ckpt: &Checkpoint, cfg: ExampleConfig, cpu: Arc<Cpu>) -> Result<Self, CheckpointError> {
        let out = cfg.horizon * cfg.action_dim;
        Ok(Self {
            fc1: Linear::load(ckpt, "action_head.fc1", cfg.head_hidden, cfg.hidden, true)?,
            fc2: Linear::load(ckpt, "action_head.fc2", out, cfg.head_hidden, true)?,
            scale: ckpt
                .get_with_shape("action_stats.scale", &[cfg.action_dim])?
                .to_f32_vec(),
            offset: ckpt
                .get_with_shape("action_stats.offset", &[cfg.action_dim])?
                .to_f32_vec(),
            cfg,
            cpu,
        })
    }
}

impl ActionExpert for MlpHead {
    type Input = ExampleHidden;

    fn predict(&mut self, h: &ExampleHidden) -> Result<ActionChunk, ModelError> {
        let c = &self.cfg;
        let mut hidden = vec![0.0f32; c.head_hidden];
        self.fc1
            .forward(&self.cpu, &h.0, 1, None, &mut hidden)
            .map_err(ModelError::kernel("action_head.fc1"))?;
        activate(&self.cpu, Activation::GeluErf, &mut hidden);
        let mut normalized = vec![0.0f32; c.horizon * c.action_dim];
        self.fc2
            .forward(&self.cpu, &hidden, 1, None, &mut normalized)
            .map_err(ModelError::kernel("action_head.fc2"))?;
        let actions = normalized
            .chunks_exact(c.action_dim)
            .flat_map(|a| {
                a.iter()
                    .zip(&self.scale)
                    .zip(&self.offset)
                    .map(|((x, s), o)| x * s + o)
            })
            .collect();
        Ok(ActionChunk {
            horizon: c.horizon,
            dim: c.action_dim,
            actions,
            normalized,
        })
    }

    fn flops(&self, _: &ExampleHidden) -> u64 {
        let c = &self.cfg;
        linear_flops(1, c.hidden, c.head_hidden)
            + linear_flops(1, c.head_hidden, c.horizon * c.action_dim)
    }

    /// One-shot head: nothing to re-seed.
    fn reset(&mut self, _seed: u64) {}
}
