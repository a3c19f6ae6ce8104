//! Interleaved Inference Orchestration (`docs/pruning.md`).
//!
//! Two streams. The inference stream runs the step; on a trigger its dense pass leaves the
//! per-block energies in an [`EnergySet`]. The pruning stream fuses, scores and selects —
//! in `interleaved` mode on a long-lived worker thread while the action expert runs, in
//! `sync` mode inline after the step — and the new pattern becomes current for step t+1
//! by one swap.
//!
//! Buffers, decided once here: the energy set, a spare pattern with its device form
//! ([`DevicePattern`], rebuilt on the pruning stream too) and (when recording) an update
//! record travel to the pruning stream *by move* inside a [`PruningJob`] and come
//! back inside the result; `sync_channel(1)` queues hold at most one message and do not
//! allocate per message. So neither stream allocates per step, and the inference stream
//! can never observe a half-written pattern: it owns the current pattern exclusively and
//! only ever swaps in a buffer the pruning stream has finished and handed back.
//!
//! Both modes run the same [`TemporalConsistencyPruner::update`] on the same inputs, so
//! they produce identical patterns; only the time at which the work happens differs.

mod record;
mod worker;

pub use record::{BlockRecord, UpdateRecord};

use std::time::{Duration, Instant};

use thiserror::Error;

use crate::config::OrchestrationMode;
use crate::eap::{DevicePattern, EnergySet, PruningPattern, TemporalConsistencyPruner};
use worker::PruningWorker;

/// What travels to the pruning stream and back.
#[derive(Debug)]
pub struct PruningJob {
    pub energies: EnergySet,
    /// Receives the new pattern.
    pub pattern: PruningPattern,
    /// Receives the new pattern's kept lists on the model's device, built here so that
    /// the inference stream's part of an update is the swap alone.
    pub device_pattern: DevicePattern,
    /// Receives the update's intermediate quantities when recording.
    pub record: Option<Box<UpdateRecord>>,
}

/// A finished job: the same buffers, now holding the result, and the pruning time.
#[derive(Debug)]
pub struct PruningDone {
    pub job: PruningJob,
    /// Wall time of fusion, scoring, selection and building the device pattern on the
    /// pruning stream (`T_prune`).
    pub prune_time: Duration,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum OrchestrationError {
    #[error("the pruning worker stopped unexpectedly (it panicked: {0})")]
    WorkerStopped(String),
    #[error("a sparsity update was finished without one being started")]
    NothingPending,
    #[error("a sparsity update was started while another is still pending")]
    AlreadyPending,
}

/// Runs sparsity updates on the pruning stream of the configured mode.
pub enum Orchestrator {
    Sync {
        pruner: Box<TemporalConsistencyPruner>,
        pending: Option<PruningJob>,
    },
    Interleaved {
        worker: PruningWorker,
        pending: bool,
    },
}

impl Orchestrator {
    pub fn new(mode: OrchestrationMode, pruner: TemporalConsistencyPruner) -> Self {
        match mode {
            OrchestrationMode::Sync => Orchestrator::Sync {
                pruner: Box::new(pruner),
                pending: None,
            },
            OrchestrationMode::Interleaved => Orchestrator::Interleaved {
                worker: PruningWorker::spawn(pruner),
                pending: false,
            },
        }
    }

    pub fn mode(&self) -> OrchestrationMode {
        match self {
            Orchestrator::Sync { .. } => OrchestrationMode::Sync,
            Orchestrator::Interleaved { .. } => OrchestrationMode::Interleaved,
        }
    }

    /// Hands a dense pass's energies to the pruning stream. Interleaved: the worker starts
    /// now, concurrently with whatever the inference stream does next (the action expert).
    /// Sync: nothing runs until [`Orchestrator::finish`].
    pub fn start(&mut self, job: PruningJob) -> Result<(), OrchestrationError> {
        match self {
            Orchestrator::Sync { pending, .. } => {
                if pending.is_some() {
                    return Err(OrchestrationError::AlreadyPending);
                }
                *pending = Some(job);
                Ok(())
            }
            Orchestrator::Interleaved { worker, pending } => {
                if *pending {
                    return Err(OrchestrationError::AlreadyPending);
                }
                worker.send(job)?;
                *pending = true;
                Ok(())
            }
        }
    }

    /// Waits for the started update and returns its buffers with the new pattern.
    /// Sync: runs the update here, serially.
    pub fn finish(&mut self) -> Result<PruningDone, OrchestrationError> {
        match self {
            Orchestrator::Sync { pruner, pending } => {
                let mut job = pending.take().ok_or(OrchestrationError::NothingPending)?;
                let t0 = Instant::now();
                run_update(pruner, &mut job);
                Ok(PruningDone {
                    job,
                    prune_time: t0.elapsed(),
                })
            }
            Orchestrator::Interleaved { worker, pending } => {
                if !*pending {
                    return Err(OrchestrationError::NothingPending);
                }
                *pending = false;
                worker.receive()
            }
        }
    }
}

/// The pruning stream's work, identical in both modes.
fn run_update(pruner: &mut TemporalConsistencyPruner, job: &mut PruningJob) {
    pruner.update(&job.energies, &mut job.pattern);
    job.device_pattern.update(&job.pattern);
    if let Some(record) = job.record.as_mut() {
        record.fill(pruner, &job.energies);
    }
}

#[cfg(test)]
mod tests;
