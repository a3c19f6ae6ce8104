//! `ecovla forward`: one observation through the whole model, every named intermediate
//! tensor written as safetensors (for parity checks against the original implementation).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context};
use ecovla_core::checkpoint::write_safetensors;
use ecovla_core::episode::read_rgb;
use ecovla_core::observation::Observation;
use serde::Deserialize;

use crate::policy_loader::load_policy;

#[derive(clap::Args, Debug)]
pub struct ForwardArgs {
    /// The config file (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// The observation: `{"images": ["third_person.png", "wrist.png"], "state": [...],
    /// "prompt": "..."}`, image paths relative to the JSON file.
    #[arg(long)]
    pub obs: PathBuf,
    /// Where to write the tensors (safetensors).
    #[arg(long)]
    pub dump: PathBuf,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ObservationFile {
    images: Vec<PathBuf>,
    #[serde(default)]
    state: Vec<f32>,
    prompt: String,
}

/// Reads an observation file; image paths resolve against its directory.
pub fn read_observation(path: &Path) -> anyhow::Result<Observation> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let file: ObservationFile = serde_json::from_str(&text).map_err(|e| {
        anyhow!(
            "{}: not an observation file ({e}); expected {{\"images\": [...], \"state\": [...], \"prompt\": \"...\"}}",
            path.display()
        )
    })?;
    if file.images.is_empty() {
        return Err(anyhow!("{}: `images` lists no image", path.display()));
    }
    let base = path.parent().unwrap_or(Path::new(""));
    let images = file
        .images
        .iter()
        .map(|p| read_rgb(&base.join(p)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Observation {
        images,
        state: file.state,
        prompt: file.prompt,
    })
}

pub fn run(args: &ForwardArgs) -> anyhow::Result<()> {
    let mut loaded = load_policy(&args.config)?;
    let obs = read_observation(&args.obs)?;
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
