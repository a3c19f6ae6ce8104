//! The traits every architecture implements, and why they have this shape.
//!
//! One control step is `Observation → preprocessing → vision features → LLM pass → action
//! expert → action chunk`. The three seed architectures differ in what crosses from the
//! LLM to the expert (`docs/architectures.md`):
//!
//! - OpenVLA-OFT: the last-layer hidden states of the 56 positions *before* each action
//!   token, fed once through an MLP-ResNet L1 head;
//! - π0.5: a per-layer post-RoPE K/V cache of the prefix, read by a 300M Gemma expert at
//!   each of 10 flow-matching steps (the expert's own q/k/v attend to `[prefix K; suffix k]`);
//! - CogACT: one cognition vector (last position, last layer), conditioning a DiT that is
//!   sampled with DDIM-10 and classifier-free guidance.
//!
//! So the hand-off is an associated type — [`Backbone::Output`] is whatever that
//! architecture's expert reads ([`ActionExpert::Input`]) — rather than a fixed tensor. The
//! engine never looks inside it; it only orders the calls and times them.
//!
//! What the engine *does* need from the backbone is the same for all three:
//! - the visual tokens the similarity trigger compares between steps
//!   ([`Backbone::vision_features`]; all cameras' tokens, concatenated, on the device);
//! - the list of prunable blocks ([`Backbone::prunable_blocks`]: for each decoder layer its
//!   attention half and its MLP half, with group structure and final-weight statistics —
//!   listed by walking the model once, [`enumerate_blocks`]);
//! - one LLM pass in one of three modes ([`LlmPass`]): dense, dense while accumulating every
//!   block's channel energies into buffers the engine owns, or sparse with a pattern on the
//!   device. A block asks the pass for its own mode ([`LlmPass::block`]) by its id.
//!
//! Models compute through the device-neutral ops of `ecovla-kernels` on a `Device`, over
//! tensors that live on it; parameters are prepared once per device ([`prepare`]).
//!
//! Pruning touches the LLM backbone only. π0.5's expert has its own decoder layers, but its
//! K/V must stay consistent with the prefix cache (`docs/pruning.md#what-a-pruner-may-touch`),
//! so its expert runs dense; the
//! trait does not forbid an expert from exposing blocks later.
//!
//! [`ActionExpert`]s that sample (flow matching, diffusion) own their RNG, seeded from the
//! config, and re-seed on [`ActionExpert::reset`] so an episode is reproducible.
//!
//! [`Policy`] is the object-safe, user-facing whole — `step(observation)` returns the action
//! chunk and a [`StepReport`](crate::report::StepReport) — and the unit a plugin exports.
//! The engine's generic `EcoPolicy<B, E>` implements it for any backbone/expert pair.

mod block;
mod module;

pub use crate::error::ModelError;
pub use block::{BlockPass, PrunableBlock};
pub use module::{enumerate_blocks, parameters, prepare, Module, ModuleVisitor};

use ecovla_kernels::{Tensor, View};

use crate::eap::{BlockDescriptor, DevicePattern, EnergySet, PruningPattern};
use crate::observation::Observation;
use crate::tokens::{KeptTokens, TokenReduction, VisualTokens};

/// How the LLM pass of one step runs.
pub enum LlmPass<'a> {
    /// Every block dense, no energies (method `none`).
    Dense,
    /// Every block dense; block `b` accumulates `ε_k = Σ_j X_int[j,k]²` into
    /// `energies.block_mut(b)` (a trigger step, or calibration).
    Collect(&'a mut EnergySet),
    /// Every block runs with its kept groups on the device (dense where it has none).
    Sparse(&'a DevicePattern),
}

impl LlmPass<'_> {
    /// How `block` runs in this pass (a block without an id — not listed — runs dense).
    pub fn block(&mut self, block: &dyn PrunableBlock) -> BlockPass<'_> {
        let Some(id) = block.id() else {
            return BlockPass::Dense;
        };
        match self {
            LlmPass::Dense => BlockPass::Dense,
            LlmPass::Collect(e) => BlockPass::Collect(e.view_mut(id.index())),
            LlmPass::Sparse(p) => p
                .kept(id.index())
                .map_or(BlockPass::Dense, BlockPass::Sparse),
        }
    }

    pub fn is_sparse(&self) -> bool {
        matches!(self, LlmPass::Sparse(p) if p.is_sparse())
    }

    /// Whether this pass accumulates energies. Such a pass computes every row of every
    /// layer, so that the energies sum over every token; the other passes may skip the
    /// last layer's rows that nothing reads ([`Backbone::flops_collecting`] counts the
    /// difference).
    pub fn collects(&self) -> bool {
        matches!(self, LlmPass::Collect(_))
    }
}

