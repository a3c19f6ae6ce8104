//! The files a run and a benchmark leave behind — `ecovla run --json` and `ecovla bench
//! --json` — as one type each, so the writer and every reader (`ecovla report`, tests,
//! downstream scripts) agree on them. A contract like [`crate::report`]: fields are added,
//! never renamed; readers accept files written before a field existed (`serde(default)`).

use serde::{Deserialize, Serialize};

use crate::model::ModelSummary;
use crate::report::{RunSummary, StepReport};

/// A stretch of an episode in which the scene does one thing (a synthetic episode's phase).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PhaseSpan {
    /// What the scene does (`still`, `slow_drift`, `fast_motion`, `cut`, `flicker`).
    pub kind: String,
    /// The phase's first step.
    pub start: usize,
    /// Its length in steps.
    pub steps: usize,
}

/// What `ecovla run --json` writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub adapter: String,
    pub method: String,
    pub orchestration: String,
    pub threads: usize,
    /// Where it ran: `cpu (avx512f, 2 threads)`, `wgpu (<adapter>, vulkan)` (empty in
    /// records written before it was recorded).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub device: String,
    /// The episode in words (`synthetic (seed 0, 100 frames, …)`, `folder …`).
    pub episode: String,
    /// The scene phases of a synthetic episode, in order; empty for a recorded one.
    #[serde(default)]
    pub episode_phases: Vec<PhaseSpan>,
    /// The resolved config the run used (every default filled in), as JSON.
    #[serde(default)]
    pub config: Option<serde_json::Value>,
    pub model: ModelSummary,
    pub steps: Vec<StepReport>,
    /// Each step's returned actions, `horizon × dim` row-major (absent in older records).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub actions: Vec<Vec<f32>>,
    pub summary: RunSummary,
}

/// One row of `ecovla bench`: a method at a ratio.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchRow {
    pub method: String,
    pub ratio: f64,
    pub orchestration: String,
    pub dense_step_ms: Option<f64>,
    pub sparse_step_ms: Option<f64>,
    pub all_steps_ms: Option<f64>,
    pub dense_flops: u64,
    pub sparse_flops: Option<u64>,
    /// `none`'s all-steps median over this row's sparse-step median.
    pub speedup_sparse: Option<f64>,
    /// `none`'s all-steps median over this row's all-steps median.
    pub speedup_all: Option<f64>,
    /// dense FLOPs / sparse FLOPs.
    pub flops_ratio: Option<f64>,
    /// `speedup_sparse` of each round.
    pub speedup_sparse_rounds: Vec<f64>,
    pub trigger_rate: f64,
    /// Median over trigger steps of total − (vision + backbone + expert): the pruning cost
    /// the control loop paid (δ for `interleaved`, ≈ T_prune for `sync`).
    pub i2o_delta_ms: Option<f64>,
    pub prune_ms: Option<f64>,
    /// Mean and max over every action of every step of `|a − a_none|` against `none`'s
    /// action on the same frame and round (absent for `none` itself).
    #[serde(default)]
    pub action_diff_mean: Option<f64>,
    #[serde(default)]
    pub action_diff_max: Option<f64>,
    /// Median kept visual tokens per step, for rows with a token reduction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kept_visual_tokens: Option<f64>,
}

/// What `ecovla bench --json` writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchRecord {
    pub adapter: String,
    /// Where the rows ran: `cpu (avx2+fma, 2 threads)`, `wgpu (<adapter>, vulkan)` (empty in
    /// records written before it was recorded).
    #[serde(default)]
    pub device: String,
    pub threads: usize,
    pub steps: usize,
    pub rounds: u32,
    pub results: Vec<BenchRow>,
}
