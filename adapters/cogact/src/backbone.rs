//! [`CogactBackbone`]: one CogACT step up to the cognition feature
//! (`microsoft/CogACT: vla/cogactvla.py`, `predict_action`; `docs/architectures.md`, CogACT):
//!
//! ```text
//! image   Resize((224, 224), bicubic) — squashes, no aspect kept — to-tensor, normalized
//!         twice (DINO ImageNet mean/std, SigLIP 0.5/0.5, full precision) → [dino 3 | siglip 3]
//! vision  DINOv2 + SigLIP block depth−2 patch features, DINO first → 256 × (D_dino + D_siglip)
//!         → projector 0/2/4 (GELU MLP) → 256 × hidden
//! prompt  "In: What action should the robot take to {instruction.lower()}?\nOut:"
//!         → [BOS, t1 … tn] + [▁, </s>]   (29871, 2 in Llama-2; `</s>` is the cognition token)
//! input   [BOS_emb, 256 patches, t1 … tn, ▁, </s>]    positions 0..S−1, CAUSAL attention
//! output  hidden_states[-1] (after the final RMSNorm); the cognition feature is its last row
//! ```
//!
//! The trigger's visual tokens ([`Backbone::vision_features`]) are the fused vision features,
//! before the projector (as for OpenVLA-OFT).

use std::sync::Arc;

use ecovla_core::eap::{BlockDescriptor, PruningPattern};
use ecovla_core::model::{
    enumerate_blocks, prepare, Backbone, BackboneFlops, LlmPass, ModelError, ModelSummary, Module,
    ModuleVisitor,
};
use ecovla_core::observation::{Observation, RgbImage};
use ecovla_core::tokens::{KeptTokens, PatchFrame, TokenReduction, VisualTokens};
use ecovla_kernels::{ops, Device, Packing, Tensor, View};
use ecovla_nn::openvla::PrismaticPrompt;
use ecovla_nn::preprocess::PrismaticImageTransform;
use ecovla_nn::vision::prismatic::{PrismaticVision, PrismaticVisionConfig, PrismaticWorkspace};
use ecovla_nn::vision::vit::VitConfig;
use ecovla_nn::{Attention, Llama, LoadError};

use crate::checkpoint::{CogactCheckpoint, LLM_PREFIX, PROJECTOR_PREFIX};
use crate::config::{DINO_ID, SIGLIP_ID};
use crate::error::CogactError;
use crate::expert::CogactHidden;

/// The cognition token (Llama-2's `</s>`, id 2).
pub const COGNITION_TOKEN: &str = "</s>";

/// A prepared observation: tokens, pixels, vision features, projected patches.
pub struct CogactPrepared {
    /// `[BOS, t1 … tn, ▁, </s>]`.
    pub ids: Vec<i64>,
    /// The image resized to the model input, before normalisation (VLA-Cache).
    pub frame: Arc<RgbImage>,
    /// `6 × 224 × 224`: `[dino | siglip]`.
    pub pixel_values: Tensor,
    /// Fused features `256 × (D_dino + D_siglip)`.
    pub features: Tensor,
    /// Projector output `256 × hidden`.
    pub projected: Tensor,
}

impl CogactPrepared {
    /// The LLM's sequence length.
    pub fn seq_len(&self) -> usize {
        self.ids.len() + self.projected.view().row_count()
    }

    /// The cognition position (the last): the one row of the last layer the expert reads.
    pub fn cognition(&self) -> std::ops::Range<usize> {
        self.seq_len() - 1..self.seq_len()
    }
}

/// Vision backbone + projector + causal Llama-2.
pub struct CogactBackbone {
    device: Device,
    transform: PrismaticImageTransform,
    vision: PrismaticVision,
    /// The towers' scratch, kept across steps.
    vision_ws: PrismaticWorkspace,
    llm: Llama,
    prompt: PrismaticPrompt,
    cognition_id: i64,
    blocks: Vec<BlockDescriptor>,
    widths: (usize, usize),
    description: String,
    /// The action model's dimensions, for the summary.
    expert_dims: Vec<(String, usize)>,
    /// The assembled input and residual stream.
    x: Tensor,
    prompt_cache: Option<(String, Vec<i64>)>,
}

/// One tower's configuration: the `timm_model_args` extension (`act_layer: null` is timm's
/// exact GELU, as `VitConfig::from_timm_args` reads it), else the real id's sizes.
fn vit_config(ckpt: &CogactCheckpoint, id: &str) -> Result<VitConfig, CogactError> {
    match ckpt.config.timm_args(id) {
        Some(args) => VitConfig::from_timm_args(id, args).map_err(|e| {
            LoadError::Key {
                file: ckpt.files.config.clone(),
                key: format!("timm_model_args.{id}"),
                detail: e.to_string(),
            }
            .into()
        }),
        None => Ok(VitConfig::from_timm_id(id).expect("the two Prismatic ids are known")),
    }
}

