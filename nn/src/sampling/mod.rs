//! The samplers of iterative action experts, each reproducing its upstream bit for bit:
//!
//! - [`flow`]: flow matching by Euler steps from `t = 1` to `t = 0`, as LeRobot's π0.5
//!   (`huggingface/lerobot: src/lerobot/policies/common/flow_matching.py`,
//!   `euler_integrate`);
//! - [`ddim`]: deterministic DDIM (η = 0) over a respaced `squaredcos_cap_v2` schedule, as
//!   CogACT (`microsoft/CogACT: action_model/gaussian_diffusion.py`, `respace.py`,
//!   `__init__.py`, with the arguments of `action_model/action_model.py`);
//! - [`guidance`]: classifier-free guidance of an ε prediction, as CogACT's DiT
//!   (`microsoft/CogACT: action_model/models.py`, `forward_with_cfg`);
//!
//! and their initial noise, [`noise`]: π0.5's seeded generator (adapters/pi05/src/model.rs)
//! with an override.
//!
//! Precision, decided here: a sample and every per-element update are f32, one rounding
//! per upstream PyTorch op, in upstream's op order ([`ecovla_kernels::ops::axpy`],
//! [`ecovla_kernels::ops::ddim_step`], [`ecovla_kernels::ops::cfg_combine`]); what upstream
//! computes in Python floats or numpy float64 — the Euler times and step, the diffusion
//! schedule and its coefficient tables, the Box–Muller transform — is computed in f64 and
//! rounded to f32 where upstream converts it. The network is the adapter's: each sampler
//! calls a closure once per step with the current sample and a buffer for its output.

pub mod ddim;
pub mod flow;
pub mod guidance;
pub mod noise;

pub use ddim::{DdimSampler, DdimSchedule};
pub use flow::EulerSampler;
pub use guidance::ClassifierFreeGuidance;
pub use noise::{splitmix64, NoiseSource, SplitMix64};
