//! Checkpoints off the training thread: the loop encodes each one and posts the bytes; a
//! tokio task writes them (temporary file, sync, rename) while training goes on.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use crate::checkpoint::{self, CheckpointView, Counters, DistributedPart};
use crate::config::TrainConfig;
use crate::learner::Learner;
use crate::metrics::Evaluation;
use crate::run::{PolicyIo, checkpoint_bytes};
use crate::transport::TransportStats;

use super::status::LearnerStatus;
use super::{DistributedError, EvaluateOn, TrainingLink};

/// One checkpoint, encoded on the training thread.
pub(super) struct CheckpointFiles {
    pub(super) step: u64,
    pub(super) updates: u64,
    pub(super) weights: Vec<u8>,
    pub(super) state: Vec<u8>,
}

/// Checkpoints handed from the training thread to the writer task. A checkpoint posted
/// while an older one still waits replaces it (the newest is the one worth having), so
/// the training thread never waits for the disk, and at most two encoded checkpoints
/// (one being written, one waiting) exist besides the live state.
#[derive(Default)]
pub(super) struct CheckpointQueue {
    pub(super) slot: Mutex<Slot>,
    /// Wakes the writer task.
    pub(super) posted: tokio::sync::Notify,
    /// Wakes a training thread waiting for the writer to finish ([`CheckpointSink::flush`]).
    pub(super) idle: Condvar,
}

#[derive(Default)]
pub(super) struct Slot {
    pub(super) pending: Option<CheckpointFiles>,
    pub(super) writing: bool,
    /// The training thread is done: the writer ends once nothing is pending.
    pub(super) closed: bool,
    pub(super) failed: Option<String>,
}

impl CheckpointQueue {
    pub(super) fn lock(&self) -> MutexGuard<'_, Slot> {
        // A panic elsewhere cannot leave the slot inconsistent: it holds plain values.
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// The training thread's end of the queue; dropping it lets the writer finish.
pub(super) struct CheckpointSink(pub(super) Arc<CheckpointQueue>);

/// Longest wait for the writer at the end of a run.
pub(super) const FLUSH_TIMEOUT: Duration = Duration::from_secs(120);

impl CheckpointSink {
    /// Hand a checkpoint to the writer; fails if an earlier one could not be written.
    pub(super) fn post(&self, files: CheckpointFiles) -> Result<(), DistributedError> {
        let mut slot = self.0.lock();
        if let Some(e) = &slot.failed {
            return Err(DistributedError::CheckpointWrite(e.clone()));
        }
        slot.pending = Some(files);
        drop(slot);
        self.0.posted.notify_one();
        Ok(())
    }

    /// Wait until every posted checkpoint is on disk (before the end-of-run files, which
    /// rewrite `checkpoint.safetensors`, and before reporting success).
    pub(super) fn flush(&self) -> Result<(), DistributedError> {
        let deadline = Instant::now() + FLUSH_TIMEOUT;
        let mut slot = self.0.lock();
        while (slot.pending.is_some() || slot.writing) && slot.failed.is_none() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(DistributedError::CheckpointWrite(format!(
                    "the checkpoint writer did not finish within {FLUSH_TIMEOUT:?}"
                )));
            }
            slot = self
                .0
                .idle
                .wait_timeout(slot, left)
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
        match &slot.failed {
            Some(e) => Err(DistributedError::CheckpointWrite(e.clone())),
            None => Ok(()),
        }
    }
}

impl Drop for CheckpointSink {
    fn drop(&mut self) {
        self.0.lock().closed = true;
        self.0.posted.notify_one();
    }
}

/// The writer task: writes each checkpoint taken from the queue (weights first, then
/// `state.bin`, each atomically) on tokio's blocking pool, until the training thread is
/// done and nothing is left. Ends with the first failure.
pub(super) async fn write_checkpoints(
    queue: Arc<CheckpointQueue>,
    dir: PathBuf,
    status: Arc<LearnerStatus>,
) -> Result<u64, String> {
    let mut written = 0u64;
    loop {
        let files = {
            let mut slot = queue.lock();
            match slot.pending.take() {
                Some(files) => {
                    slot.writing = true;
                    Some(files)
                }
                None if slot.closed => return Ok(written),
                None => None,
            }
        };
        let Some(files) = files else {
            // A post between the check and this wait left a permit: no wake-up is lost.
            queue.posted.notified().await;
            continue;
        };
        let (step, updates) = (files.step, files.updates);
        let target = dir.clone();
        let result = tokio::task::spawn_blocking(move || {
            checkpoint::write_files(
                &target,
                &[
                    (checkpoint::WEIGHTS_FILE, &files.weights),
                    (checkpoint::STATE_FILE, &files.state),
                ],
            )
        })
        .await;
        let failure = match result {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(e.to_string()),
            Err(e) => Some(format!("the writer thread failed: {e}")),
        };
        let mut slot = queue.lock();
        slot.writing = false;
        if let Some(e) = &failure {
            slot.failed = Some(e.clone());
            slot.pending = None;
        }
        drop(slot);
        queue.idle.notify_all();
        if let Some(e) = failure {
            tracing::error!("checkpoint at step {step} not written: {e}");
            return Err(e);
        }
        status.checkpoint.store(step + 1, Ordering::Relaxed);
        tracing::debug!(step, updates, "checkpoint written");
        written += 1;
    }
}

/// The current state as checkpoint files (encoded here, on the training thread).
pub(super) fn checkpoint_files(
    cfg: &TrainConfig,
    io: &PolicyIo,
    table_hash: u64,
    counters: Counters,
    last_eval: Option<&Evaluation>,
    view: CheckpointView<'_>,
) -> Result<CheckpointFiles, DistributedError> {
    let weights = checkpoint_bytes(view.learner.agent(), cfg, io, table_hash, counters.step)?;
    let updates = view.learner.updates();
    let state = checkpoint::state_bytes(cfg, counters, last_eval, view)?;
    Ok(CheckpointFiles {
        step: counters.step,
        updates,
        weights,
        state,
    })
}

/// The learner's state between transitions, for a checkpoint.
pub(super) struct Snapshot<'a> {
    pub(super) learner: &'a Learner,
    pub(super) policy_io: &'a PolicyIo,
    pub(super) table_hash: u64,
    pub(super) stats: &'a TransportStats,
    pub(super) last_eval: &'a Evaluation,
    pub(super) wall_s: f64,
    pub(super) evaluate_on: EvaluateOn,
}

impl TrainingLink {
    pub(super) fn checkpoint(
        &self,
        cfg: &TrainConfig,
        s: Snapshot<'_>,
    ) -> Result<(), DistributedError> {
        let files = checkpoint_files(
            cfg,
            s.policy_io,
            s.table_hash,
            Counters {
                step: s.stats.inserted,
                episodes: 0,
                wall_s: s.wall_s,
            },
            (s.last_eval.step > 0).then_some(s.last_eval),
            CheckpointView {
                learner: s.learner,
                actor: None,
                distributed: Some(DistributedPart {
                    transport: s.stats,
                    evaluate_on_env_server: s.evaluate_on == EvaluateOn::EnvServer,
                }),
            },
        )?;
        self.checkpoints.post(files)
    }
}
