//! Environment-aware Adaptive Pruning (`docs/pruning.md`): the similarity trigger that
//! decides *when* the pattern changes, and temporal-consistency pruning that decides *which*
//! MLP channels and attention heads a block keeps; plus the Wanda-sp baseline behind the
//! same pattern type.

pub mod block;
pub mod device_pattern;
pub mod pattern;
pub mod pruner;
mod quantile;
pub mod selection;
pub mod temporal;
pub mod trigger;

pub use block::{BlockDescriptor, BlockId, BlockKind, FinalWeightStats};
pub use device_pattern::{DevicePattern, KeptGroups};
pub use pattern::{EnergySet, PruningPattern};
pub use pruner::{wanda_sp_pattern, PruningAmount, TemporalConsistencyPruner};
pub use quantile::quantile_sorted;
pub use temporal::{BlockPruner, ChannelCountMismatch, GroupStructure, TemporalParams};
pub use trigger::{SimilarityTrigger, TriggerDecision};
