//! [`OftBackbone`]: one OFT step up to the action head (`docs/architectures.md`, OpenVLA-OFT).
//!
//! `prepare` runs the image processor (per image `[dino 3ch | siglip 3ch]`, images stacked
//! along channels → `6·n_img × 224 × 224`), the fused vision backbone (DINOv2 and SigLIP
//! patch features from block `depth−2`, no final norm, concatenated DINO first), the
//! projector, the prompt tokenizer and the proprio token. `forward` is the LLM pass.
//!
//! The trigger's visual tokens ([`Backbone::vision_features`]) are the fused vision
//! features (`256·n_img × (D_dino + D_siglip)`): the paper's "image token features from the
//! VLA visual encoder", before the projector maps them into the LLM.

use std::sync::Arc;

use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::model::{
    enumerate_blocks, prepare, Backbone, BackboneFlops, LlmPass, ModelError, ModelSummary, Module,
    ModuleVisitor,
};
use ecovla_core::observation::{Observation, RgbImage};
use ecovla_core::tokens::{KeptTokens, PatchFrame, TokenReduction, VisualTokens};
use ecovla_kernels::{Device, Packing, Tensor, View};
use ecovla_nn::openvla::Bounds;
use ecovla_nn::preprocess::PrismaticImageTransform;
use ecovla_nn::vision::prismatic::{PrismaticVision, PrismaticVisionConfig, PrismaticWorkspace};
use ecovla_nn::vision::vit::VitConfig;
use ecovla_nn::LoadError;

use crate::checkpoint::OftCheckpoint;
use crate::config::{detect_platform, PlatformConstants};
use crate::error::OftError;
use crate::head::L1Head;
use crate::llm::{LlmInput, OftHidden, OftLlm};
use crate::prompt::{PromptBuilder, PromptTokens};
use crate::proprio::ProprioProjector;

/// Cameras the Prismatic processor stacks (OFT uses 1–3: LIBERO 2, ALOHA 3).
pub const MAX_IMAGES: usize = 3;

/// A prepared observation: tokens, pixels, vision features, projected patches, proprio.
pub struct OftPrepared {
    pub tokens: PromptTokens,
    pub n_images: usize,
    /// `6·n_img × 224 × 224`, per image `[dino | siglip]`.
    pub pixel_values: Tensor,
    /// Fused features `256·n_img × feature_dim`.
    pub features: Tensor,
    /// Projector output `256·n_img × hidden`.
    pub projected: Tensor,
    /// The normalized proprio (host) and its token (`1 × hidden`), with a proprio projector.
    pub proprio: Option<(Vec<f32>, Tensor)>,
    /// Each image resized to the model input, before normalisation (VLA-Cache).
    pub frames: Vec<Arc<RgbImage>>,
}

impl OftPrepared {
    pub fn vision_tokens(&self) -> usize {
        self.features.view().row_count()
    }
}

/// Resolved facts about the model, for summaries.
#[derive(Debug, Clone, PartialEq)]
pub struct OftFacts {
    pub platform: PlatformConstants,
    pub unnorm_key: String,
    pub dino_width: usize,
    pub siglip_width: usize,
}

/// Vision backbone + projector + proprio token + bidirectional Llama-2.
pub struct OftBackbone {
    device: Device,
    transform: PrismaticImageTransform,
    vision: PrismaticVision,
    /// The towers' scratch, kept across steps.
    vision_ws: PrismaticWorkspace,
    llm: OftLlm,
    prompt: PromptBuilder,
    proprio: Option<ProprioProjector>,
    facts: OftFacts,
    blocks: Vec<BlockDescriptor>,
    head_dims: (usize, usize, usize),
    description: String,
    /// The last instruction and its tokens (instructions rarely change within an episode).
    prompt_cache: Option<(String, PromptTokens)>,
    _keep: Option<tempfile::TempDir>,
}

