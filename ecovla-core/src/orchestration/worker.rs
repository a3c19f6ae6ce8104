//! The long-lived pruning worker of `interleaved` mode: one thread for the whole run,
//! owning the temporal-consistency state, fed through bounded channels.

use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;
use std::time::Instant;

use super::{run_update, OrchestrationError, PruningDone, PruningJob};
use crate::eap::TemporalConsistencyPruner;

pub struct PruningWorker {
    jobs: Option<SyncSender<PruningJob>>,
    done: Receiver<PruningDone>,
    thread: Option<JoinHandle<()>>,
}

impl PruningWorker {
    pub fn spawn(mut pruner: TemporalConsistencyPruner) -> Self {
        let (jobs, job_rx) = sync_channel::<PruningJob>(1);
        let (done_tx, done) = sync_channel::<PruningDone>(1);
        let thread = std::thread::Builder::new()
            .name("ecovla-pruning".into())
            .spawn(move || {
                while let Ok(mut job) = job_rx.recv() {
                    let t0 = Instant::now();
                    run_update(&mut pruner, &mut job);
                    let prune_time = t0.elapsed();
                    if done_tx.send(PruningDone { job, prune_time }).is_err() {
                        break;
                    }
                }
            })
            .expect("spawning the pruning worker thread");
        Self {
            jobs: Some(jobs),
            done,
            thread: Some(thread),
        }
    }

    pub fn send(&mut self, job: PruningJob) -> Result<(), OrchestrationError> {
        let sent = self.jobs.as_ref().map(|tx| tx.send(job).is_ok());
        if sent == Some(true) {
            Ok(())
        } else {
            Err(self.stopped())
        }
    }

    pub fn receive(&mut self) -> Result<PruningDone, OrchestrationError> {
        self.done.recv().map_err(|_| self.stopped())
    }

    /// The worker is gone: join it and report why.
    fn stopped(&mut self) -> OrchestrationError {
        self.jobs = None;
        let reason = match self.thread.take().map(JoinHandle::join) {
            Some(Err(panic)) => panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic payload".into()),
            _ => "it exited".into(),
        };
        OrchestrationError::WorkerStopped(reason)
    }
}

impl Drop for PruningWorker {
    fn drop(&mut self) {
        // Closing the job channel ends the worker's loop.
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
