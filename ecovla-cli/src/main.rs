//! `ecovla`: run, benchmark and inspect VLA policies with environment-aware pruning.

mod bench_kernels;
mod bench_policy;
mod calibrate;
mod devices;
mod episode_source;
mod forward;
mod models;
mod numpy_reference;
mod policy_loader;
mod progress;
mod report;
mod run;
mod serve;

use clap::{Parser, Subcommand};

/// Vision-Language-Action policies from their real checkpoints, made faster by
/// Environment-aware Adaptive Pruning (EAP) and Interleaved Inference Orchestration (I²O).
#[derive(Parser, Debug)]
#[command(name = "ecovla", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Load an adapter from this shared library (an ecovla plugin) in addition to the
    /// static ones; repeatable. `[model] adapter` picks it by the name it exports.
    #[arg(long = "plugin", value_name = "PATH", global = true)]
    plugins: Vec<std::path::PathBuf>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a policy over an episode: per-step reports and a run summary.
    Run(run::RunArgs),
    /// One observation through the model; every intermediate tensor to a safetensors file.
    Forward(forward::ForwardArgs),
    /// Serve the policy over openpi's websocket protocol (metadata, msgpack-numpy
    /// observations → actions), one policy per client; `GET /healthz`
    Serve(serve::ServeArgs),
    /// Compute the calibration energies E^(0) per prunable block over an episode.
    Calibrate(calibrate::CalibrateArgs),
    /// Measure performance: pruning methods side by side (`--config`), or the kernels.
    Bench(Box<BenchArgs>),
    /// List the model adapters this build can run.
    Models(models::ModelsArgs),
    /// The compute devices this build can run on: the CPU (name, SIMD features, caches, the
    /// instruction set and thread count the kernels use) and the GPU adapters wgpu finds.
    Devices(devices::DevicesArgs),
    /// A run's JSON (and its pruning dump, a benchmark) as one self-contained HTML page:
    /// trigger timeline, stage latencies, kept-group maps, pattern overlap, speedups.
    Report(report::ReportArgs),
}

#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
struct BenchArgs {
    #[command(subcommand)]
    kernels: Option<BenchCommand>,
    #[command(flatten)]
    policy: bench_policy::BenchPolicyArgs,
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// GEMM and fused gated-MLP kernels on Llama-2-block shapes: dense, rows-kept and
    /// columns-kept sparsity, f32 and bf16 weights; attention; on the CPU or a GPU.
    Kernels(bench_kernels::BenchKernelsArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    policy_loader::set_cli_plugins(cli.plugins.clone());
    let result = match &cli.command {
        Command::Run(args) => run::run(args),
        Command::Forward(args) => forward::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Bench(bench) => match &**bench {
            BenchArgs {
                kernels: Some(BenchCommand::Kernels(args)),
                ..
            } => bench_kernels::run(args),
            BenchArgs { policy, .. } => bench_policy::run(policy),
        },
        Command::Models(args) => models::run(args),
        Command::Devices(args) => devices::run(args),
        Command::Report(args) => report::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn bench_kernels_and_bench_config_parse_to_different_commands() {
        let cli = Cli::try_parse_from(["ecovla", "bench", "kernels", "--quick"]).unwrap();
        assert!(matches!(
            cli.command,
            Command::Bench(ref b) if matches!(**b, BenchArgs { kernels: Some(_), .. })
        ));
        let cli =
            Cli::try_parse_from(["ecovla", "bench", "--config", "c.toml", "--ratios", "0.25"])
                .unwrap();
        match cli.command {
            Command::Bench(b) => match *b {
                BenchArgs {
                    kernels: None,
                    policy,
                } => assert_eq!(policy.ratios, [0.25]),
                other => panic!("{other:?}"),
            },
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn plugin_is_accepted_by_every_command_and_repeatable() {
        for cmd in [
            &["ecovla", "models"][..],
            &["ecovla", "run", "--config", "c.toml"],
            &[
                "ecovla", "forward", "--config", "c.toml", "--obs", "o", "--dump", "d",
            ],
            &["ecovla", "bench", "--config", "c.toml"],
        ] {
            let mut args = cmd.to_vec();
            args.extend(["--plugin", "a.so", "--plugin", "b.so"]);
            let cli = Cli::try_parse_from(&args).unwrap_or_else(|e| panic!("{args:?}: {e}"));
            assert_eq!(cli.plugins.len(), 2, "{args:?}");
        }
    }

    #[test]
    fn calibrate_requires_an_episode_source() {
        let err = Cli::try_parse_from(["ecovla", "calibrate", "--config", "c.toml", "--out", "o"])
            .unwrap_err();
        assert!(err.to_string().contains("--episode") || err.to_string().contains("--synthetic"));
    }
}
