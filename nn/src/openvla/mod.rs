//! What the OpenVLA family (OpenVLA-OFT, CogACT) shares beyond its network: the Prismatic
//! prompt and the dataset statistics that un-normalize its actions.

pub mod prompt;
pub mod statistics;

pub use prompt::{prompt_text, PrismaticPrompt, SPACE_TOKEN};
pub use statistics::{
    Bounds, DatasetStatistics, DatasetStats, NormalizationType, QuantityStats, OFT_RANGE_EPS,
};
