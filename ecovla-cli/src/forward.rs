//! `ecovla forward`: one observation through the whole model, every named intermediate
//! tensor written as safetensors (for parity checks against the original implementation).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context};
use ecovla_checkpoint::{write_safetensors, Checkpoint};
use ecovla_episode::read_observation;
use ecovla_kernels::tensor::Tensor;

use crate::policy_loader::load_policy;

#[derive(clap::Args, Debug)]
pub struct ForwardArgs {
    /// The config file (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// The observation: `{"images": ["third_person.png", "wrist.png"], "state": [...],
    /// "prompt": "..."}`, image paths relative to the JSON file, `null` for an absent camera.
    #[arg(long)]
    pub obs: PathBuf,
    /// Where to write the tensors (safetensors).
    #[arg(long)]
    pub dump: PathBuf,
    /// The initial noise of a sampling expert (π0.5's flow matching, CogACT's diffusion), so the run is
    /// comparable with a reference run: a safetensors file holding one float tensor (or one
    /// named `noise`) of shape `[horizon, action_dim]` or `[1, horizon, action_dim]`.
    #[arg(long, value_name = "PATH")]
    pub noise: Option<PathBuf>,
}

/// The noise tensor of `path`: the one named `noise`, or the file's only tensor.
fn read_noise(path: &Path) -> anyhow::Result<Tensor> {
    let ckpt = Checkpoint::open(path)?;
    let names: Vec<&str> = ckpt.names().collect();
    let name = if ckpt.contains("noise") {
        "noise".to_string()
    } else {
        match names.as_slice() {
            [only] => only.to_string(),
            _ => {
                return Err(anyhow!(
                    "{}: expected one tensor or one named `noise`, found {} ({})",
                    path.display(),
                    names.len(),
                    names.join(", ")
                ))
            }
        }
    };
    Ok(ckpt.get(&name)?.clone())
}

pub fn run(args: &ForwardArgs) -> anyhow::Result<()> {
    let mut loaded = load_policy(&args.config)?;
    let obs = read_observation(&args.obs)?;
    if let Some(path) = &args.noise {
        let noise = read_noise(path)?;
        loaded
            .policy
            .set_initial_noise(&noise)
            .with_context(|| format!("--noise {}", path.display()))?;
    }
    let tensors = loaded.policy.inspect(&obs)?;
    let metadata = HashMap::from([
        ("format".to_string(), "ecovla-forward".to_string()),
        ("adapter".to_string(), loaded.config.model.adapter.clone()),
    ]);
    write_safetensors(&args.dump, &tensors, metadata)?;
    for (name, t) in &tensors {
        println!("{name:<22} {:<5} {:?}", t.dtype().name(), t.shape());
    }
    println!("wrote {}", args.dump.display());
    Ok(())
}
