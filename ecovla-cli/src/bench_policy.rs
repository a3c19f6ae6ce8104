//! `ecovla bench --config PATH`: pruning methods and ratios side by side in one process, on
//! the same synthetic episode, with speedups against `none` measured in the same run.
//!
//! A method is a pruning method (`none`, `wanda`, `eap`), a token reduction (`fastv`), or
//! both joined by `+` (`eap+fastv`). A row with a token reduction and no pruning has no
//! dense/sparse split — every step is reduced — so its "sparse" columns describe all its
//! steps. Every row reports how far its actions are from `none`'s on the same frames.

use std::path::PathBuf;

use anyhow::Context;
use ecovla_core::config::{Config, DeviceKind, OrchestrationMode, PruningMethod, TokenMethodName};
use ecovla_core::record::{BenchRecord, BenchRow};
use ecovla_core::report::{median_f64, RunSummary, StepReport};

use crate::episode_source::{cameras_of, EpisodeSource};
use crate::policy_loader::build_policy;
use crate::progress;
use crate::run::write_json;

#[derive(clap::Args, Debug)]
pub struct BenchPolicyArgs {
    /// The config file (TOML); its method/ratio/orchestration are overridden per row.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Methods to compare (`none` always runs first, as the baseline): `none`, `wanda`,
    /// `eap`, `fastv`, `vla-cache`, or a pruning method and a token method joined by `+`
    /// (`eap+fastv`, `eap+vla-cache`); their settings come from the config's
    /// `[tokens.fastv]` and `[tokens.vla-cache]`.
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
    /// Rounds: every row (the baseline included) runs the episode once per round, all rows
    /// in lockstep frame by frame, so drifts of a shared machine hit all rows alike; reported
    /// values are medians over the rounds, speedups taken against the same round's baseline.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub rounds: u32,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Run every row on this device instead of the config's `[model] device`.
    #[arg(long, value_enum)]
    pub device: Option<crate::bench_kernels::BenchDevice>,
    /// With `--device wgpu`: only GPU adapters whose name contains this (`[model.wgpu]
    /// adapter`).
    #[arg(long)]
    pub adapter: Option<String>,
}

/// One bench row's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Row {
    method: PruningMethod,
    tokens: TokenMethodName,
    ratio: f64,
    mode: OrchestrationMode,
}

impl Row {
    const BASELINE: Row = Row {
        method: PruningMethod::None,
        tokens: TokenMethodName::None,
        ratio: 0.0,
        mode: OrchestrationMode::Interleaved,
    };

    /// `eap`, `fastv`, `eap+fastv`, …
    fn name(&self) -> String {
        match (self.method, self.tokens) {
            (m, TokenMethodName::None) => m.name().to_string(),
            (PruningMethod::None, TokenMethodName::Fastv) => "fastv".into(),
            (m, TokenMethodName::Fastv) => format!("{}+fastv", m.name()),
            (PruningMethod::None, TokenMethodName::VlaCache) => "vla-cache".into(),
            (m, TokenMethodName::VlaCache) => format!("{}+vla-cache", m.name()),
        }
    }

    /// Every step is reduced (tokens only): no dense/sparse split.
    fn reduces_every_step(&self) -> bool {
        self.method == PruningMethod::None && self.tokens != TokenMethodName::None
    }
}

fn parse_method(s: &str) -> anyhow::Result<(PruningMethod, TokenMethodName)> {
    let mut method = PruningMethod::None;
    let mut tokens = TokenMethodName::None;
    for part in s.split('+').map(str::trim) {
        match part {
            "none" => {}
            "wanda" if method == PruningMethod::None => method = PruningMethod::Wanda,
            "eap" if method == PruningMethod::None => method = PruningMethod::Eap,
            "fastv" if tokens == TokenMethodName::None => tokens = TokenMethodName::Fastv,
            "vla-cache" if tokens == TokenMethodName::None => tokens = TokenMethodName::VlaCache,
            other => anyhow::bail!(
                "unknown method `{other}` in `{s}`; expected none, wanda, eap, fastv, \
                 vla-cache, or a pruning method and one token method joined by `+` (eap+fastv)"
            ),
        }
    }
    Ok((method, tokens))
}

