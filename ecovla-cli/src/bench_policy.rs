//! `ecovla bench --config PATH`: pruning methods and ratios side by side in one process, on
//! the same synthetic episode, with speedups against `none` measured in the same run.

use std::path::PathBuf;

use anyhow::Context;
use ecovla_core::config::{Config, OrchestrationMode, PruningMethod};
use ecovla_core::report::{median_f64, RunSummary, StepReport};
use serde::Serialize;

use crate::episode_source::EpisodeSource;
use crate::policy_loader::build_policy;
use crate::progress;
use crate::run::write_json;

#[derive(clap::Args, Debug)]
pub struct BenchPolicyArgs {
    /// The config file (TOML); its method/ratio/orchestration are overridden per row.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Methods to compare (`none` always runs first, as the baseline).
    #[arg(long, value_delimiter = ',', default_value = "none,wanda,eap")]
    pub methods: Vec<String>,
    /// Pruning ratios for `wanda` and `eap`.
    #[arg(long, value_delimiter = ',', default_value = "0.25,0.4")]
    pub ratios: Vec<f64>,
    /// Orchestration modes for `eap` (`interleaved`, `sync`).
    #[arg(long, value_delimiter = ',', default_value = "interleaved,sync")]
    pub orchestrations: Vec<String>,
    /// Steps per row (of the synthetic episode).
    #[arg(long, default_value_t = 40)]
    pub steps: usize,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One row: a method at a ratio.
#[derive(Debug, Clone, Serialize)]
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
    pub trigger_rate: f64,
    /// Median over trigger steps of total − (vision + backbone + expert): the pruning cost
    /// the control loop paid (δ for `interleaved`, ≈ T_prune for `sync`).
    pub i2o_delta_ms: Option<f64>,
    pub prune_ms: Option<f64>,
}

#[derive(Serialize)]
struct BenchJson<'a> {
    adapter: &'a str,
    threads: usize,
    steps: usize,
    results: &'a [BenchRow],
}

fn parse_method(s: &str) -> anyhow::Result<PruningMethod> {
    match s {
        "none" => Ok(PruningMethod::None),
        "wanda" => Ok(PruningMethod::Wanda),
        "eap" => Ok(PruningMethod::Eap),
        other => anyhow::bail!("unknown method `{other}`; expected none, wanda or eap"),
    }
}

fn parse_mode(s: &str) -> anyhow::Result<OrchestrationMode> {
    match s {
        "interleaved" => Ok(OrchestrationMode::Interleaved),
        "sync" => Ok(OrchestrationMode::Sync),
        other => anyhow::bail!("unknown orchestration `{other}`; expected interleaved or sync"),
    }
}

/// The rows to run, `none` first.
fn plan(args: &BenchPolicyArgs) -> anyhow::Result<Vec<(PruningMethod, f64, OrchestrationMode)>> {
    let mut rows = vec![(PruningMethod::None, 0.0, OrchestrationMode::Interleaved)];
    for m in &args.methods {
        let method = parse_method(m.trim())?;
        for &r in &args.ratios {
            if !(0.0..1.0).contains(&r) {
                anyhow::bail!("ratio {r} is outside [0, 1)");
            }
            match method {
                PruningMethod::None => {}
                PruningMethod::Wanda => rows.push((method, r, OrchestrationMode::Interleaved)),
                PruningMethod::Eap => {
                    for o in &args.orchestrations {
                        rows.push((method, r, parse_mode(o.trim())?));
                    }
                }
            }
        }
    }
    Ok(rows)
}