/// Analytic FLOPs of a backbone step, split by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BackboneFlops {
    pub vision: u64,
    pub llm: u64,
}

/// Vision encoder + LLM: from an observation to what the action expert reads.
pub trait Backbone: Send {
    /// A preprocessed observation with its vision features computed.
    type Prepared: Send;
    /// What the expert reads: hidden states, a K/V cache, a cognition vector.
    type Output: Send;

    /// Preprocesses the observation exactly as the original implementation does (resize,
    /// normalize, tokenize) and runs the vision encoder.
    fn prepare(&mut self, obs: &Observation) -> Result<Self::Prepared, ModelError>;

    /// The visual tokens of a prepared observation, for the similarity trigger:
    /// `tokens × dim`, f32, on the model's device.
    fn vision_features<'a>(&self, prepared: &'a Self::Prepared) -> View<'a>;

    /// The prunable blocks, in the order [`LlmPass`] indexes them.
    fn prunable_blocks(&self) -> &[BlockDescriptor];

    /// The LLM pass.
    fn forward(
        &mut self,
        prepared: &Self::Prepared,
        pass: LlmPass<'_>,
    ) -> Result<Self::Output, ModelError>;

    /// Analytic FLOPs of this prepared step with `pattern` (`None`: dense).
    fn flops(&self, prepared: &Self::Prepared, pattern: Option<&PruningPattern>) -> BackboneFlops;

    /// Whether the LLM pass can run a visual-token reduction ([`crate::tokens`]). A backbone
    /// that says so implements [`Backbone::visual_tokens`], [`Backbone::forward_tokens`] and
    /// [`Backbone::flops_tokens`].
    fn reduces_tokens(&self) -> bool {
        false
    }

    /// Whether the LLM pass can also reuse last step's keys and values of visual tokens
    /// (VLA-Cache, [`crate::tokens::ReusePlan`]): its [`Backbone::visual_tokens`] then
    /// names the task instruction's positions and each camera's model-input frame.
    fn reuses_tokens(&self) -> bool {
        false
    }

    /// The LLM input positions of this step's visual tokens, per camera.
    fn visual_tokens(&self, prepared: &Self::Prepared) -> Result<VisualTokens, ModelError> {
        let _ = prepared;
        Err(no_token_reduction())
    }

    /// The LLM pass with `tokens`' reduction; afterwards [`TokenReduction::kept`] says what
    /// the shortened layers ran on. Without a reduction it is [`Backbone::forward`].
    fn forward_tokens(
        &mut self,
        prepared: &Self::Prepared,
        pass: LlmPass<'_>,
        tokens: &mut TokenReduction,
    ) -> Result<Self::Output, ModelError> {
        if tokens.is_active() {
            return Err(no_token_reduction());
        }
        self.forward(prepared, pass)
    }

    /// Analytic FLOPs with `pattern` and the tokens a reduced pass kept (`None`: all).
    fn flops_tokens(
        &self,
        prepared: &Self::Prepared,
        pattern: Option<&PruningPattern>,
        kept: Option<&KeptTokens>,
    ) -> BackboneFlops {
        debug_assert!(
            kept.is_none(),
            "a reducing backbone implements flops_tokens"
        );
        self.flops(prepared, pattern)
    }

    /// Analytic FLOPs of an energy-collecting pass ([`LlmPass::collects`]: dense, every row
    /// of every layer) over the tokens `kept` (`None`: all). A backbone whose other passes
    /// skip rows that nothing reads counts them here; by default it is the dense
    /// [`Backbone::flops_tokens`].
    fn flops_collecting(
        &self,
        prepared: &Self::Prepared,
        kept: Option<&KeptTokens>,
    ) -> BackboneFlops {
        self.flops_tokens(prepared, None, kept)
    }

    /// Static facts about the model.
    fn summary(&self) -> ModelSummary;

    /// Named intermediate tensors of one step, for `ecovla forward --dump` and parity tests
    /// (e.g. `tokens.ids`, `vision.features`, `projector.out`, `llm.hidden_last`).
    fn intermediates(
        &self,
        prepared: &Self::Prepared,
        output: &Self::Output,
    ) -> Vec<(String, Tensor)> {
        let _ = (prepared, output);
        Vec::new()
    }
}

fn no_token_reduction() -> ModelError {
    ModelError::Unsupported {
        what: "visual-token reduction ([tokens] method)".into(),
        detail: "this model's LLM pass does not declare its visual tokens".into(),
    }
}

/// An action chunk: `horizon × dim` actions, row-major, in robot units (un-normalized),
/// and the model-space actions they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    pub horizon: usize,
    pub dim: usize,
    pub actions: Vec<f32>,
    pub normalized: Vec<f32>,
}

impl ActionChunk {
    /// Action `i` of the chunk.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.dim..(i + 1) * self.dim]
    }
}

