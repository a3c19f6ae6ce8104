//! ecovla core: tensors and checkpoint loading, config, and (with the engine issue) the
//! traits, the EAP engine and the I²O orchestrator.
pub mod checkpoint;
pub mod config;
pub mod eap;
pub mod registry;
pub mod tensor;

pub use checkpoint::{Checkpoint, CheckpointError, LoadOptions, NameRemap};
pub use tensor::{DType, Tensor, TensorError};
pub mod blocks;
pub mod engine;
pub mod episode;
pub mod flops;
pub mod model;
pub mod observation;
pub mod orchestration;
pub mod plugin;
pub mod preprocess;
pub mod report;
