//! ecovla core: what every architecture and every front end shares — the traits a model
//! implements ([`model`]), the engine that runs any backbone/expert pair with the configured
//! pruning ([`engine`]), Environment-aware Adaptive Pruning ([`eap`]), Interleaved Inference
//! Orchestration ([`orchestration`]), the TOML config ([`config`]), step reports
//! ([`report`]), FLOPs accounting ([`flops`]) and the adapter registry ([`registry`]).
//!
//! Building blocks (decoder layers, vision towers, preprocessing, samplers) live in
//! `ecovla-nn`, checkpoint I/O in `ecovla-checkpoint`, tensors, devices and ops in
//! `ecovla-kernels`, the plugin ABI in `ecovla-plugin`.

pub mod config;
pub mod eap;
pub mod engine;
pub mod error;
pub mod flops;
pub mod model;
pub mod observation;
pub mod orchestration;
pub mod record;
pub mod registry;
pub mod report;
pub mod tokens;

pub use error::{EngineError, ModelError};
