//! [`CogactExpert`]: the cognition feature → an action chunk, as CogACT's `predict_action`
//! samples it (`microsoft/CogACT: vla/cogactvla.py`; `docs/architectures.md`, CogACT):
//!
//! ```text
//! x_T ~ N(0, I)  (T × A; seeded, or given: `ecovla forward --noise`)
//! for t in 90, 80, …, 0            DDIM over the 100-step squaredcos_cap_v2 schedule, η = 0
//!     [ε_c; ε_u] = DiT(x_t, t, [cognition; uncondition])    ONE call, a batch of two
//!     ε = ε_u + s·(ε_c − ε_u)                              s = cfg_scale (1.5)
//!     x_{t−Δ} = ddim_step(x_t, ε)
//! normalized = clip(x_0, −1, 1), gripper (dim 6) = 0 if < 0.5 else 1
//! actions    = where(mask, 0.5·(normalized + 1)·(q99 − q01) + q01, normalized)
//! ```
//!
//! The DiT runs in f32 (upstream keeps it f32 outside the VLM's autocast). In an episode,
//! the adaptive ensemble ([`crate::ensemble`]) turns each chunk into the one action executed.

use ecovla_core::model::{ActionChunk, ActionExpert, Module, ModuleVisitor};
use ecovla_core::ModelError;
use ecovla_kernels::{ops, Device, Tensor, View};
use ecovla_nn::openvla::Bounds;
use ecovla_nn::sampling::{ClassifierFreeGuidance, DdimSampler, DdimSchedule, NoiseSource};

use crate::dit::{Dit, DitWorkspace};
use crate::ensemble::AdaptiveEnsemble;

/// The stream id of the initial noise (`NoiseSource` state = seed ^ stream).
const NOISE_STREAM: u64 = 0xC06A_C7D1_7000_0001;
/// The gripper dimension `predict_action` binarizes.
pub const GRIPPER_DIM: usize = 6;

/// What the LLM hands the expert: its last hidden state at the cognition position.
#[derive(Debug, Clone)]
pub struct CogactHidden {
    /// The last row of `hidden_states[-1]` (after the final norm), `1 × hidden`: the only
    /// row the last layer computes.
    pub last: Tensor,
}

impl CogactHidden {
    /// The cognition feature, `1 × hidden`: the last position (the `</s>` token).
    pub fn cognition(&self) -> Result<View<'_>, ModelError> {
        let s = self.last.view().row_count();
        Ok(self.last.rows(s.saturating_sub(1)..s)?)
    }
}

/// How the expert samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplerSettings {
    pub ddim_steps: usize,
    pub cfg_scale: f32,
}

impl Default for SamplerSettings {
    /// The deploy scripts' values (`cfg_scale=1.5, use_ddim=True, num_ddim_steps=10`).
    fn default() -> Self {
        Self {
            ddim_steps: 10,
            cfg_scale: 1.5,
        }
    }
}

/// One sample's trajectory, kept for `ecovla forward --dump` and the parity tests.
#[derive(Debug, Clone, Default)]
struct Trace {
    noise: Vec<f32>,
    eps_cond_first: Vec<f32>,
    eps_uncond_first: Vec<f32>,
    eps_first: Vec<f32>,
    /// x before each step and the final sample: `(steps + 1) × T × A`.
    xs: Vec<f32>,
}

/// The DiT, the DDIM sampler with guidance, and the post-processing.
pub struct CogactExpert {
    device: Device,
    dit: Dit,
    sampler: DdimSampler,
    guidance: ClassifierFreeGuidance,
    settings: SamplerSettings,
    noise: NoiseSource,
    bounds: Bounds,
    ensemble: Option<AdaptiveEnsemble>,
    /// `[cognition; uncondition]` (or the cognition alone without guidance).
    conditions: Tensor,
    /// Their embeddings, once per sample.
    embedded: Tensor,
    /// `t_embedder(t)` of each sampling step (depends on the schedule only; filled on the
    /// first sample, once the weights are prepared).
    timestep_embeddings: Vec<Tensor>,
    pair: Tensor,
    ws: DitWorkspace,
    /// x before each sampling step, and the first step's `[ε pair; ε]`, on the device.
    trace_xs: Tensor,
    trace_first: Tensor,
    last: Option<Trace>,
}