fn parse_mode(s: &str) -> anyhow::Result<OrchestrationMode> {
    match s {
        "interleaved" => Ok(OrchestrationMode::Interleaved),
        "sync" => Ok(OrchestrationMode::Sync),
        other => anyhow::bail!("unknown orchestration `{other}`; expected interleaved or sync"),
    }
}

/// The rows to run, `none` first.
fn plan(args: &BenchPolicyArgs) -> anyhow::Result<Vec<Row>> {
    let mut rows = vec![Row::BASELINE];
    for m in &args.methods {
        let (method, tokens) = parse_method(m.trim())?;
        let row = |ratio, mode| Row {
            method,
            tokens,
            ratio,
            mode,
        };
        if method == PruningMethod::None {
            if tokens != TokenMethodName::None {
                rows.push(row(0.0, OrchestrationMode::Interleaved));
            }
            continue;
        }
        for &r in &args.ratios {
            if !(0.0..1.0).contains(&r) {
                anyhow::bail!("ratio {r} is outside [0, 1)");
            }
            match method {
                PruningMethod::None => {}
                PruningMethod::Wanda => rows.push(row(r, OrchestrationMode::Interleaved)),
                PruningMethod::Eap => {
                    for o in &args.orchestrations {
                        rows.push(row(r, parse_mode(o.trim())?));
                    }
                }
            }
        }
    }
    Ok(rows)
}

/// Mean and max of `|a − b|` over every action of every step, `None` without steps.
#[derive(Debug, Default, Clone, Copy)]
struct ActionDiff {
    sum: f64,
    count: usize,
    max: f64,
}

impl ActionDiff {
    fn add(&mut self, a: &[f32], b: &[f32]) {
        for (x, y) in a.iter().zip(b) {
            let d = (f64::from(*x) - f64::from(*y)).abs();
            self.sum += d;
            self.max = self.max.max(d);
            self.count += 1;
        }
    }

    fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}