fn vit_config(ckpt: &OftCheckpoint, id: &str) -> Result<VitConfig, OftError> {
    let file = ckpt.files.config.clone();
    match ckpt.config.timm_args(id) {
        Some(args) => {
            // `act_layer` is what OFT passes from `timm_override_act_layers`: null means
            // timm's default (exact-erf GELU), which is what the ViT block implements.
            let mut args = args.clone();
            if let Some(obj) = args.as_object_mut() {
                match obj.get("act_layer") {
                    Some(serde_json::Value::Null) => {
                        obj.remove("act_layer");
                    }
                    Some(other) => {
                        return Err(LoadError::Key {
                            file,
                            key: format!("timm_model_args.{id}.act_layer"),
                            detail: format!(
                                "{other} (only null, timm's exact-erf GELU, is supported)"
                            ),
                        }
                        .into())
                    }
                    None => {}
                }
            }
            VitConfig::from_timm_args(id, &args).map_err(|e| {
                LoadError::Key {
                    file,
                    key: format!("timm_model_args.{id}"),
                    detail: e.to_string(),
                }
                .into()
            })
        }
        None => VitConfig::from_timm_id(id).ok_or_else(|| {
            LoadError::Key {
                file,
                key: "timm_model_ids".into(),
                detail: format!(
                    "unknown timm model `{id}` (the Prismatic backbone uses \
                 vit_large_patch14_reg4_dinov2 and vit_so400m_patch14_siglip_224; a small tower \
                 needs a `timm_model_args` entry)"
                ),
            }
            .into()
        }),
    }
}

/// Builds the backbone and the head of a checkpoint, prepared for `device`.
pub fn build_model(
    device: &Device,
    ckpt: OftCheckpoint,
    unnorm_key: Option<&str>,
) -> Result<(OftBackbone, L1Head), OftError> {
    let (key, stats) = ckpt.statistics.select(unnorm_key)?;
    let path_hint = ckpt.files.dir.to_string_lossy().into_owned();
    let platform = detect_platform([key.as_str(), path_hint.as_str()]);
    let stats_file = ckpt.statistics.file.clone();
    let action_bounds = Bounds::from_stats(
        &stats.action,
        platform.normalization,
        &stats_file,
        &format!("{key}.action"),
    )?;
    let proprio_bounds = match (&ckpt.proprio_projector, &stats.proprio) {
        (Some(_), Some(p)) => Some(Bounds::from_stats(
            p,
            platform.normalization,
            &stats_file,
            &format!("{key}.proprio"),
        )?),
        (Some(_), None) => {
            return Err(LoadError::Key {
                file: stats_file,
                key: format!("{key}.proprio"),
                detail: "missing, but the checkpoint has a proprio projector".into(),
            }
            .into())
        }
        (None, _) => None,
    };

    let text = ckpt.config.text_config.clone();
    let mut llm = OftLlm::load(&ckpt.model, &text)?;
    let mut head = L1Head::load(
        device,
        &ckpt.action_head,
        text.hidden_size,
        platform.num_actions_chunk,
        action_bounds,
    )?;
    let proprio = match (&ckpt.proprio_projector, proprio_bounds) {
        (Some(p), Some(b)) => Some(ProprioProjector::load(p, text.hidden_size, b)?),
        _ => None,
    };

    let ids = &ckpt.config.timm_model_ids;
    let dino = vit_config(&ckpt, &ids[0])?;
    let siglip = vit_config(&ckpt, &ids[1])?;
    let (dino_width, siglip_width) = (dino.embed_dim, siglip.embed_dim);
    let vision_cfg = PrismaticVisionConfig {
        dino,
        siglip,
        llm_hidden: text.hidden_size,
    };
    vision_cfg.validate().map_err(|e| LoadError::Key {
        file: ckpt.files.config.clone(),
        key: "timm_model_args".into(),
        detail: e.to_string(),
    })?;
    let vision = PrismaticVision::load(&ckpt.model, vision_cfg)?;
    // Every layer here is prunable or runs once per step: read the weights in place.
    let blocks = enumerate_blocks(&mut llm)?;
    let transform =
        PrismaticImageTransform::from_preprocessor_config(&ckpt.preprocessor).map_err(|e| {
            LoadError::Json {
                file: ckpt.files.preprocessor.clone(),
                detail: e.to_string(),
            }
        })?;
    let prompt = PromptBuilder::new(ckpt.tokenizer, &ckpt.files.tokenizer, head.action_tokens())?;
    let shape = head.shape();
    let description = format!(
        "OpenVLA-OFT ({}): DINOv2 {} + SigLIP {} fused vision, Llama-2 {}×{} bidirectional, L1 MLPResNet head, chunk {}×{}, unnorm_key {}",
        ckpt.files.dir.display(),
        dino_width,
        siglip_width,
        text.num_hidden_layers,
        text.hidden_size,
        shape.chunk,
        shape.action_dim,
        key
    );
    let mut backbone = OftBackbone {
        device: device.clone(),
        transform,
        vision,
        vision_ws: PrismaticWorkspace::default(),
        llm,
        prompt,
        proprio,
        facts: OftFacts {
            platform,
            unnorm_key: key,
            dino_width,
            siglip_width,
        },
        blocks,
        head_dims: (shape.chunk, shape.action_dim, shape.hidden),
        description,
        prompt_cache: None,
        _keep: ckpt._keep,
    };
    // The parts `OftBackbone::visit` visits. The towers, the projectors and the head always
    // run dense: packed where that takes no more memory (the head's M = 8 rows per call
    // would otherwise pack all of its weights every step for 8 rows each). The LLM is
    // pruned (kept rows gathered per call): in place.
    prepare(&mut backbone.vision, device, Packing::PackIfNoLarger)?;
    prepare(&mut backbone.proprio, device, Packing::PackIfNoLarger)?;
    prepare(&mut backbone.llm, device, Packing::InPlace)?;
    prepare(&mut head, device, Packing::PackIfNoLarger)?;
    Ok((backbone, head))
}

