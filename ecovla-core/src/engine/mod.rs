//! The engine: one control step as data (`docs/pruning.md#one-control-step`), for any
//! backbone/expert pair.
//!
//! ```text
//! prepare + vision ──► s_t, u_t ──► LLM pass ─────────► action expert ──► chunk
//!                       (trigger)    u_t = 1: dense,      ║ meanwhile (u_t = 1):
//!                                    ε into buffers ──────╫─► pruning stream: fuse,
//!                                    u_t = 0: sparse      ║   score, select
//!                                                          ╚═► new pattern for t+1
//! ```
//! Methods: `none` runs every step dense; `wanda` runs one fixed Wanda-sp pattern from
//! calibration (without a calibration file, step 0 runs dense and is the calibration);
//! `eap` runs the trigger and temporal-consistency pruning through the I²O orchestrator.
//! A visual-token reduction (`[tokens]`, [`crate::tokens`]) runs in every step's LLM pass,
//! whatever the channels do: the backbone declares its visual tokens, the engine asks for
//! the configured reduction, and reports what was kept.

mod dump;
mod settings;

pub use dump::{write_calibration, write_pruning_dump};
pub use settings::{calibration_tensor_name, load_calibration, EngineSettings};

use std::time::Instant;

use ecovla_kernels::{ops, Device, Tensor};

use crate::config::PruningMethod;
use crate::eap::{
    wanda_sp_pattern, BlockDescriptor, DevicePattern, EnergySet, GroupStructure, PruningPattern,
    SimilarityTrigger, TemporalConsistencyPruner, TriggerDecision,
};
pub use crate::error::EngineError;
use crate::error::ModelError;
use crate::model::{ActionExpert, Backbone, LlmPass, ModelSummary, Policy, StepOutput};
use crate::observation::Observation;
use crate::orchestration::{Orchestrator, PruningJob, UpdateRecord};
use crate::report::{PassMode, StepFlops, StepLatency, StepReport, TokenReport};
use crate::tokens::{PassKind, TokenMethod, TokenReduction, VlaCacheHistory};

/// How patterns are produced. One per policy, built at construction and on reset, so the
/// size of the `Eap` variant (its spare job's buffers inline) costs nothing per step.
#[allow(clippy::large_enum_variant)]
enum Strategy {
    Dense,
    Wanda {
        /// Set at construction from a calibration file, or after step 0.
        ready: bool,
        energies: EnergySet,
    },
    Eap {
        orchestrator: Orchestrator,
        /// The buffers of the next job (moved to the pruning stream on a trigger).
        spare: Option<PruningJob>,
    },
}

/// A [`Policy`] from a backbone and an action expert, with the configured pruning.
pub struct EcoPolicy<B: Backbone, E: ActionExpert<Input = B::Output>> {
    backbone: B,
    expert: E,
    device: Device,
    settings: EngineSettings,
    blocks: Vec<BlockDescriptor>,
    structures: Vec<GroupStructure>,
    strategy: Strategy,
    trigger: SimilarityTrigger,
    /// The pattern the next sparse step uses, and its kept lists on the device (EAP: both
    /// swapped in from the pruning stream, which built them; Wanda and reset: rebuilt
    /// here).
    current: PruningPattern,
    current_device: DevicePattern,
    /// The previous frame's visual tokens, on the device.
    prev_features: Tensor,
    prev_shape: Option<(usize, usize)>,
    cosines: Tensor,
    step: u64,
    records: Vec<(u64, UpdateRecord)>,
    /// The kept visual positions of every step, when recording with a token reduction.
    token_records: Vec<(u64, Vec<usize>)>,
    /// VLA-Cache: what the last step leaves for this one, and the last pass's stamp.
    reuse_history: Option<VlaCacheHistory>,
    reuse_stamp: u64,
    llm_layers: usize,
}