pub fn run(args: &BenchPolicyArgs) -> anyhow::Result<()> {
    let path = args
        .config
        .as_ref()
        .context("`ecovla bench` needs --config PATH (or use `ecovla bench kernels`)")?;
    let mut base = Config::load(path)?;
    match args.device {
        Some(crate::bench_kernels::BenchDevice::Cpu) => base.model.device = DeviceKind::Cpu,
        Some(crate::bench_kernels::BenchDevice::Wgpu) => base.model.device = DeviceKind::Wgpu,
        None => {}
    }
    if args.adapter.is_some() {
        base.model.wgpu.adapter.clone_from(&args.adapter);
    }
    let rows = plan(args)?;
    let mut policies = Vec::with_capacity(rows.len());
    for row in &rows {
        let mut cfg = base.clone();
        cfg.pruning.method = row.method;
        cfg.pruning.ratio = row.ratio;
        cfg.orchestration.mode = row.mode;
        cfg.tokens.method = row.tokens;
        policies.push(build_policy(cfg)?);
    }
    let cameras = policies
        .first()
        .map_or(2, |p| cameras_of(&p.policy.summary()));
    let episode = EpisodeSource::synthetic_with_steps(base.model.seed, args.steps, cameras);
    let frames: Vec<_> = (0..args.steps)
        .map(|t| episode.frame(t))
        .collect::<anyhow::Result<_>>()?;
    let threads = policies.first().map_or(0, |p| p.device.threads());
    let device = policies
        .first()
        .map_or_else(String::new, |p| p.device.describe());
    // Each round resets every policy and steps them in lockstep over the same frames (frame
    // t through every row, then frame t + 1): the rows' latencies are measured seconds
    // apart, so a shared machine's drifts hit them alike. Each policy keeps its own state.
    let bar = progress::bar(args.rounds as usize * rows.len() * args.steps, "steps");
    let mut runs: Vec<Vec<Vec<StepReport>>> = vec![Vec::new(); rows.len()];
    let mut diffs = vec![ActionDiff::default(); rows.len()];
    for _ in 0..args.rounds {
        for (loaded, row_runs) in policies.iter_mut().zip(&mut runs) {
            loaded.policy.reset();
            row_runs.push(Vec::with_capacity(frames.len()));
        }
        for obs in &frames {
            let mut baseline_actions = Vec::new();
            for (i, (loaded, row_runs)) in policies.iter_mut().zip(&mut runs).enumerate() {
                let out = loaded.policy.step(obs)?;
                if i == 0 {
                    baseline_actions = out.actions.actions;
                } else {
                    diffs[i].add(&out.actions.actions, &baseline_actions);
                }
                row_runs.last_mut().expect("pushed above").push(out.report);
                bar.inc(1);
            }
        }
    }
    let summaries: Vec<Vec<RunSummary>> = runs
        .iter()
        .map(|r| r.iter().map(|rep| RunSummary::from_steps(rep)).collect())
        .collect();
    let baseline: Vec<Option<f64>> = summaries[0]
        .iter()
        .map(|s| s.latency_ms.all_median)
        .collect();
    let med = |v: Vec<Option<f64>>| median_f64(v.into_iter().flatten().collect());
    let mut results: Vec<BenchRow> = Vec::new();
    for (((row, loaded), (sums, reps)), diff) in rows
        .iter()
        .zip(&policies)
        .zip(summaries.iter().zip(&runs))
        .zip(&diffs)
    {
        let per_round = |f: &dyn Fn(&RunSummary) -> Option<f64>| -> Vec<Option<f64>> {
            sums.iter()
                .zip(&baseline)
                .map(|(s, b)| match (b, f(s)) {
                    (Some(b), Some(v)) if v > 0.0 => Some(b / v),
                    _ => None,
                })
                .collect()
        };
        // The reduced step: sparse steps, or every step of a tokens-only row.
        let all_reduced = row.reduces_every_step();
        let reduced_ms = |s: &RunSummary| {
            if all_reduced {
                s.latency_ms.all_median
            } else {
                s.latency_ms.sparse_median
            }
        };
        let sparse_rounds = per_round(&reduced_ms);
        let s = &sums[0];
        let reduced_flops = if all_reduced {
            s.flops.all_median
        } else {
            s.flops.sparse_median
        };
        results.push(BenchRow {
            method: row.name(),
            ratio: row.ratio,
            orchestration: crate::run::orchestration_name(&loaded.config).into(),
            dense_step_ms: med(sums.iter().map(|s| s.latency_ms.dense_median).collect()),
            sparse_step_ms: med(sums.iter().map(reduced_ms).collect()),
            all_steps_ms: med(sums.iter().map(|s| s.latency_ms.all_median).collect()),
            dense_flops: s.flops.dense,
            sparse_flops: reduced_flops,
            speedup_sparse: med(sparse_rounds.clone()),
            speedup_all: med(per_round(&|s| s.latency_ms.all_median)),
            flops_ratio: reduced_flops.map(|f| s.flops.dense as f64 / f as f64),
            speedup_sparse_rounds: sparse_rounds.into_iter().flatten().collect(),
            trigger_rate: s.trigger_rate,
            i2o_delta_ms: if row.method == PruningMethod::Eap {
                med(sums
                    .iter()
                    .map(|s| s.latency_ms.trigger_overhead_median)
                    .collect())
            } else {
                None
            },
            prune_ms: median_f64(
                reps.iter()
                    .flatten()
                    .filter(|r| r.triggered)
                    .map(|r| r.latency_ms.prune)
                    .collect(),
            ),
            action_diff_mean: diff.mean(),
            action_diff_max: diff.mean().map(|_| diff.max),
            kept_visual_tokens: median_f64(
                reps.iter()
                    .flatten()
                    .filter_map(|r| r.tokens.as_ref())
                    .map(|t| t.kept as f64)
                    .collect(),
            ),
        });
    }
    bar.finish_and_clear();
    println!(
        "ecovla bench: {} on {device} ({} steps per row, {} rounds; medians)",
        base.model.adapter, args.steps, args.rounds
    );
    print!("{}", render(&results));
    if let Some(path) = &args.json {
        write_json(
            path,
            &BenchRecord {
                adapter: base.model.adapter.clone(),
                device,
                threads,
                steps: args.steps,
                rounds: args.rounds,
                results,
            },
        )?;
    }
    Ok(())
}