pub fn run(args: &BenchPolicyArgs) -> anyhow::Result<()> {
    let path = args
        .config
        .as_ref()
        .context("`ecovla bench` needs --config PATH (or use `ecovla bench kernels`)")?;
    let base = Config::load(path)?;
    let rows = plan(args)?;
    let episode = EpisodeSource::synthetic_with_steps(base.model.seed, args.steps);
    let frames: Vec<_> = (0..args.steps)
        .map(|t| episode.frame(t))
        .collect::<anyhow::Result<_>>()?;
    let mut results: Vec<BenchRow> = Vec::new();
    let mut threads = 0;
    let mut baseline_all = None;
    let bar = progress::bar(rows.len() * args.steps, "steps");
    for (method, ratio, mode) in rows {
        let mut cfg = base.clone();
        cfg.pruning.method = method;
        cfg.pruning.ratio = ratio;
        cfg.orchestration.mode = mode;
        let mut loaded = build_policy(cfg)?;
        threads = loaded.cpu.threads();
        let mut reports: Vec<StepReport> = Vec::with_capacity(frames.len());
        for obs in &frames {
            reports.push(loaded.policy.step(obs)?.report);
            bar.inc(1);
        }
        let s = RunSummary::from_steps(&reports);
        let all = s.latency_ms.all_median;
        if method == PruningMethod::None {
            baseline_all = all;
        }
        let speed = |v: Option<f64>| match (baseline_all, v) {
            (Some(b), Some(v)) if v > 0.0 => Some(b / v),
            _ => None,
        };
        results.push(BenchRow {
            method: method.name().into(),
            ratio,
            orchestration: crate::run::orchestration_name(&loaded.config).into(),
            dense_step_ms: s.latency_ms.dense_median,
            sparse_step_ms: s.latency_ms.sparse_median,
            all_steps_ms: all,
            dense_flops: s.flops.dense,
            sparse_flops: s.flops.sparse_median,
            speedup_sparse: speed(s.latency_ms.sparse_median),
            speedup_all: speed(all),
            flops_ratio: s
                .flops
                .sparse_median
                .map(|f| s.flops.dense as f64 / f as f64),
            trigger_rate: s.trigger_rate,
            i2o_delta_ms: if method == PruningMethod::Eap {
                s.latency_ms.trigger_overhead_median
            } else {
                None
            },
            prune_ms: median_f64(
                reports
                    .iter()
                    .filter(|r| r.triggered)
                    .map(|r| r.latency_ms.prune)
                    .collect(),
            ),
        });
    }
    bar.finish_and_clear();
    println!(
        "ecovla bench: {} ({} threads, {} steps per row, medians)",
        base.model.adapter, threads, args.steps
    );
    print!("{}", render(&results));
    if let Some(path) = &args.json {
        write_json(
            path,
            &BenchJson {
                adapter: &base.model.adapter,
                threads,
                steps: args.steps,
                results: &results,
            },
        )?;
    }
    Ok(())
}

fn render(rows: &[BenchRow]) -> String {
    let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
    let mut out = format!(
        "{:<6} {:>5} {:<12} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
        "method",
        "ratio",
        "orch",
        "dense ms",
        "sparse ms",
        "all ms",
        "FLOPs x",
        "sp. x",
        "all x",
        "trig %",
        "delta ms"
    );
    for r in rows {
        out += &format!(
            "{:<6} {:>5.3} {:<12} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8.1} {:>8}\n",
            r.method,
            r.ratio,
            r.orchestration,
            f(r.dense_step_ms, 2),
            f(r.sparse_step_ms, 2),
            f(r.all_steps_ms, 2),
            f(r.flops_ratio, 3),
            f(r.speedup_sparse, 3),
            f(r.speedup_all, 3),
            100.0 * r.trigger_rate,
            f(r.i2o_delta_ms, 3),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(methods: &str, ratios: &str, orch: &str) -> BenchPolicyArgs {
        BenchPolicyArgs {
            config: None,
            methods: methods.split(',').map(String::from).collect(),
            ratios: ratios.split(',').map(|r| r.parse().unwrap()).collect(),
            orchestrations: orch.split(',').map(String::from).collect(),
            steps: 4,
            json: None,
        }
    }

    #[test]
    fn the_plan_puts_the_baseline_first_and_crosses_methods_ratios_and_modes() {
        let p = plan(&args("none,wanda,eap", "0.25,0.4", "interleaved,sync")).unwrap();
        assert_eq!(p.len(), 1 + 2 + 4);
        assert_eq!(p[0].0, PruningMethod::None);
        assert_eq!(
            p[1],
            (PruningMethod::Wanda, 0.25, OrchestrationMode::Interleaved)
        );
        assert_eq!(p[6], (PruningMethod::Eap, 0.4, OrchestrationMode::Sync));
    }

    #[test]
    fn bad_method_mode_or_ratio_is_named() {
        let e = plan(&args("eap,magnitude", "0.25", "interleaved")).unwrap_err();
        assert!(e.to_string().contains("magnitude"));
        let e = plan(&args("eap", "0.25", "async")).unwrap_err();
        assert!(e.to_string().contains("async"));
        let e = plan(&args("eap", "1.5", "sync")).unwrap_err();
        assert!(e.to_string().contains("1.5"));
    }
}