impl<B: Backbone, E: ActionExpert<Input = B::Output>> EcoPolicy<B, E> {
    pub fn new(
        backbone: B,
        mut expert: E,
        device: Device,
        settings: EngineSettings,
    ) -> Result<Self, EngineError> {
        let reuse = matches!(settings.tokens, TokenMethod::VlaCache(_));
        if reuse && !backbone.reuses_tokens() {
            return Err(ModelError::Unsupported {
                what: "[tokens] method = \"vla-cache\"".into(),
                detail: format!(
                    "the {} backbone cannot reuse keys and values of its visual tokens",
                    backbone.summary().adapter
                ),
            }
            .into());
        }
        if settings.tokens != TokenMethod::None && !backbone.reduces_tokens() {
            return Err(ModelError::Unsupported {
                what: format!("[tokens] method = \"{}\"", settings.tokens.name()),
                detail: format!(
                    "the {} backbone does not declare its visual tokens",
                    backbone.summary().adapter
                ),
            }
            .into());
        }
        let blocks = backbone.prunable_blocks().to_vec();
        // The LLM's layers are the prunable blocks' layers.
        let llm_layers = blocks.iter().map(|b| b.layer + 1).max().unwrap_or(0);
        match &settings.tokens {
            TokenMethod::FastV(f) => f.check_layer(llm_layers)?,
            TokenMethod::VlaCache(v) => v.check_layers(llm_layers)?,
            TokenMethod::None => {}
        }
        let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
        expert.reset(settings.seed);
        let mut policy = Self {
            backbone,
            expert,
            trigger: SimilarityTrigger::new(settings.sensitivity, settings.window),
            current: PruningPattern::dense(&structures),
            current_device: DevicePattern::dense(&device, &structures),
            device,
            strategy: Strategy::Dense,
            blocks,
            structures,
            settings,
            prev_features: Tensor::default(),
            prev_shape: None,
            cosines: Tensor::default(),
            step: 0,
            records: Vec::new(),
            token_records: Vec::new(),
            reuse_history: None,
            reuse_stamp: 0,
            llm_layers,
        };
        policy.strategy = policy.fresh_strategy()?;
        policy.current_device.update(&policy.current);
        Ok(policy)
    }

    fn fresh_strategy(&mut self) -> Result<Strategy, EngineError> {
        let s = &self.settings;
        Ok(match s.method {
            PruningMethod::None => Strategy::Dense,
            PruningMethod::Wanda => match &s.wanda_calibration {
                Some(calib) => {
                    self.current = wanda_sp_pattern(&self.blocks, &s.amount, calib);
                    Strategy::Wanda {
                        ready: true,
                        energies: EnergySet::new(&self.structures),
                    }
                }
                None => Strategy::Wanda {
                    ready: false,
                    energies: EnergySet::on(&self.device, &self.structures)?,
                },
            },
            PruningMethod::Eap => {
                let pruner = TemporalConsistencyPruner::new(
                    self.blocks.clone(),
                    &s.amount,
                    s.params,
                    s.eap_calibration.as_ref(),
                )?;
                Strategy::Eap {
                    orchestrator: Orchestrator::new(s.mode, pruner),
                    spare: Some(PruningJob {
                        energies: EnergySet::on(&self.device, &self.structures)?,
                        pattern: PruningPattern::dense(&self.structures),
                        device_pattern: DevicePattern::dense(&self.device, &self.structures),
                        record: s
                            .record
                            .then(|| Box::new(UpdateRecord::new(&self.structures))),
                    }),
                }
            }
        })
    }

    pub fn backbone(&self) -> &B {
        &self.backbone
    }

    /// The recorded updates `(step, record)`, when recording.
    pub fn records(&self) -> &[(u64, UpdateRecord)] {
        &self.records
    }

    /// This step's token reduction: the configured method over the backbone's visual tokens.
    fn token_reduction(&self, prepared: &B::Prepared) -> Result<TokenReduction, EngineError> {
        Ok(match &self.settings.tokens {
            TokenMethod::None => TokenReduction::none(),
            method => TokenReduction::new(method.clone(), self.backbone.visual_tokens(prepared)?),
        })
    }