impl OftBackbone {
    /// FLOPs of a step's vision and LLM pass (see [`OftLlm::flops`]).
    fn pass_flops(
        &self,
        p: &OftPrepared,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
        collecting: bool,
    ) -> BackboneFlops {
        let input = llm_input(p);
        let (seq, read) = (input.seq_len(), input.read_positions());
        let proprio = self.proprio.as_ref().map_or(0, |x| x.flops());
        BackboneFlops {
            vision: self.vision.flops(p.n_images),
            llm: self.llm.flops(seq, pattern, kept, read, collecting) + proprio,
        }
    }

    pub fn facts(&self) -> &OftFacts {
        &self.facts
    }

    pub fn llm(&self) -> &OftLlm {
        &self.llm
    }

    pub fn prompt(&self) -> &PromptBuilder {
        &self.prompt
    }

    pub(crate) fn set_description(&mut self, d: String) {
        self.description = d;
    }

    fn tokens(&mut self, instruction: &str) -> Result<PromptTokens, OftError> {
        if let Some((p, t)) = &self.prompt_cache {
            if p == instruction {
                return Ok(t.clone());
            }
        }
        let t = self.prompt.tokens(instruction)?;
        self.prompt_cache = Some((instruction.to_string(), t.clone()));
        Ok(t)
    }
}

impl Backbone for OftBackbone {
    type Prepared = OftPrepared;
    type Output = OftHidden;

    fn prepare(&mut self, obs: &Observation) -> Result<OftPrepared, ModelError> {
        let n = obs.images.len();
        if n == 0 || n > MAX_IMAGES {
            return Err(ModelError::Input {
                what: "observation images".into(),
                expected: format!("1 to {MAX_IMAGES} images (third-person first, then wrist)"),
                found: n.to_string(),
            });
        }
        obs.check_images(false)?;
        let tokens = self.tokens(&obs.prompt)?;
        let mut pixels = Vec::new();
        let frames = self
            .transform
            .apply_all_keeping_frames(&obs.images, &mut pixels)
            .into_iter()
            .map(Arc::new)
            .collect();
        let size = self.transform.size;
        let pixel_values = Tensor::from_vec(vec![6 * n, size, size], pixels)?;
        let (mut features, mut projected) = (Tensor::default(), Tensor::default());
        let (vision, ws, device) = (&self.vision, &mut self.vision_ws, &self.device);
        device.install(|| {
            vision.forward(device, &pixel_values, n, ws, &mut features, &mut projected)
        })?;
        let proprio = match &self.proprio {
            Some(p) => {
                let normalized = p.normalize(&obs.state)?;
                let token = p.forward(device, &normalized)?;
                Some((normalized, token))
            }
            None => None,
        };
        Ok(OftPrepared {
            tokens,
            n_images: n,
            pixel_values,
            features,
            projected,
            proprio,
            frames,
        })
    }

