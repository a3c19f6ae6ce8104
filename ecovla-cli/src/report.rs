//! `ecovla report`: a run's JSON (and, if given, its pruning dump and a benchmark) as one
//! self-contained HTML page (`ecovla-report`).

use std::path::PathBuf;

use ecovla_checkpoint::write_file_atomically;
use ecovla_report::ReportInputs;

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The run's JSON (`ecovla run --json`).
    pub run: PathBuf,
    /// The same run's pruning dump (`ecovla run --dump-pruning`): adds the kept-group maps
    /// and the pattern overlap.
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// A benchmark's JSON (`ecovla bench --json`): adds speedup against FLOPs reduction.
    #[arg(long)]
    pub bench: Option<PathBuf>,
    /// Where to write the HTML page.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &ReportArgs) -> anyhow::Result<()> {
    let inputs = ReportInputs::read(&args.run, args.dump.as_deref(), args.bench.as_deref())?;
    write_file_atomically(&args.out, inputs.render()?.as_bytes())?;
    println!("report: {}", args.out.display());
    Ok(())
}