    /// `s_t` against the previous frame's features (`None` at the first frame), and keeps
    /// this frame's features for the next step (on the device: only `s_t` comes back).
    fn similarity(&mut self, prepared: &B::Prepared) -> Result<Option<f64>, EngineError> {
        let f = self.backbone.vision_features(prepared);
        let shape = f.shape();
        let s = match self.prev_shape {
            None => None,
            Some(prev) if prev != shape => {
                return Err(EngineError::FeatureShape {
                    before: prev,
                    after: shape,
                })
            }
            Some(_) => {
                let mean = ops::token_cosine(
                    &self.device,
                    f,
                    self.prev_features.view(),
                    &mut self.cosines,
                )
                .map_err(ModelError::kernel("similarity trigger (token cosine)"))?;
                Some(mean as f64)
            }
        };
        self.prev_features
            .resize(&self.device, &[shape.0, shape.1])?;
        ops::copy(&self.device, f, self.prev_features.view_mut())
            .map_err(ModelError::kernel("similarity trigger (previous features)"))?;
        self.prev_shape = Some(shape);
        Ok(s)
    }

    fn kept_fraction(&self, pattern: Option<&PruningPattern>) -> f64 {
        let Some(p) = pattern else { return 1.0 };
        if self.structures.is_empty() {
            return 1.0;
        }
        let sum: f64 = self
            .structures
            .iter()
            .enumerate()
            .map(|(b, s)| match p.kept(b) {
                Some(k) => k.len() as f64 / s.groups().max(1) as f64,
                None => 1.0,
            })
            .sum();
        sum / self.structures.len() as f64
    }
}

