//! `ecovla calibrate`: `E^(0)` per block — the mean channel energies over an episode's
//! frames, every pass dense — written for `[pruning.eap] calibration` /
//! `[pruning.wanda] calibration`.

use std::path::PathBuf;

use ecovla_core::engine::write_calibration;

use crate::episode_source::{cameras_of, EpisodeSource};
use crate::policy_loader::load_policy;
use crate::progress;

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["episode", "synthetic"])))]
pub struct CalibrateArgs {
    /// The config file (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Calibrate on a folder episode.
    #[arg(long)]
    pub episode: Option<PathBuf>,
    /// Calibrate on the first N frames of the synthetic episode (seeded by `model.seed`).
    #[arg(long)]
    pub synthetic: Option<usize>,
    /// Where to write the calibration (safetensors).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &CalibrateArgs) -> anyhow::Result<()> {
    let mut loaded = load_policy(&args.config)?;
    let seed = loaded.config.model.seed;
    let cameras = cameras_of(&loaded.policy.summary());
    let (episode, frames) = match (&args.episode, args.synthetic) {
        (Some(dir), _) => {
            let e = EpisodeSource::open(Some(dir), seed, cameras)?;
            let n = e.len();
            (e, n)
        }
        (None, Some(n)) => (EpisodeSource::synthetic_with_steps(seed, n, cameras), n),
        (None, None) => unreachable!("clap requires --episode or --synthetic"),
    };
    if frames == 0 {
        anyhow::bail!("calibration needs at least one frame");
    }
    println!("calibrating on {frames} frames of {}", episode.describe());
    let bar = progress::bar(frames, "frames");
    let mut error = None;
    let mut observations = (0..frames).map_while(|t| match episode.frame(t) {
        Ok(o) => {
            bar.inc(1);
            Some(o)
        }
        Err(e) => {
            error = Some(e);
            None
        }
    });
    let (energies, n) = loaded.policy.calibrate(&mut observations)?;
    drop(observations);
    bar.finish_and_clear();
    if let Some(e) = error {
        return Err(e);
    }
    write_calibration(&args.out, loaded.policy.blocks(), &energies, n)?;
    println!(
        "wrote {} ({} blocks, mean over {n} frames)",
        args.out.display(),
        loaded.policy.blocks().len()
    );
    Ok(())
}