    fn vision_features<'a>(&self, p: &'a OftPrepared) -> View<'a> {
        p.features.view()
    }

    fn prunable_blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn forward(&mut self, p: &OftPrepared, pass: LlmPass<'_>) -> Result<OftHidden, ModelError> {
        self.forward_tokens(p, pass, &mut TokenReduction::none())
    }

    fn flops(&self, p: &OftPrepared, pattern: Option<&PruningPattern>) -> BackboneFlops {
        self.flops_tokens(p, pattern, None)
    }

    fn reduces_tokens(&self) -> bool {
        true
    }

    fn reuses_tokens(&self) -> bool {
        true
    }

    fn visual_tokens(&self, p: &OftPrepared) -> Result<VisualTokens, ModelError> {
        let input = llm_input(p);
        let patch = self.vision.config().dino.patch_size;
        let frames = p
            .frames
            .iter()
            .map(|image| PatchFrame {
                image: Arc::clone(image),
                patch,
            })
            .collect();
        input
            .visual_tokens(self.vision.patches_per_image())?
            .with_text(input.text_positions())
            .with_frames(frames)
    }

    fn forward_tokens(
        &mut self,
        p: &OftPrepared,
        pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
    ) -> Result<OftHidden, ModelError> {
        let input = llm_input(p);
        let (llm, device) = (&mut self.llm, &self.device);
        device.install(|| llm.forward(device, &input, pass, tokens))
    }

    fn flops_tokens(
        &self,
        p: &OftPrepared,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
    ) -> BackboneFlops {
        self.pass_flops(p, pattern, kept, false)
    }

    fn flops_collecting(&self, p: &OftPrepared, kept: Option<&KeptTokens>) -> BackboneFlops {
        self.pass_flops(p, None, kept, true)
    }

    fn summary(&self) -> ModelSummary {
        let s = self.llm.shape();
        let (chunk, action_dim, head_hidden) = self.head_dims;
        let blocks = &self.blocks;
        ModelSummary {
            adapter: crate::ADAPTER_NAME.into(),
            description: self.description.clone(),
            dims: vec![
                ("dino_width".into(), self.facts.dino_width),
                ("siglip_width".into(), self.facts.siglip_width),
                ("patches_per_image".into(), self.vision.patches_per_image()),
                ("hidden".into(), s.hidden),
                ("layers".into(), s.layers),
                ("heads".into(), s.heads),
                ("kv_heads".into(), s.kv_heads),
                ("head_dim".into(), s.head_dim),
                ("intermediate".into(), s.intermediate),
                ("vocab_rows".into(), s.vocab_rows),
                (
                    "proprio_dim".into(),
                    self.proprio.as_ref().map_or(0, |p| p.proprio_dim()),
                ),
                ("chunk".into(), chunk),
                ("action_dim".into(), action_dim),
                ("head_hidden".into(), head_hidden),
            ],
            prunable_blocks: blocks.len(),
            prunable_groups: blocks.iter().map(|b| b.structure.groups()).sum(),
        }
    }

    fn intermediates(&self, p: &OftPrepared, out: &OftHidden) -> Vec<(String, Tensor)> {
        let mut v = Vec::new();
        let mut push = |name: &str, t: Result<Tensor, _>| {
            if let Ok(t) = t {
                v.push((name.to_string(), t));
            }
        };
        // `tokens.ids`: BOS, the prompt and `▁` (the tokenizer's part); `tokens.sequence`:
        // with the action placeholders and STOP, as the LLM sees them.
        let prompt_ids = &p.tokens.ids[..=p.tokens.prompt_len];
        push(
            "tokens.ids",
            Tensor::from_i64(vec![prompt_ids.len()], prompt_ids),
        );
        push(
            "tokens.sequence",
            Tensor::from_i64(vec![p.tokens.ids.len()], &p.tokens.ids),
        );
        push("pixel_values", Ok(p.pixel_values.clone()));
        push("vision.features", Ok(p.features.clone()));
        push("projector.out", Ok(p.projected.clone()));
        if let Some((normalized, token)) = &p.proprio {
            push(
                "proprio.normalized",
                Tensor::from_f32(vec![normalized.len()], normalized),
            );
            push("proprio.token", token.reshape(vec![token.numel()]));
        }
        push("llm.hidden_last", Ok(out.last.clone()));
        // The sequence positions `[first, end)` of its rows: the only ones the last layer
        // computes.
        let rows = &out.positions;
        push(
            "llm.hidden_last.rows",
            Tensor::from_i64(vec![2], &[rows.start as i64, rows.end as i64]),
        );
        v
    }
}

/// The LLM input of a prepared step.
fn llm_input(p: &OftPrepared) -> LlmInput<'_> {
    LlmInput {
        ids: &p.tokens.ids,
        action_range: p.tokens.action_range(),
        prompt_len: p.tokens.prompt_len,
        patches: p.projected.view(),
        proprio: p.proprio.as_ref().map(|(_, t)| t.view()),
    }
}

impl Module for OftBackbone {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.vision.visit(v)?;
        self.proprio.visit(v)?;
        self.llm.visit(v)
    }
}
