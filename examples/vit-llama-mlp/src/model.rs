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

use ecovla_checkpoint::Checkpoint;
use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::flops::{layer_flops, linear_flops, LayerShape, MlpKind};
use ecovla_core::model::{
    enumerate_blocks, prepare, ActionChunk, ActionExpert, Backbone, BackboneFlops, LlmPass,
    ModelError, ModelSummary, Module, ModuleVisitor, PrunableBlock,
};
use ecovla_core::observation::Observation;
use ecovla_kernels::ops::{self, Activation, Gain, Mask, PatchGrid, Rope};
use ecovla_kernels::{Device, Packing, Role, Tensor, View, Weight};
use ecovla_nn::{
    param, AttentionContext, DecoderLayer, DecoderLayerConfig, LayerWorkspace, Linear,
};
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

/// Loads the backbone and head from a checkpoint directory, prepared for `device`.
pub fn load(dir: &Path, device: &Device) -> Result<(ExampleBackbone, MlpHead), ModelError> {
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
    let mut backbone = ExampleBackbone::load(&ckpt, cfg, device)?;
    let mut head = MlpHead::load(&ckpt, cfg, device)?;
    // Every weight is read in place: the LLM layers are pruned (kept rows gathered per
    // call) and the rest runs once per step.
    prepare(&mut backbone, device, Packing::InPlace)?;
    prepare(&mut head, device, Packing::InPlace)?;
    Ok((backbone, head))
}

/// Vision encoder + LLM.
pub struct ExampleBackbone {
    cfg: ExampleConfig,
    device: Device,
    /// The patch-embedding conv `[V, 3, P, P]` read as `[V, 3P²]`, with its bias.
    patch: Linear,
    pos_embed: Weight,
    encoder: DecoderLayer,
    projector: Linear,
    state_proj: Linear,
    embed_tokens: Weight,
    action_query: Weight,
    layers: Vec<DecoderLayer>,
    final_norm: Weight,
    blocks: Vec<BlockDescriptor>,
    ws: LayerWorkspace,
    description: String,
    /// The demo's temporary directory (its safetensors are memory-mapped).
    _keep: Option<tempfile::TempDir>,
}

/// A preprocessed observation with its visual tokens.
pub struct ExamplePrepared {
    /// `tokens × hidden`: projected visual tokens (what the trigger compares).
    visual: Tensor,
    state: Vec<f32>,
    prompt: Vec<u8>,
}

impl ExamplePrepared {
    fn tokens(&self) -> usize {
        self.visual.view().row_count()
    }
}

/// The LLM's final hidden state at the action-query position (`1 × hidden`).
pub struct ExampleHidden(pub Tensor);