/// From the backbone's output to an action chunk.
pub trait ActionExpert: Send {
    type Input;

    fn predict(&mut self, input: &Self::Input) -> Result<ActionChunk, ModelError>;

    /// Analytic FLOPs of one prediction.
    fn flops(&self, input: &Self::Input) -> u64;

    /// Analytic FLOPs of one prediction had the backbone kept every token (what a step
    /// without token reduction would cost: π0.5's expert attends every prefix key). The
    /// same as [`ActionExpert::flops`] for experts whose input does not shrink.
    fn flops_unreduced(&self, input: &Self::Input) -> u64 {
        self.flops(input)
    }

    /// Starts a new episode: iterative experts re-seed their RNG with `seed`, and any
    /// episode state ([`ActionExpert::episode_action`]) is forgotten.
    fn reset(&mut self, seed: u64);

    /// What an episode step returns for the chunk [`ActionExpert::predict`] just gave:
    /// the chunk itself by default. An expert whose deploy loop post-processes over the
    /// episode (CogACT's adaptive action ensemble) keeps that state here, so a step outside
    /// the episode (`Policy::inspect`, which never calls this) leaves it untouched.
    fn episode_action(&mut self, chunk: ActionChunk) -> Result<ActionChunk, ModelError> {
        Ok(chunk)
    }

    /// Named intermediate tensors of the last [`ActionExpert::predict`] (e.g. `head.input`).
    fn intermediates(&self, input: &Self::Input) -> Vec<(String, Tensor)> {
        let _ = input;
        Vec::new()
    }

    /// Uses `noise` as the initial sample of the next [`ActionExpert::predict`] instead of
    /// drawing it — what makes a sampling expert comparable with its reference run. Experts
    /// that draw no noise (a regression head) refuse it.
    fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), ModelError> {
        let _ = noise;
        Err(ModelError::Unsupported {
            what: "initial noise".into(),
            detail: "this action expert is deterministic and draws no noise".into(),
        })
    }
}

/// Static facts about a loaded model, for `ecovla models`/`run` summaries and snapshots.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelSummary {
    pub adapter: String,
    pub description: String,
    /// Named dimensions (`hidden`, `layers`, `heads`, …) in a stable order.
    pub dims: Vec<(String, usize)>,
    pub prunable_blocks: usize,
    pub prunable_groups: usize,
}

impl ModelSummary {
    /// The named dimension, if the model states it (`cameras`, `chunk`, `action_dim`, …).
    pub fn dim(&self, name: &str) -> Option<usize> {
        self.dims.iter().find(|(n, _)| n == name).map(|&(_, v)| v)
    }
}

/// A whole policy: `step(observation)` → action chunk + report.
pub trait Policy: Send {
    fn step(&mut self, obs: &Observation) -> Result<StepOutput, crate::error::EngineError>;

    /// Forgets the episode: the trigger window, the previous frame, the pattern and the
    /// history return to their initial state, and samplers re-seed.
    fn reset(&mut self);

    fn summary(&self) -> ModelSummary;

    /// Uses `noise` as the initial sample of the next prediction (`step` or `inspect`), for
    /// sampling experts such as flow matching; others answer an `Unsupported` error.
    fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), crate::error::EngineError> {
        let _ = noise;
        Err(ModelError::Unsupported {
            what: "initial noise".into(),
            detail: "this policy does not take an explicit initial noise".into(),
        }
        .into())
    }

    /// Runs one dense step on `obs` outside the episode (trigger, pattern and history are
    /// untouched) and returns every named intermediate tensor plus `actions.normalized`
    /// and `actions` — what `ecovla forward --dump` writes.
    fn inspect(
        &mut self,
        obs: &Observation,
    ) -> Result<Vec<(String, Tensor)>, crate::error::EngineError>;

    /// The prunable blocks, in pattern order.
    fn blocks(&self) -> &[BlockDescriptor];

    /// The pattern the next sparse step would use.
    fn pattern(&self) -> &PruningPattern;

    /// Keeps every sparsity update's intermediate quantities for
    /// [`Policy::write_pruning_dump`] (costs a copy per trigger step while on).
    fn set_recording(&mut self, on: bool);

    /// Writes the `--dump-pruning` safetensors file of the updates recorded so far.
    fn write_pruning_dump(&self, path: &std::path::Path) -> Result<(), crate::error::EngineError>;

    /// `E^(0)`: the mean channel energies per block over `observations` (dense passes
    /// outside the episode, with the configured token reduction), and how many frames were
    /// used.
    fn calibrate(
        &mut self,
        observations: &mut dyn Iterator<Item = Observation>,
    ) -> Result<(EnergySet, usize), crate::error::EngineError>;
}

/// What one policy step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    pub actions: ActionChunk,
    pub report: crate::report::StepReport,
}