impl<B: Backbone, E: ActionExpert<Input = B::Output>> Policy for EcoPolicy<B, E> {
    fn step(&mut self, obs: &Observation) -> Result<StepOutput, EngineError> {
        let t_start = Instant::now();
        let step = self.step;
        let prepared = self.backbone.prepare(obs)?;
        let similarity = self.similarity(&prepared)?;
        let t_vision = Instant::now();

        // Decide the pass.
        let (decision, dense) = match &self.strategy {
            Strategy::Dense => (None, true),
            Strategy::Wanda { ready, .. } => (None, !*ready),
            Strategy::Eap { .. } => {
                let d = self.trigger.decide(similarity);
                (Some(d), d.triggered())
            }
        };

        // LLM pass.
        let mut tokens = self.token_reduction(&prepared)?;
        let kind = match dense {
            true => PassKind::Dense,
            false => PassKind::Sparse {
                generation: self.current.generation(),
            },
        };
        if let TokenMethod::VlaCache(v) = &self.settings.tokens {
            self.reuse_stamp += 1;
            let plan = v.plan(
                self.reuse_history.as_ref(),
                tokens.visual(),
                kind,
                self.reuse_stamp,
            )?;
            tokens = tokens.with_plan(plan);
        }
        let mut job = None;
        let (backbone, prepared_ref) = (&mut self.backbone, &prepared);
        let mut forward =
            |pass: LlmPass<'_>| backbone.forward_tokens(prepared_ref, pass, &mut tokens);
        let output = match &mut self.strategy {
            Strategy::Dense => forward(LlmPass::Dense)?,
            Strategy::Wanda {
                ready: false,
                energies,
            } => {
                energies.clear()?;
                let out = forward(LlmPass::Collect(energies))?;
                energies.read_back()?;
                out
            }
            Strategy::Wanda { ready: true, .. } => forward(LlmPass::Sparse(&self.current_device))?,
            Strategy::Eap { spare, .. } if dense => {
                let mut j = spare.take().expect("a spare job between updates");
                j.energies.clear()?;
                let out = forward(LlmPass::Collect(&mut j.energies))?;
                // One read of every block's energies (a GPU accumulated them), before the
                // pruning stream takes the job.
                j.energies.read_back()?;
                job = Some(j);
                out
            }
            Strategy::Eap { .. } => forward(LlmPass::Sparse(&self.current_device))?,
        };
        if let TokenMethod::VlaCache(v) = &self.settings.tokens {
            self.reuse_history = VlaCacheHistory::after(v, &tokens, self.llm_layers, kind)?;
        }
        let sparse_pattern = (!dense).then_some(&self.current);
        let kept = tokens.kept();
        // A dense pass of a pruning strategy collected energies over every row.
        let collected = dense && !matches!(self.strategy, Strategy::Dense);
        let backbone_flops = match collected {
            true => self.backbone.flops_collecting(&prepared, kept),
            false => self.backbone.flops_tokens(&prepared, sparse_pattern, kept),
        };
        let dense_backbone_flops = if dense && kept.is_none() && !collected {
            backbone_flops
        } else {
            self.backbone.flops(&prepared, None)
        };
        let token_report = kept.map(|k| TokenReport {
            method: tokens.method().name().into(),
            layer: k.layer,
            visual: k.visual_count(),
            kept: k.visual.len(),
            kept_per_camera: k.kept_per_camera(),
            cameras: k.cameras.iter().map(|r| [r.start, r.end]).collect(),
            kept_positions: k.visual.clone(),
        });
        if self.settings.record {
            if let Some(k) = kept {
                self.token_records.push((step, k.visual.clone()));
            }
        }
        let kept_fraction = self.kept_fraction(sparse_pattern);
        let pattern_generation = if dense { 0 } else { self.current.generation() };
        let t_backbone = Instant::now();

        // Pruning stream starts; the expert runs meanwhile (interleaved).
        if let (Some(j), Strategy::Eap { orchestrator, .. }) = (job, &mut self.strategy) {
            orchestrator.start(j)?;
        }
        let chunk = self.expert.predict(&output)?;
        let expert_flops = self.expert.flops(&output);
        let dense_expert_flops = if kept.is_some() {
            self.expert.flops_unreduced(&output)
        } else {
            expert_flops
        };
        let actions = self.expert.episode_action(chunk)?;
        let t_expert = Instant::now();

        // The new pattern becomes current for step t+1.
        let mut prune_ms = 0.0;
        match &mut self.strategy {
            Strategy::Eap {
                orchestrator,
                spare,
            } if dense => {
                let done = orchestrator.finish()?;
                prune_ms = ms(done.prune_time);
                let mut j = done.job;
                std::mem::swap(&mut self.current, &mut j.pattern);
                std::mem::swap(&mut self.current_device, &mut j.device_pattern);
                if let Some(rec) = &j.record {
                    self.records.push((step, (**rec).clone()));
                }
                *spare = Some(j);
            }
            Strategy::Wanda { ready, energies } if !*ready => {
                let t0 = Instant::now();
                self.current = wanda_sp_pattern(&self.blocks, &self.settings.amount, energies);
                self.current_device.update(&self.current);
                prune_ms = ms(t0.elapsed());
                *ready = true;
            }
            _ => {}
        }
        let t_end = Instant::now();
        self.step += 1;

        let (threshold, triggered) = match decision {
            Some(TriggerDecision::Evaluated {
                threshold,
                triggered,
                ..
            }) => (threshold, triggered),
            Some(TriggerDecision::Initial) => (None, true),
            None => (None, dense && self.settings.method == PruningMethod::Wanda),
        };
        let flops_detail = StepFlops {
            vision: backbone_flops.vision,
            llm: backbone_flops.llm,
            expert: expert_flops,
            dense_total: dense_backbone_flops.vision
                + dense_backbone_flops.llm
                + dense_expert_flops,
        };
        let report = StepReport {
            step,
            similarity,
            threshold,
            triggered,
            mode: if dense {
                PassMode::Dense
            } else {
                PassMode::Sparse
            },
            latency_ms: StepLatency {
                vision: ms(t_vision - t_start),
                backbone: ms(t_backbone - t_vision),
                expert: ms(t_expert - t_backbone),
                prune: prune_ms,
                total: ms(t_end - t_start),
            },
            flops: flops_detail.vision + flops_detail.llm + flops_detail.expert,
            flops_detail,
            kept_fraction,
            pattern_generation,
            tokens: token_report,
        };
        Ok(StepOutput { actions, report })
    }