impl ExampleBackbone {
    fn load(ckpt: &Checkpoint, cfg: ExampleConfig, device: &Device) -> Result<Self, ModelError> {
        let (v, d, p) = (cfg.vision_hidden, cfg.hidden, cfg.patch_size);
        let t = cfg.tokens_per_camera();
        ckpt.weight("vision.patch_embed.weight", &[v, 3, p, p])?;
        let patch_w = ckpt
            .get("vision.patch_embed.weight")?
            .reshape(vec![v, 3 * p * p])?;
        let patch = Linear::from_weights(
            param::from_tensor("vision.patch_embed.weight", patch_w, Role::Linear)?,
            Some(param::load(
                ckpt,
                "vision.patch_embed.bias",
                &[v],
                Role::Values,
            )?),
        );
        let enc_cfg = DecoderLayerConfig::llama(
            v,
            cfg.vision_heads,
            cfg.vision_heads,
            cfg.vision_intermediate,
            cfg.rms_eps,
        );
        let llm_cfg =
            DecoderLayerConfig::llama(d, cfg.heads, cfg.heads, cfg.intermediate, cfg.rms_eps);
        let mut layers = (0..cfg.layers)
            .map(|l| DecoderLayer::load(ckpt, &format!("llm.layers.{l}"), l, llm_cfg))
            .collect::<Result<Vec<_>, _>>()?;
        // Only the LLM's layers are listed: the vision encoder's layer is never pruned.
        let blocks = enumerate_blocks(&mut layers)?;
        Ok(Self {
            patch,
            pos_embed: param::load(ckpt, "vision.pos_embed", &[1, t, v], Role::Values)?,
            encoder: DecoderLayer::load(ckpt, "vision.encoder.layers.0", 0, enc_cfg)?,
            projector: Linear::load(ckpt, "projector", d, v, true)?,
            state_proj: Linear::load(ckpt, "state_proj", d, cfg.state_dim, true)?,
            embed_tokens: param::load(ckpt, "llm.embed_tokens.weight", &[256, d], Role::Table)?,
            action_query: param::load(ckpt, "llm.action_query", &[d], Role::Values)?,
            final_norm: param::load(ckpt, "llm.norm.weight", &[d], Role::Values)?,
            layers,
            blocks,
            ws: LayerWorkspace::default(),
            description: format!(
                "example ViT + Llama + MLP head from {}",
                ckpt.path().display()
            ),
            cfg,
            device: device.clone(),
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
        let dev = &self.device;
        let enc_ctx = AttentionContext::new(None, Mask::Full);
        let mut visual = Tensor::zeros(dev, &[cfg.cameras * t, d])?;
        let mut patches = Tensor::zeros(dev, &[t, v])?;
        for (c, img) in obs.images.iter().enumerate() {
            let chw = Self::resize_normalize(img, cfg.image_size);
            let (w, b) = self.patch.weights();
            ops::patch_embed(
                dev,
                View::host(&chw, cfg.image_size)?,
                &grid,
                w,
                b,
                patches.view_mut(),
            )
            .map_err(ModelError::kernel("vision.patch_embed"))?;
            ops::add_values(dev, patches.view_mut(), &self.pos_embed)
                .map_err(ModelError::kernel("vision.pos_embed"))?;
            self.encoder.forward(
                dev,
                &mut patches,
                &enc_ctx,
                &mut LlmPass::Dense,
                &mut self.ws,
            )?;
            self.projector
                .forward(
                    dev,
                    patches.view(),
                    None,
                    visual.rows_mut(c * t..(c + 1) * t)?,
                )
                .map_err(ModelError::kernel("projector"))?;
        }
        let mut prompt = obs.prompt.as_bytes().to_vec();
        prompt.truncate(cfg.max_prompt_bytes);
        Ok(ExamplePrepared {
            visual,
            state: obs.state.clone(),
            prompt,
        })
    }

    fn vision_features<'a>(&self, p: &'a ExamplePrepared) -> View<'a> {
        p.visual.view()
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
        let tokens = p.tokens();
        let s = tokens + 1 + p.prompt.len() + 1;
        let dev = &self.device;
        let err = |w: &'static str| ModelError::kernel(format!("llm.input.{w}"));
        let mut x = Tensor::zeros(dev, &[s, d])?;
        ops::copy(dev, p.visual.view(), x.rows_mut(0..tokens)?).map_err(err("visual"))?;
        let state = View::host(&p.state, self.cfg.state_dim)?;
        self.state_proj
            .forward(dev, state, None, x.rows_mut(tokens..tokens + 1)?)
            .map_err(ModelError::kernel("state_proj"))?;
        let ids: Vec<i64> = p.prompt.iter().map(|&b| b as i64).collect();
        ops::embedding(
            dev,
            &self.embed_tokens,
            &ids,
            None,
            x.rows_mut(tokens + 1..s - 1)?,
        )
        .map_err(err("embed_tokens"))?;
        ops::copy_values(dev, &self.action_query, x.rows_mut(s - 1..s)?)
            .map_err(err("action_query"))?;
        let positions: Vec<i64> = (0..s as i64).collect();
        let rope = Rope::new(dev, &positions, d / self.cfg.heads, self.cfg.rope_theta)
            .map_err(ModelError::kernel("rope"))?;
        let ctx = AttentionContext::new(Some(&rope), Mask::Causal { offset: 0 });
        for layer in &self.layers {
            layer.forward(dev, &mut x, &ctx, &mut pass, &mut self.ws)?;
        }
        let mut out = Tensor::zeros(dev, &[1, d])?;
        ops::rms_norm(
            dev,
            x.rows(s - 1..s)?,
            Gain::Mul(&self.final_norm),
            self.cfg.rms_eps,
            out.view_mut(),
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
        let s = p.tokens() + 1 + p.prompt.len() + 1;
        let kept = |b: &dyn PrunableBlock, all: usize| {
            pattern
                .zip(b.id())
                .and_then(|(p, id)| p.kept(id.index()))
                .map_or(all, <[u32]>::len)
        };
        let llm = linear_flops(1, cfg.state_dim, cfg.hidden)
            + self
                .layers
                .iter()
                .map(|l| {
                    // Causal attention: FLOPs counted over the full key range (an upper
                    // bound, the same for dense and sparse passes).
                    layer_flops(
                        &cfg.llm_shape(),
                        s,
                        s,
                        kept(&l.attn, cfg.heads),
                        kept(&l.mlp, cfg.intermediate),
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
        let mut v = vec![("vision.features".to_string(), p.visual.clone())];
        let ids: Vec<i64> = p.prompt.iter().map(|&b| b as i64).collect();
        if let Ok(t) = Tensor::from_i64(vec![ids.len()], &ids) {
            v.push(("tokens.ids".into(), t));
        }
        if let Ok(t) = out.0.reshape(vec![self.cfg.hidden]) {
            v.push(("llm.hidden_last".into(), t));
        }
        v
    }
}

impl Module for ExampleBackbone {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.patch.visit(v)?;
        self.pos_embed.visit(v)?;
        self.encoder.visit(v)?;
        self.projector.visit(v)?;
        self.state_proj.visit(v)?;
        self.embed_tokens.visit(v)?;
        self.action_query.visit(v)?;
        self.layers.visit(v)?;
        self.final_norm.visit(v)
    }
}

/// `fc2(GELU(fc1(h)))` → normalized actions; `× scale + offset` → robot units.
pub struct MlpHead {
    cfg: ExampleConfig,
    device: Device,
    fc1: Linear,
    fc2: Linear,
    scale: Vec<f32>,
    offset: Vec<f32>,
}

impl MlpHead {
    fn load(ckpt: &Checkpoint, cfg: ExampleConfig, device: &Device) -> Result<Self, ModelError> {
        let out = cfg.horizon * cfg.action_dim;
        Ok(Self {
            fc1: Linear::load(ckpt, "action_head.fc1", cfg.head_hidden, cfg.hidden, true)?,
            fc2: Linear::load(ckpt, "action_head.fc2", out, cfg.head_hidden, true)?,
            // Un-normalization runs on the host, on the actions that came down.
            scale: ckpt
                .get_with_shape("action_stats.scale", &[cfg.action_dim])?
                .to_f32_vec()?,
            offset: ckpt
                .get_with_shape("action_stats.offset", &[cfg.action_dim])?
                .to_f32_vec()?,
            cfg,
            device: device.clone(),
        })
    }
}

impl ActionExpert for MlpHead {
    type Input = ExampleHidden;

    fn predict(&mut self, h: &ExampleHidden) -> Result<ActionChunk, ModelError> {
        let c = &self.cfg;
        let dev = &self.device;
        let mut hidden = Tensor::zeros(dev, &[1, c.head_hidden])?;
        self.fc1
            .forward(dev, h.0.view(), None, hidden.view_mut())
            .map_err(ModelError::kernel("action_head.fc1"))?;
        ops::activate(dev, Activation::GeluErf, hidden.view_mut())
            .map_err(ModelError::kernel("action_head.act"))?;
        let mut out = Tensor::zeros(dev, &[1, c.horizon * c.action_dim])?;
        self.fc2
            .forward(dev, hidden.view(), None, out.view_mut())
            .map_err(ModelError::kernel("action_head.fc2"))?;
        let normalized = out.to_f32_vec()?;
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

impl Module for MlpHead {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.fc1.visit(v)?;
        self.fc2.visit(v)
    }
}