/// The vision, projector and LLM of a release, prepared for `device`.
pub fn build_backbone(
    device: &Device,
    ckpt: &CogactCheckpoint,
) -> Result<CogactBackbone, CogactError> {
    let text = ckpt.config.llama(&ckpt.files.config)?;
    let mut llm = Llama::load(&ckpt.model, LLM_PREFIX, &text, Attention::Causal)?;
    let (dino, siglip) = (vit_config(ckpt, DINO_ID)?, vit_config(ckpt, SIGLIP_ID)?);
    let widths = (dino.embed_dim, siglip.embed_dim);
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
    let src = &ckpt.vision;
    let vision = PrismaticVision::load_parts(
        src.checkpoint.as_ref().unwrap_or(&ckpt.model),
        &src.dino_prefix,
        &src.siglip_prefix,
        &ckpt.model,
        PROJECTOR_PREFIX,
        vision_cfg,
    )?;
    let blocks = enumerate_blocks(&mut llm)?;
    let prompt = PrismaticPrompt::new(ckpt.tokenizer.clone(), &ckpt.tokenizer_file)?;
    let cognition_id =
        ckpt.tokenizer
            .token_to_id(COGNITION_TOKEN)
            .ok_or_else(|| LoadError::Tokenizer {
                file: ckpt.tokenizer_file.clone(),
                detail: format!(
                    "no `{COGNITION_TOKEN}` token (Llama-2: id 2), CogACT's cognition token"
                ),
            })? as i64;
    let rows = llm.shape().vocab_rows;
    let vocab = ckpt.tokenizer.get_vocab_size(true);
    if vocab > rows {
        return Err(CogactError::entry(
            &ckpt.files.checkpoint,
            format!("model.{LLM_PREFIX}.embed_tokens.weight"),
            format!(
                "{rows} rows, but the tokenizer {} has {vocab} tokens with <PAD>",
                ckpt.tokenizer_file.display()
            ),
        ));
    }
    let mut backbone = CogactBackbone {
        device: device.clone(),
        transform: PrismaticImageTransform::full_precision(dino.img_size),
        vision,
        vision_ws: PrismaticWorkspace::default(),
        llm,
        prompt,
        cognition_id,
        blocks,
        widths,
        description: String::new(),
        expert_dims: Vec::new(),
        x: Tensor::default(),
        prompt_cache: None,
    };
    // The parts `CogactBackbone::visit` visits. The towers and the projector always run
    // dense: packed where that takes no more memory. The LLM is pruned (kept rows gathered
    // per call): in place.
    prepare(&mut backbone.vision, device, Packing::PackIfNoLarger)?;
    prepare(&mut backbone.llm, device, Packing::InPlace)?;
    Ok(backbone)
}

impl CogactBackbone {
    pub fn llm(&self) -> &Llama {
        &self.llm
    }

    /// The DINOv2 and SigLIP widths.
    pub fn vision_widths(&self) -> (usize, usize) {
        self.widths
    }

    pub(crate) fn set_description(&mut self, d: String) {
        self.description = d;
    }

    pub(crate) fn set_expert_dims(&mut self, dims: Vec<(String, usize)>) {
        self.expert_dims = dims;
    }

    /// `[BOS, t1 … tn, ▁, </s>]` of an instruction (cached: it rarely changes in an episode).
    pub fn token_ids(&mut self, instruction: &str) -> Result<Vec<i64>, ModelError> {
        if let Some((p, ids)) = &self.prompt_cache {
            if p == instruction {
                return Ok(ids.clone());
            }
        }
        let mut ids =
            self.prompt
                .encode_instruction(instruction)
                .map_err(|e| ModelError::Unsupported {
                    what: "instruction".into(),
                    detail: e.to_string(),
                })?;
        ids.extend([self.prompt.space_id(), self.cognition_id]);
        self.prompt_cache = Some((instruction.to_string(), ids.clone()));
        Ok(ids)
    }

    fn assemble(&mut self, p: &CogactPrepared) -> Result<(), ModelError> {
        let device = &self.device;
        let d = self.llm.shape().hidden;
        let patches = p.projected.view().row_count();
        let s = p.seq_len();
        self.x.resize(device, &[s, d])?;
        self.llm
            .embed(device, &p.ids[..1], self.x.rows_mut(0..1)?)?;
        ops::copy(device, p.projected.view(), self.x.rows_mut(1..1 + patches)?)
            .map_err(ModelError::kernel("llm.input.patches"))?;
        self.llm
            .embed(device, &p.ids[1..], self.x.rows_mut(1 + patches..s)?)
    }
}

impl Backbone for CogactBackbone {
    type Prepared = CogactPrepared;
    type Output = CogactHidden;