fn render(rows: &[BenchRow]) -> String {
    let f = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
    let mut out = format!(
        "{:<11} {:>5} {:<12} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9}\n",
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
        "delta ms",
        "|da| mean",
        "|da| max"
    );
    for r in rows {
        out += &format!(
            "{:<11} {:>5.3} {:<12} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8.1} {:>8} {:>9} {:>9}\n",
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
            f(r.action_diff_mean, 5),
            f(r.action_diff_max, 5),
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
            rounds: 1,
            json: None,
            device: None,
            adapter: None,
        }
    }

    #[test]
    fn the_plan_puts_the_baseline_first_and_crosses_methods_ratios_and_modes() {
        let p = plan(&args("none,wanda,eap", "0.25,0.4", "interleaved,sync")).unwrap();
        assert_eq!(p.len(), 1 + 2 + 4);
        assert_eq!(p[0], Row::BASELINE);
        let r = |method, tokens, ratio, mode| Row {
            method,
            tokens,
            ratio,
            mode,
        };
        use OrchestrationMode::{Interleaved, Sync};
        use TokenMethodName::{Fastv, None as NoTokens};
        assert_eq!(p[1], r(PruningMethod::Wanda, NoTokens, 0.25, Interleaved));
        assert_eq!(p[6], r(PruningMethod::Eap, NoTokens, 0.4, Sync));

        // Token reductions: alone once, combined per ratio and mode.
        let p = plan(&args("none,fastv,eap+fastv", "0.25,0.4", "interleaved")).unwrap();
        assert_eq!(p.len(), 1 + 1 + 2);
        assert_eq!(p[1], r(PruningMethod::None, Fastv, 0.0, Interleaved));
        assert_eq!(p[3], r(PruningMethod::Eap, Fastv, 0.4, Interleaved));
        assert_eq!(
            p.iter().map(Row::name).collect::<Vec<_>>(),
            ["none", "fastv", "eap+fastv", "eap+fastv"]
        );
        assert!(p[1].reduces_every_step() && !p[2].reduces_every_step());

        let p = plan(&args("vla-cache,eap+vla-cache", "0.25", "interleaved")).unwrap();
        use TokenMethodName::VlaCache;
        assert_eq!(p[1], r(PruningMethod::None, VlaCache, 0.0, Interleaved));
        assert_eq!(p[2], r(PruningMethod::Eap, VlaCache, 0.25, Interleaved));
        assert_eq!(
            p.iter().map(Row::name).collect::<Vec<_>>(),
            ["none", "vla-cache", "eap+vla-cache"]
        );
    }

    #[test]
    fn bad_method_mode_or_ratio_is_named() {
        let e = plan(&args("eap,magnitude", "0.25", "interleaved")).unwrap_err();
        assert!(e.to_string().contains("magnitude"));
        let e = plan(&args("eap", "0.25", "async")).unwrap_err();
        assert!(e.to_string().contains("async"));
        let e = plan(&args("eap", "1.5", "sync")).unwrap_err();
        assert!(e.to_string().contains("1.5"));
        let e = plan(&args("eap+wanda", "0.25", "sync")).unwrap_err();
        assert!(e.to_string().contains("wanda"), "{e}");
        let e = plan(&args("fastv+vla-cache", "0.25", "sync")).unwrap_err();
        assert!(e.to_string().contains("vla-cache"), "{e}");
    }
}
