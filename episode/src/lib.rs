//! Episode sources: where a run's observations come from — a deterministic synthetic scene
//! stream, or a recorded folder of frames.

pub mod folder;
pub mod observation_file;
pub mod synthetic;

pub use folder::{
    decode_rgb, read_rgb, write_png, EpisodeError, FolderEpisode, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE,
};
pub use observation_file::read_observation;
pub use synthetic::{Phase, PhaseAt, PhaseKind, SyntheticConfig, SyntheticEpisode};