    fn prepare(&mut self, obs: &Observation) -> Result<CogactPrepared, ModelError> {
        if obs.images.len() != 1 {
            return Err(ModelError::Input {
                what: "observation images".into(),
                expected: "exactly 1 image (CogACT reads one third-person camera)".into(),
                found: obs.images.len().to_string(),
            });
        }
        obs.check_images(false)?;
        let ids = self.token_ids(&obs.prompt)?;
        let mut pixels = Vec::new();
        let frame = Arc::new(
            self.transform
                .apply_all_keeping_frames(&obs.images, &mut pixels)
                .remove(0),
        );
        let size = self.transform.size;
        let pixel_values = Tensor::from_vec(vec![6, size, size], pixels)?;
        let (mut features, mut projected) = (Tensor::default(), Tensor::default());
        let (vision, ws, device) = (&self.vision, &mut self.vision_ws, &self.device);
        device.install(|| {
            vision.forward(device, &pixel_values, 1, ws, &mut features, &mut projected)
        })?;
        Ok(CogactPrepared {
            ids,
            frame,
            pixel_values,
            features,
            projected,
        })
    }

    fn vision_features<'a>(&self, p: &'a CogactPrepared) -> View<'a> {
        p.features.view()
    }

    fn prunable_blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn forward(
        &mut self,
        p: &CogactPrepared,
        pass: LlmPass<'_>,
    ) -> Result<CogactHidden, ModelError> {
        self.forward_tokens(p, pass, &mut TokenReduction::none())
    }

    fn flops(&self, p: &CogactPrepared, pattern: Option<&PruningPattern>) -> BackboneFlops {
        self.flops_tokens(p, pattern, None)
    }

    fn reduces_tokens(&self) -> bool {
        true
    }

    /// The patch tokens after BOS; the cognition position (the last) is never visual, so a
    /// reduction keeps it.
    /// VLA-Cache reads the rows of the prompt after BOS, the last (cognition) one included.
    fn visual_tokens(&self, p: &CogactPrepared) -> Result<VisualTokens, ModelError> {
        let patches = p.projected.view().row_count();
        let frame = PatchFrame {
            image: Arc::clone(&p.frame),
            patch: self.vision.config().dino.patch_size,
        };
        VisualTokens::one_camera(1..1 + patches)?
            .with_text(1 + patches..patches + p.ids.len())
            .with_frames(vec![frame])
    }

    fn reuses_tokens(&self) -> bool {
        true
    }

    fn forward_tokens(
        &mut self,
        p: &CogactPrepared,
        pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
    ) -> Result<CogactHidden, ModelError> {
        self.assemble(p)?;
        let device = self.device.clone();
        let mut last = Tensor::default();
        let (llm, x) = (&mut self.llm, &mut self.x);
        // The expert reads the cognition position alone.
        let read = Some(p.cognition());
        device.install(|| llm.forward(&device, x, pass, tokens, read, &mut last))?;
        Ok(CogactHidden { last })
    }

    fn flops_tokens(
        &self,
        p: &CogactPrepared,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
    ) -> BackboneFlops {
        BackboneFlops {
            vision: self.vision.flops(1),
            llm: self
                .llm
                .flops_tokens(p.seq_len(), pattern, kept, Some(p.cognition()), false),
        }
    }

    fn flops_collecting(&self, p: &CogactPrepared, kept: Option<&KeptTokens>) -> BackboneFlops {
        BackboneFlops {
            vision: self.vision.flops(1),
            llm: self
                .llm
                .flops_tokens(p.seq_len(), None, kept, Some(p.cognition()), true),
        }
    }

    fn summary(&self) -> ModelSummary {
        let s = self.llm.shape();
        ModelSummary {
            adapter: crate::ADAPTER_NAME.into(),
            description: self.description.clone(),
            dims: vec![
                ("cameras".into(), 1),
                ("dino_width".into(), self.widths.0),
                ("siglip_width".into(), self.widths.1),
                ("patches_per_image".into(), self.vision.patches_per_image()),
                ("hidden".into(), s.hidden),
                ("layers".into(), s.layers),
                ("heads".into(), s.heads),
                ("kv_heads".into(), s.kv_heads),
                ("head_dim".into(), s.head_dim),
                ("intermediate".into(), s.intermediate),
                ("vocab_rows".into(), s.vocab_rows),
            ]
            .into_iter()
            .chain(self.expert_dims.iter().cloned())
            .collect(),
            prunable_blocks: self.blocks.len(),
            prunable_groups: self.blocks.iter().map(|b| b.structure.groups()).sum(),
        }
    }

    fn intermediates(&self, p: &CogactPrepared, out: &CogactHidden) -> Vec<(String, Tensor)> {
        let mut v = Vec::new();
        if let Ok(ids) = Tensor::from_i64(vec![p.ids.len()], &p.ids) {
            v.push(("tokens.ids".to_string(), ids));
        }
        v.push(("pixel_values".into(), p.pixel_values.clone()));
        v.push(("vision.features".into(), p.features.clone()));
        v.push(("projector.out".into(), p.projected.clone()));
        v.push(("llm.hidden_last".into(), out.last.clone()));
        // The sequence positions `[first, end)` of its rows: the cognition position alone,
        // the only row the last layer computes.
        let c = p.cognition();
        if let Ok(rows) = Tensor::from_i64(vec![2], &[c.start as i64, c.end as i64]) {
            v.push(("llm.hidden_last.rows".into(), rows));
        }
        v
    }
}

impl Module for CogactBackbone {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.vision.visit(v)?;
        self.llm.visit(v)
    }
}