impl CogactExpert {
    pub fn new(
        device: &Device,
        dit: Dit,
        settings: SamplerSettings,
        bounds: Bounds,
        ensemble: Option<AdaptiveEnsemble>,
        seed: u64,
    ) -> Result<Self, ModelError> {
        let schedule = DdimSchedule::cogact(settings.ddim_steps)?;
        let cfg = *dit.config();
        if bounds.dim() != cfg.action_dim {
            return Err(ModelError::Input {
                what: "action statistics".into(),
                expected: format!("{} dimensions (the DiT's action_dim)", cfg.action_dim),
                found: bounds.dim().to_string(),
            });
        }
        if cfg.action_dim <= GRIPPER_DIM {
            return Err(ModelError::Input {
                what: "DiT action_dim".into(),
                expected: format!("more than {GRIPPER_DIM} (the gripper is dimension 6)"),
                found: cfg.action_dim.to_string(),
            });
        }
        if let Some(e) = &ensemble {
            if e.horizon() > cfg.horizon {
                return Err(ModelError::Input {
                    what: "model.ensemble.horizon".into(),
                    expected: format!("at most the chunk length {}", cfg.horizon),
                    found: e.horizon().to_string(),
                });
            }
        }
        Ok(Self {
            device: device.clone(),
            dit,
            sampler: DdimSampler::new(schedule),
            guidance: ClassifierFreeGuidance::new(settings.cfg_scale),
            settings,
            noise: NoiseSource::new(seed, NOISE_STREAM),
            bounds,
            ensemble,
            conditions: Tensor::default(),
            embedded: Tensor::default(),
            timestep_embeddings: Vec::new(),
            pair: Tensor::default(),
            ws: DitWorkspace::default(),
            trace_xs: Tensor::default(),
            trace_first: Tensor::default(),
            last: None,
        })
    }

    pub fn dit(&self) -> &Dit {
        &self.dit
    }

    pub fn settings(&self) -> SamplerSettings {
        self.settings
    }

    pub fn ensemble(&self) -> Option<&AdaptiveEnsemble> {
        self.ensemble.as_ref()
    }

    pub fn bounds(&self) -> &Bounds {
        &self.bounds
    }

    /// Sequences per DiT call: 2 with guidance, else 1.
    fn sequences(&self) -> usize {
        if self.guidance.is_enabled() {
            2
        } else {
            1
        }
    }

    /// Samples the normalized chunk from `noise` given the cognition feature.
    fn sample(&mut self, cognition: View<'_>, noise: Vec<f32>) -> Result<Trace, ModelError> {
        let device = self.device.clone();
        let cfg = *self.dit.config();
        let (t_len, a) = (cfg.horizon, cfg.action_dim);
        let n = self.sequences();
        self.conditions.resize(&device, &[n, cfg.cond_dim])?;
        ops::copy(&device, cognition, self.conditions.rows_mut(0..1)?)
            .map_err(ModelError::kernel("cogact.cognition"))?;
        if n == 2 {
            ops::copy_values(
                &device,
                self.dit.uncondition(),
                self.conditions.rows_mut(1..2)?,
            )
            .map_err(ModelError::kernel("cogact.uncondition"))?;
        }
        self.dit
            .embed_conditions(&device, self.conditions.view(), &mut self.embedded)?;
        if self.timestep_embeddings.is_empty() {
            self.timestep_embeddings = self
                .sampler
                .schedule()
                .sampling_order()
                .map(|(_, t)| self.dit.timestep_embedding(&device, t))
                .collect::<Result<_, _>>()?;
        }
        self.pair.resize(&device, &[n * t_len, a])?;
        // The sample stays on the device; the trace is recorded there by copies (x before
        // each step, the first step's ε) and read back once, after the loop.
        let steps = self.sampler.schedule().len();
        self.trace_xs.resize(&device, &[steps * t_len, a])?;
        self.trace_first.resize(&device, &[(n + 1) * t_len, a])?;
        let mut x = Tensor::from_f32(vec![t_len, a], &noise)?.to_device(&device)?;
        let (dit, guidance, ws, pair, embedded, t_embs) = (
            &self.dit,
            self.guidance,
            &mut self.ws,
            &mut self.pair,
            &self.embedded,
            &self.timestep_embeddings,
        );
        let (trace_xs, trace_first) = (&mut self.trace_xs, &mut self.trace_first);
        self.sampler
            .sample(&device, &mut x, |s, _t, x_t, mut eps| {
                ops::copy(&device, x_t, trace_xs.rows_mut(s * t_len..(s + 1) * t_len)?)
                    .map_err(ModelError::kernel("cogact.trace"))?;
                dit.eps(
                    &device,
                    t_embs[s].view(),
                    embedded.view(),
                    x_t,
                    ws,
                    pair.view_mut(),
                )?;
                if n == 2 {
                    guidance.combine_pair(&device, pair.view(), eps.reborrow())?;
                } else {
                    ops::copy(&device, pair.view(), eps.reborrow())
                        .map_err(ModelError::kernel("cogact.eps"))?;
                }
                if s == 0 {
                    ops::copy(&device, pair.view(), trace_first.rows_mut(0..n * t_len)?)
                        .map_err(ModelError::kernel("cogact.trace"))?;
                    ops::copy(
                        &device,
                        eps.as_view(),
                        trace_first.rows_mut(n * t_len..(n + 1) * t_len)?,
                    )
                    .map_err(ModelError::kernel("cogact.trace"))?;
                }
                Ok(())
            })?;
        let size = t_len * a;
        let mut xs = self.trace_xs.to_f32_vec()?;
        xs.extend(x.to_f32_vec()?);
        let first = self.trace_first.to_f32_vec()?;
        Ok(Trace {
            noise,
            eps_cond_first: first[..size].to_vec(),
            eps_uncond_first: if n == 2 {
                first[size..2 * size].to_vec()
            } else {
                Vec::new()
            },
            eps_first: first[n * size..].to_vec(),
            xs,
        })
    }

