//! Where `run`, `calibrate` and `bench` take observations from.

use std::path::Path;

use anyhow::Context;
use ecovla_core::model::ModelSummary;
use ecovla_core::observation::Observation;
use ecovla_core::record::PhaseSpan;
use ecovla_episode::{FolderEpisode, SyntheticConfig, SyntheticEpisode};

/// A synthetic scene stream or a recorded folder.
pub enum EpisodeSource {
    Synthetic(SyntheticEpisode),
    Folder(FolderEpisode),
}

/// The cameras a model reads, as its summary states them (dimension `cameras`); a model
/// that does not say gets the standard synthetic episode's two (third-person, wrist).
pub fn cameras_of(summary: &ModelSummary) -> usize {
    summary
        .dim("cameras")
        .unwrap_or(SyntheticConfig::standard(0).cameras)
}

impl EpisodeSource {
    /// The folder at `dir`, or else the standard synthetic episode seeded by `seed`, with
    /// `cameras` views.
    pub fn open(dir: Option<&Path>, seed: u64, cameras: usize) -> anyhow::Result<Self> {
        Ok(match dir {
            Some(d) => Self::Folder(
                FolderEpisode::open(d)
                    .with_context(|| format!("opening episode {}", d.display()))?,
            ),
            None => {
                let mut c = SyntheticConfig::standard(seed);
                c.cameras = cameras;
                Self::Synthetic(SyntheticEpisode::new(c))
            }
        })
    }

    /// A synthetic episode of at least `steps` frames (the standard phases, repeated) with
    /// `cameras` views.
    pub fn synthetic_with_steps(seed: u64, steps: usize, cameras: usize) -> Self {
        let mut c = SyntheticConfig::standard(seed);
        c.cameras = cameras;
        let base = c.phases.clone();
        while c.steps() < steps {
            c.phases.extend(base.iter().copied());
        }
        Self::Synthetic(SyntheticEpisode::new(c))
    }

    pub fn len(&self) -> usize {
        match self {
            Self::Synthetic(e) => e.len(),
            Self::Folder(e) => e.len(),
        }
    }

    pub fn frame(&self, t: usize) -> anyhow::Result<Observation> {
        Ok(match self {
            Self::Synthetic(e) => e.frame(t),
            Self::Folder(e) => e.frame(t)?,
        })
    }

    /// The scene phases of a synthetic episode's first `steps` frames; none for a folder.
    pub fn phases(&self, steps: usize) -> Vec<PhaseSpan> {
        let Self::Synthetic(e) = self else {
            return Vec::new();
        };
        let end = steps.min(e.len());
        let mut start = 0;
        let mut out = Vec::new();
        for p in &e.config().phases {
            if start >= end {
                break;
            }
            out.push(PhaseSpan {
                kind: p.kind.name().into(),
                start,
                steps: p.steps.min(end - start),
            });
            start += p.steps;
        }
        out
    }

    pub fn describe(&self) -> String {
        match self {
            Self::Synthetic(e) => format!(
                "synthetic (seed {}, {} frames, {} cameras {}×{})",
                e.config().seed,
                e.len(),
                e.config().cameras,
                e.config().width,
                e.config().height
            ),
            Self::Folder(e) => format!("folder {} ({} frames)", e.root().display(), e.len()),
        }
    }
}
