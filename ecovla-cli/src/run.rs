//! `ecovla run`: a policy over an episode, step by step, with the per-step reports and the
//! run summary (the engine's report contract).

use std::path::PathBuf;

use anyhow::Context;
use ecovla_checkpoint::write_file_atomically;
use ecovla_core::record::RunRecord;
use ecovla_core::report::RunSummary;
use ecovla_report::{PatternHistory, ReportInputs};
use serde::Serialize;

use crate::episode_source::{cameras_of, EpisodeSource};
use crate::policy_loader::load_policy;
use crate::progress;

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// The config file (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// A folder episode (episode.json + frames per camera); default: the synthetic episode.
    #[arg(long)]
    pub episode: Option<PathBuf>,
    /// Run at most this many steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Write the per-step reports and the summary as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write every sparsity update's energies, history, fused features, scores and kept
    /// groups as safetensors.
    #[arg(long)]
    pub dump_pruning: Option<PathBuf>,
    /// Write the run's report (`ecovla report`: trigger timeline, stage latencies, pattern
    /// maps) as one self-contained HTML page.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let mut loaded = load_policy(&args.config)?;
    let cameras = cameras_of(&loaded.policy.summary());
    let episode = match (&args.episode, args.steps) {
        (None, Some(n)) => {
            EpisodeSource::synthetic_with_steps(loaded.config.model.seed, n, cameras)
        }
        (dir, _) => EpisodeSource::open(dir.as_deref(), loaded.config.model.seed, cameras)?,
    };
    let steps = args.steps.unwrap_or(episode.len()).min(episode.len());
    let summary_model = loaded.policy.summary();
    let cfg = &loaded.config;
    println!(
        "ecovla run: {} ({}), method {}, ratio {}, {} orchestration, on {}",
        cfg.model.adapter,
        cfg.model
            .path
            .as_ref()
            .map_or("built-in demo".into(), |p| p.display().to_string()),
        cfg.pruning.method.name(),
        cfg.pruning.ratio,
        orchestration_name(cfg),
        loaded.device.describe()
    );
    println!("episode: {}", episode.describe());
    if args.dump_pruning.is_some() || args.report.is_some() {
        loaded.policy.set_recording(true);
    }
    let bar = progress::bar(steps, "steps");
    let mut reports = Vec::with_capacity(steps);
    let mut actions = Vec::with_capacity(steps);
    for t in 0..steps {
        let obs = episode.frame(t)?;
        let out = loaded
            .policy
            .step(&obs)
            .with_context(|| format!("step {t}"))?;
        reports.push(out.report);
        actions.push(out.actions.actions);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = RunSummary::from_steps(&reports);
    print!("{}", render_summary(&summary));
    if let Some(path) = &args.dump_pruning {
        loaded.policy.write_pruning_dump(path)?;
        println!("pruning dump: {}", path.display());
    }
    let record = RunRecord {
        adapter: cfg.model.adapter.clone(),
        method: cfg.pruning.method.name().into(),
        orchestration: orchestration_name(cfg).into(),
        threads: loaded.device.threads(),
        device: loaded.device.describe(),
        episode: episode.describe(),
        episode_phases: episode.phases(steps),
        config: Some(serde_json::to_value(cfg)?),
        model: summary_model,
        steps: reports,
        actions,
        summary,
    };
    if let Some(path) = &args.json {
        write_json(path, &record)?;
    }
    if let Some(path) = &args.report {
        // A run without a trigger (method `none`) made no pattern to draw.
        let patterns = match &args.dump_pruning {
            _ if record.summary.triggers == 0 => None,
            Some(dump) => Some(PatternHistory::read(dump)?),
            None => {
                let dir = tempfile::tempdir().context("a temporary folder for the dump")?;
                let dump = dir.path().join("pruning.safetensors");
                loaded.policy.write_pruning_dump(&dump)?;
                Some(PatternHistory::read(&dump)?)
            }
        };
        let inputs = ReportInputs {
            run: record,
            patterns,
            bench: None,
        };
        write_file_atomically(path, inputs.render()?.as_bytes())?;
        println!("report: {}", path.display());
    }
    Ok(())
}

pub fn orchestration_name(cfg: &ecovla_core::config::Config) -> &'static str {
    match cfg.orchestration.mode {
        ecovla_core::config::OrchestrationMode::Interleaved => "interleaved",
        ecovla_core::config::OrchestrationMode::Sync => "sync",
    }
}

/// Writes `value` as pretty JSON, replacing `path` all or nothing.
pub fn write_json(path: &std::path::Path, value: &impl Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    Ok(write_file_atomically(path, text.as_bytes())?)
}

fn ms(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

/// The human summary table.
pub fn render_summary(s: &RunSummary) -> String {
    let gflops = |f: u64| format!("{:.3}", f as f64 / 1e9);
    let mut out = String::new();
    out += &format!("{:<28} {}\n", "steps", s.steps);
    out += &format!(
        "{:<28} {} ({:.1}%)\n",
        "triggers (dense steps)",
        s.triggers,
        100.0 * s.trigger_rate
    );
    out += &format!(
        "{:<28} {}\n",
        "dense step, median ms",
        ms(s.latency_ms.dense_median)
    );
    out += &format!(
        "{:<28} {}\n",
        "sparse step, median ms",
        ms(s.latency_ms.sparse_median)
    );
    out += &format!(
        "{:<28} {}\n",
        "all steps, median ms",
        ms(s.latency_ms.all_median)
    );
    out += &format!(
        "{:<28} {}\n",
        "prune (T_prune), median ms",
        ms(s.latency_ms.prune_median)
    );
    out += &format!(
        "{:<28} {}\n",
        "trigger overhead, median ms",
        ms(s.latency_ms.trigger_overhead_median)
    );
    out += &format!("{:<28} {}\n", "GFLOPs, dense step", gflops(s.flops.dense));
    out += &format!(
        "{:<28} {}\n",
        "GFLOPs, sparse step median",
        s.flops.sparse_median.map_or("-".into(), gflops)
    );
    if let Some(t) = &s.tokens {
        out += &format!(
            "{:<28} {} of {} ({})\n",
            "visual tokens kept, median", t.kept_median, t.visual_median, t.method
        );
        out += &format!(
            "{:<28} {}\n",
            "GFLOPs, all steps median",
            s.flops.all_median.map_or("-".into(), gflops)
        );
    }
    out
}