    /// The chunk of a final sample: clip, gripper binarization, un-normalization.
    fn finish(&self, raw: &[f32]) -> ActionChunk {
        let cfg = self.dit.config();
        let a = cfg.action_dim;
        let normalized: Vec<f32> = raw
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = v.clamp(-1.0, 1.0);
                if i % a == GRIPPER_DIM {
                    if v < 0.5 {
                        0.0
                    } else {
                        1.0
                    }
                } else {
                    v
                }
            })
            .collect();
        let mut actions = vec![0.0; normalized.len()];
        self.bounds.unnormalize(&normalized, 0.0, &mut actions);
        ActionChunk {
            horizon: cfg.horizon,
            dim: a,
            actions,
            normalized,
        }
    }

    /// The final sample of the last prediction (before the clip).
    fn last_raw(&self) -> Option<&[f32]> {
        let cfg = self.dit.config();
        let size = cfg.horizon * cfg.action_dim;
        self.last.as_ref().map(|t| &t.xs[t.xs.len() - size..])
    }
}

impl ActionExpert for CogactExpert {
    type Input = CogactHidden;

    fn predict(&mut self, hidden: &CogactHidden) -> Result<ActionChunk, ModelError> {
        let cfg = *self.dit.config();
        let noise = self.noise.next(cfg.horizon, cfg.action_dim)?;
        let device = self.device.clone();
        let cognition = hidden.cognition()?;
        let trace = device.install(|| self.sample(cognition, noise))?;
        self.last = Some(trace);
        Ok(self.finish(self.last_raw().expect("just set")))
    }

    fn flops(&self, _: &CogactHidden) -> u64 {
        let cfg = self.dit.config();
        let n = self.sequences();
        let per_step = self.dit.flops(n)
            + 3 * (cfg.horizon * cfg.action_dim) as u64 // guidance
            + 6 * (cfg.horizon * cfg.action_dim) as u64; // the DDIM update
        self.dit.condition_flops(n) + per_step * self.sampler.schedule().len() as u64
    }

    fn reset(&mut self, seed: u64) {
        self.noise.reseed(seed);
        if let Some(e) = &mut self.ensemble {
            e.reset();
        }
    }

    fn episode_action(&mut self, chunk: ActionChunk) -> Result<ActionChunk, ModelError> {
        Ok(match &mut self.ensemble {
            Some(e) => e.push(chunk),
            None => chunk,
        })
    }

    /// `noise`: `[T, A]` or `[1, T, A]` (upstream's `noise` shape), any float dtype.
    fn set_initial_noise(&mut self, noise: &Tensor) -> Result<(), ModelError> {
        let cfg = self.dit.config();
        let (t, a) = (cfg.horizon, cfg.action_dim);
        let fits = match noise.shape() {
            [x, y] => (*x, *y) == (t, a),
            [1, x, y] => (*x, *y) == (t, a),
            _ => false,
        };
        if !fits || !noise.dtype().is_float() {
            return Err(ModelError::Input {
                what: "initial noise".into(),
                expected: format!("a float tensor of shape [{t}, {a}] or [1, {t}, {a}]"),
                found: format!("{} {:?}", noise.dtype().name(), noise.shape()),
            });
        }
        self.noise.set_override(noise.to_f32_vec()?, t, a)
    }

    fn intermediates(&self, hidden: &CogactHidden) -> Vec<(String, Tensor)> {
        let Some(trace) = &self.last else {
            return Vec::new();
        };
        let cfg = self.dit.config();
        let (t, a) = (cfg.horizon, cfg.action_dim);
        let mut v = Vec::new();
        let mut push = |name: &str, shape: Vec<usize>, data: &[f32]| {
            if let Ok(x) = Tensor::from_f32(shape, data) {
                v.push((name.to_string(), x));
            }
        };
        if let Ok(c) = hidden.cognition() {
            if let Ok(c) = c.to_f32_vec() {
                push("cognition", vec![1, c.len()], &c);
            }
        }
        push("noise", vec![t, a], &trace.noise);
        push("dit.eps_cond.first", vec![t, a], &trace.eps_cond_first);
        if !trace.eps_uncond_first.is_empty() {
            push("dit.eps_uncond.first", vec![t, a], &trace.eps_uncond_first);
        }
        push("dit.eps.first", vec![t, a], &trace.eps_first);
        let steps = trace.xs.len() / (t * a);
        push("ddim.x", vec![steps, t, a], &trace.xs);
        if let Some(raw) = self.last_raw() {
            push("actions.raw", vec![t, a], raw);
        }
        v
    }
}

impl Module for CogactExpert {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        self.dit.visit(v)
    }
}