    fn reset(&mut self) {
        self.trigger = SimilarityTrigger::new(self.settings.sensitivity, self.settings.window);
        self.reuse_history = None;
        self.prev_shape = None;
        self.step = 0;
        self.records.clear();
        self.token_records.clear();
        self.expert.reset(self.settings.seed);
        if !matches!(self.strategy, Strategy::Wanda { ready: true, .. }) {
            self.current = PruningPattern::dense(&self.structures);
            // Rebuilding cannot fail: the same blocks and calibration were accepted at
            // construction.
            if let Ok(s) = self.fresh_strategy() {
                self.strategy = s;
            }
            self.current_device.update(&self.current);
        }
    }

    fn summary(&self) -> ModelSummary {
        self.backbone.summary()
    }

    fn blocks(&self) -> &[BlockDescriptor] {
        &self.blocks
    }

    fn pattern(&self) -> &PruningPattern {
        &self.current
    }

    fn set_recording(&mut self, on: bool) {
        self.settings.record = on;
        if let Strategy::Eap {
            spare: Some(job), ..
        } = &mut self.strategy
        {
            job.record = on.then(|| Box::new(UpdateRecord::new(&self.structures)));
        }
    }

    fn write_pruning_dump(&self, path: &std::path::Path) -> Result<(), EngineError> {
        write_pruning_dump(path, &self.blocks, &self.records, &self.token_records)
    }

    fn calibrate(
        &mut self,
        observations: &mut dyn Iterator<Item = Observation>,
    ) -> Result<(EnergySet, usize), EngineError> {
        let mut sum = EnergySet::new(&self.structures);
        let mut frame = EnergySet::on(&self.device, &self.structures)?;
        let mut n = 0usize;
        for obs in observations {
            let prepared = self.backbone.prepare(&obs)?;
            frame.clear()?;
            // With the configured token reduction, so that E^(0) sums over the tokens each
            // layer will run on.
            let mut tokens = self.token_reduction(&prepared)?;
            self.backbone
                .forward_tokens(&prepared, LlmPass::Collect(&mut frame), &mut tokens)?;
            frame.read_back()?;
            sum.accumulate(&frame);
            n += 1;
        }
        if n > 0 {
            sum.scale(1.0 / n as f32);
        }
        Ok((sum, n))
    }

    fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), EngineError> {
        Ok(self.expert.set_initial_noise(noise)?)
    }

    fn inspect(&mut self, obs: &Observation) -> Result<Vec<(String, Tensor)>, EngineError> {
        let prepared = self.backbone.prepare(obs)?;
        let output = self.backbone.forward(&prepared, LlmPass::Dense)?;
        let chunk = self.expert.predict(&output)?;
        let mut out = self.backbone.intermediates(&prepared, &output);
        out.extend(self.expert.intermediates(&output));
        let shape = vec![chunk.horizon, chunk.dim];
        let tensor = |v: &[f32]| {
            Tensor::from_f32(shape.clone(), v).map_err(|e| ModelError::Input {
                what: "action chunk".into(),
                expected: format!("{} values", chunk.horizon * chunk.dim),
                found: e.to_string(),
            })
        };
        out.push(("actions.normalized".into(), tensor(&chunk.normalized)?));
        out.push(("actions".into(), tensor(&chunk.actions)?));
        Ok(out)
    }
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}
