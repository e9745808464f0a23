//! Distributed training: the learner process of a run. Actors (separate processes) step
//! env-servers and publish transitions over iceoryx2; this process inserts them into the
//! replay buffer, trains with the rate limiter (`updates_per_step` updates per inserted
//! transition after the warm-up, as in serial mode) and broadcasts the policy.
//!
//! The same run directory as serial mode is written (the end of a run is shared code,
//! [`crate::train`]'s). The periodic evaluations are scored where [`EvaluateOn`] says: on a
//! local simulator of the same problem, which the learner builds from the registry (the
//! default: free, and the same numbers as the simulator's env-server), or on the run's
//! env-server through a machine of its own ([`EVALUATION_ACTOR_ID`]), as a real machine
//! needs. Either way the reference optimum and the gap come from the model, so a problem
//! lcrl has no model of cannot be trained. `transport.json` beside it records what arrived
//! from each actor (counts, incarnations and last sequence numbers, gaps, duplicates,
//! restarts, transitions lost with a killed learner). An actor restarted under its id is a
//! later incarnation whose sequence numbers start afresh ([`TransportStats::arrival`]).
//! Actors register first (the learner serves `lcrl/R/register`, which also keeps a second
//! learner off the run), and only a registered sender's well-formed, finite, in-bounds
//! transitions are inserted ([`crate::admission`]); the others are counted by reason.
//!
//! Lockstep (`lockstep = true`): the policy is published after every inserted transition,
//! and each actor waits for the weights accounting for its last transition. With one actor
//! (id 0) the run reproduces the serial run with the same seed bit for bit: the actor
//! takes the serial actor's random stream and reseeds its env-server machine with the
//! serial env's seed (both sent in the policy header), and the learner inserts, samples
//! and updates in the serial order.
//!
//! **Process shape.** [`train_distributed`] runs a tokio runtime on the calling thread for
//! supervision — signals ([`lcrl_proto::wake::terminated`]), the periodic status line, and
//! the checkpoint writer — and the training loop on a std thread of its own, which owns
//! every iceoryx2 port (ipc ports are not `Send`). The training thread encodes each
//! checkpoint and hands the bytes over; the writer task writes them (temporary file, sync,
//! rename) while training goes on.
//!
//! **Checkpoints and resuming.** Every `checkpoint_every` updates (and at the end, and on
//! SIGINT/SIGTERM) the learner writes serial mode's pair, `checkpoint.safetensors` and
//! `state.bin`, the latter with the runtime's counters ([`crate::checkpoint::RuntimeState`]).
//! `resume` continues the run in `out` from it: same step and update counts, replay buffer,
//! generators, and the checkpoint's weights published first under the checkpoint's version.
//! Actors that outlived the killed learner reconnect by themselves; what they had sent it
//! after its checkpoint died with it, so the first sequence jump of each actor after a
//! resume is counted as `lost_at_restart`, not as a gap.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use lcrl_actor::remote::{Rejoin, RemoteEnv, RemoteError, into_client_error, server_lost};
use lcrl_agents::Agent;
use lcrl_physics::{Env, EnvError, EnvSpec, Step};
use lcrl_proto::iceoryx2::port::listener::ListenerWaitError;
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections;
use lcrl_proto::iceoryx2::prelude::PortFactory as _;
use lcrl_proto::register::{self, ServerRefused};
use lcrl_proto::runtime::{self, PolicyHeader, RunSettings, RuntimeError, RuntimeServiceNames};
use lcrl_proto::{ClientError, EnvClient, ModelSpec, RunId, Status, Termination};

use crate::admission::{self, Refusal, Registry};
use crate::budget::{Candidate, StepBudget};
use crate::checkpoint::{self, CheckpointError, CheckpointView, Counters, DistributedPart};
use crate::config::TrainConfig;
use crate::config::seeds;
use crate::intake::Intake;
use crate::learner::Learner;
use crate::metrics::Evaluation;
use crate::pareto::ParetoError;
use crate::train::{
    LogProgress, PolicyIo, Progress, RunEnd, Setup, Summary, TrainError, agent_shape,
    checkpoint_bytes, finish_run, setup,
};
use crate::transport::{Arrival, TransportStats};

#[derive(Debug, thiserror::Error)]
pub enum DistributedError {
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("{0}")]
    Mismatch(String),
    /// SIGINT/SIGTERM; with checkpoints on, the state at `step` is in `state.bin`.
    #[error("interrupted at step {step}{}", if *checkpointed { " (checkpoint written: continue with --resume)" } else { "" })]
    Interrupted { step: u64, checkpointed: bool },
    /// A checkpoint could not be written; training stops rather than run on unprotected.
    #[error("writing a checkpoint: {0}")]
    CheckpointWrite(String),
    /// Another learner holds the run (its registration server exists and is alive).
    #[error(
        "run {run} already has a learner (another learner process serves its registrations); \
         stop it first, or give this one another --run-id"
    )]
    LearnerPresent { run: String },
    /// `--actor-wait-s`: no actor was alive for that long.
    #[error("run {run}: no live actor for {waited:?} (--actor-wait-s); {who}")]
    ActorsGone {
        run: String,
        waited: Duration,
        /// Which actors are gone, or that none ever registered.
        who: String,
    },
    /// The process's own machinery failed (the runtime, the training thread).
    #[error("learner supervision: {0}")]
    Supervision(String),
    /// `--evaluate-on env-server`: the env-server could not serve the evaluation due at
    /// `step`; `cause` is the error of the evaluation's failed reset or step (a refusal by
    /// the server's machine protection, or the lost server's), `outcome` what the learner did.
    #[error(
        "evaluation at step {step} on env-server {problem} of run {run} failed: {cause}; {outcome}"
    )]
    Evaluation {
        step: u64,
        problem: String,
        run: String,
        cause: Box<ClientError>,
        outcome: String,
    },
}

impl From<RemoteError> for DistributedError {
    fn from(e: RemoteError) -> Self {
        match e {
            RemoteError::Client(e) => Self::Client(e),
            RemoteError::Runtime(e) => Self::Runtime(e),
            RemoteError::Mismatch(m) => Self::Mismatch(m),
            other => Self::Supervision(other.to_string()),
        }
    }
}

/// Where the learner scores its periodic evaluations (metrics.csv, the summary's final
/// evaluation, the gap to the reference optimum).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum EvaluateOn {
    // The variants' doc lines are `--help` text (clap's possible values).
    /// The learner's own model of the problem: free, and for lcrl's simulator the same
    /// numbers the env-server would give
    #[default]
    Model,
    /// The run's env-server, on a machine of its own (actor id 2^64 - 2 while training,
    /// 2^64 - 3 for `learner evaluate`): what a real machine needs, the policy being
    /// judged where it will run
    EnvServer,
}

impl EvaluateOn {
    /// The command line's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Model => "model",
            Self::EnvServer => "env-server",
        }
    }
}

/// The actor id of the learner's handshake with the env-server: it sends no request, so the
/// server keeps no machine for it.
pub const HANDSHAKE_ACTOR_ID: u64 = u64::MAX;

/// The actor id under which the learner evaluates on the env-server (`--evaluate-on
/// env-server`). The server keeps one machine per actor id: actors number from 0 and the
/// handshake has [`HANDSHAKE_ACTOR_ID`], so this machine is the evaluation's alone, and the
/// actors' episodes and protection state are not disturbed by it.
pub const EVALUATION_ACTOR_ID: u64 = u64::MAX - 1;

/// Evaluations restarted after a lost env-server (or a watchdog-voided episode), at most,
/// before the run fails: a server that keeps going away mid-evaluation is none to score on.
const EVALUATION_RESTARTS: u32 = 3;

/// Longest single attempt to rejoin a lost env-server (between attempts the loop reads the
/// termination flag).
const RECONNECT_SLICE: Duration = Duration::from_secs(1);
/// With no transition arriving for this long, the learner publishes its policy again with
/// the steps it still wants: actors that used up their share of the budget wait for one.
const BUDGET_REFRESH: Duration = Duration::from_millis(100);
/// An actor not heard from for this long is idle: once the step budget is all granted, its
/// unused grant goes to the others.
const IDLE: Duration = Duration::from_secs(2);

impl From<lcrl_agents::replay::ReplayError> for DistributedError {
    fn from(e: lcrl_agents::replay::ReplayError) -> Self {
        Self::Train(e.into())
    }
}

impl From<lcrl_agents::AgentError> for DistributedError {
    fn from(e: lcrl_agents::AgentError) -> Self {
        Self::Train(e.into())
    }
}

impl From<crate::metrics::FileError> for DistributedError {
    fn from(e: crate::metrics::FileError) -> Self {
        DistributedError::Train(e.into())
    }
}

impl From<CheckpointError> for DistributedError {
    fn from(e: CheckpointError) -> Self {
        Self::Train(e.into())
    }
}

/// How this learner joins its run.
#[derive(Debug, Clone)]
pub struct DistributedOptions {
    pub run: RunId,
    /// Publish after every inserted transition; actors wait for it.
    pub lockstep: bool,
    /// Publish the policy every this many updates (lockstep: after every transition).
    pub publish_every: u64,
    /// How long to wait for the env-server's spec.
    pub timeout: Duration,
    /// Write a resumable checkpoint every this many updates, at the end and on
    /// interruption; 0: only the final weights.
    pub checkpoint_every: u64,
    /// Continue the run in `out` from its `state.bin` instead of starting one.
    pub resume: bool,
    /// Interval of the status line (step, updates/s, policy version, actors, checkpoint).
    pub status_every: Duration,
    /// Where evaluations are scored; `None`: the model for a new run, the checkpoint's
    /// choice for a resumed one (a given choice that differs from it is refused).
    pub evaluate_on: Option<EvaluateOn>,
    /// End the run with [`DistributedError::ActorsGone`] after this long without a live
    /// actor; `None`: wait for actors without limit (the status line says it is waiting).
    pub actor_wait: Option<Duration>,
}

impl DistributedOptions {
    /// A fresh run with the defaults: no lockstep, publish after every update, no
    /// checkpoints, a status line every 10 s.
    pub fn new(run: RunId) -> Self {
        Self {
            run,
            lockstep: false,
            publish_every: 1,
            timeout: Duration::from_secs(60),
            checkpoint_every: 0,
            resume: false,
            status_every: Duration::from_secs(10),
            evaluate_on: None,
            actor_wait: None,
        }
    }
}

type TransitionSubscriber = lcrl_proto::iceoryx2::port::subscriber::Subscriber<
    lcrl_proto::iceoryx2::prelude::ipc::Service,
    runtime::TransitionMsg,
    (),
>;

/// Top up the actors' step grants in `header` ([`StepBudget`]). When a grant is released
/// (its actor dead or restarted), the subscriber is drained into the intake first, so that
/// what that actor sent counts as held; otherwise the subscriber's bounded buffer stays the
/// backpressure on actors that run ahead.
fn set_budget(
    header: &mut PolicyHeader,
    budget: &mut StepBudget,
    inserted: u64,
    intake: &mut Intake,
    subscriber: &TransitionSubscriber,
    candidates: &[Candidate],
) -> Result<(), RuntimeError> {
    if budget.may_release(candidates) {
        loop {
            match subscriber.receive() {
                Ok(Some(sample)) => intake.push(*sample.payload()),
                Ok(None) => break,
                Err(e) => {
                    return Err(RuntimeError::Ipc {
                        during: "receiving transitions".into(),
                        reason: format!("{e:?}"),
                    });
                }
            }
        }
    }
    budget.grant(header, inserted, intake.len() as u64, candidates);
    Ok(())
}

/// Which actors the learner can place in the step budget, and where.
struct Placement {
    /// A resumed learner does not know how far the actors that outlived its predecessor
    /// went: it places each once it hears from it.
    resuming: bool,
    /// Actors heard from since this process started.
    heard: BTreeSet<u64>,
    /// Incarnations that registered with this process.
    registered_here: BTreeSet<(u64, u64)>,
}

impl Placement {
    /// The live registered incarnations (`gone`: ids whose process is gone), each with the
    /// last sequence number this learner has seen of it, 0 for one that sent nothing yet.
    fn candidates(&self, stats: &TransportStats, liveness: &Liveness) -> Vec<Candidate> {
        let now = Instant::now();
        stats
            .registry
            .actors
            .iter()
            .filter(|(id, _)| !liveness.gone.contains(id))
            .map(|(&actor_id, r)| {
                let taken = match stats.incarnation.get(&actor_id) {
                    Some(&seen) if seen == r.incarnation => (!self.resuming
                        || self.heard.contains(&actor_id))
                    .then(|| stats.last_sequence.get(&actor_id).copied().unwrap_or(0)),
                    // Registered, nothing heard yet: a new incarnation starts at 0.
                    _ => (!self.resuming
                        || self.registered_here.contains(&(actor_id, r.incarnation)))
                    .then_some(0),
                };
                Candidate {
                    actor_id,
                    incarnation: r.incarnation,
                    taken,
                    idle: liveness
                        .last_heard
                        .get(&actor_id)
                        .is_none_or(|t| now.duration_since(*t) >= IDLE),
                }
            })
            .collect()
    }
}

/// The training thread's counters, read by the status line.
#[derive(Debug, Default)]
struct LearnerStatus {
    inserted: AtomicU64,
    updates: AtomicU64,
    /// Registered actors whose process is alive.
    actors: AtomicU64,
    /// Since when no actor has been alive (ms since the Unix epoch, +1; 0 while one is).
    alone_since: AtomicU64,
    /// The registered actors whose process is gone ("0, 1"), for the status line.
    gone: Mutex<String>,
    /// Step of the last checkpoint on disk, +1 (0: none yet).
    checkpoint: AtomicU64,
}

impl LearnerStatus {
    /// "2 actors alive", or, with none, since when the learner has waited and who is gone.
    fn actors_line(&self) -> String {
        let alive = self.actors.load(Ordering::Relaxed);
        let since = self.alone_since.load(Ordering::Relaxed);
        if alive > 0 || since == 0 {
            let s = if alive == 1 { "" } else { "s" };
            return format!("{alive} actor{s} alive");
        }
        let since_ms = since - 1;
        let now_ms = unix_ms();
        let gone = self.gone.lock().unwrap_or_else(PoisonError::into_inner);
        let who = match gone.as_str() {
            "" => "no actor registered yet".to_string(),
            ids => format!("gone: actor {ids}"),
        };
        format!(
            "0 actors alive, waiting since {} UTC ({:.0} s; {who})",
            utc_clock(since_ms),
            now_ms.saturating_sub(since_ms) as f64 / 1000.0
        )
    }
}

/// Milliseconds since the Unix epoch.
fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// The time of day (UTC, HH:MM:SS) of `ms` since the Unix epoch.
fn utc_clock(ms: u64) -> String {
    let s = ms / 1000 % 86_400;
    format!("{:02}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// How often the training loop looks at which actors are alive.
const LIVENESS_EVERY: Duration = Duration::from_millis(500);

/// An actor whose process the learner does not know (it registered with a killed
/// predecessor after its last checkpoint) counts as alive this long after its last
/// transition.
const HEARD_RECENTLY: Duration = Duration::from_secs(10);

/// Which actors are alive, for the status line and `--actor-wait-s`.
struct Liveness {
    next_look: Instant,
    /// When the last live actor was seen (the learner's start, before any).
    alone_since: Option<(Instant, u64)>,
    last_heard: BTreeMap<u64, Instant>,
    /// Registered actor ids whose process was gone at the last look.
    gone: BTreeSet<u64>,
}

impl Liveness {
    fn new() -> Self {
        Self {
            next_look: Instant::now(),
            alone_since: Some((Instant::now(), unix_ms())),
            last_heard: BTreeMap::new(),
            gone: BTreeSet::new(),
        }
    }

    /// Every [`LIVENESS_EVERY`]: count the live actors into `status`; fails once no actor
    /// has been alive for `options.actor_wait`.
    fn look(
        &mut self,
        registry: &Registry,
        status: &LearnerStatus,
        options: &DistributedOptions,
    ) -> Result<(), DistributedError> {
        let now = Instant::now();
        if now < self.next_look {
            return Ok(());
        }
        self.next_look = now + LIVENESS_EVERY;
        let heard = |id| {
            self.last_heard
                .get(&id)
                .is_some_and(|t| now.duration_since(*t) < HEARD_RECENTLY)
        };
        let (alive, gone) = registry.liveness(heard);
        status.actors.store(alive.len() as u64, Ordering::Relaxed);
        let gone_text = gone
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", ");
        *status.gone.lock().unwrap_or_else(PoisonError::into_inner) = gone_text.clone();
        self.gone = gone.into_iter().collect();
        if !alive.is_empty() {
            self.alone_since = None;
            status.alone_since.store(0, Ordering::Relaxed);
            return Ok(());
        }
        let (since, since_ms) = *self.alone_since.get_or_insert((now, unix_ms()));
        if status.alone_since.load(Ordering::Relaxed) == 0 {
            tracing::warn!(
                "run {}: no live actor ({}); waiting for one",
                options.run,
                match gone_text.as_str() {
                    "" => "none registered".to_string(),
                    ids => format!("actor {ids} gone"),
                }
            );
        }
        status.alone_since.store(since_ms + 1, Ordering::Relaxed);
        match options.actor_wait {
            Some(limit) if now.duration_since(since) >= limit => {
                Err(DistributedError::ActorsGone {
                    run: options.run.to_string(),
                    waited: limit,
                    who: match gone_text.as_str() {
                        "" => "no actor ever registered".to_string(),
                        ids => format!("actors gone: {ids} (their processes have exited)"),
                    },
                })
            }
            _ => Ok(()),
        }
    }
}

/// One checkpoint, encoded on the training thread.
struct CheckpointFiles {
    step: u64,
    updates: u64,
    weights: Vec<u8>,
    state: Vec<u8>,
}

/// Checkpoints handed from the training thread to the writer task. A checkpoint posted
/// while an older one still waits replaces it (the newest is the one worth having), so
/// the training thread never waits for the disk, and at most two encoded checkpoints
/// (one being written, one waiting) exist besides the live state.
#[derive(Default)]
struct CheckpointQueue {
    slot: Mutex<Slot>,
    /// Wakes the writer task.
    posted: tokio::sync::Notify,
    /// Wakes a training thread waiting for the writer to finish ([`CheckpointSink::flush`]).
    idle: Condvar,
}

#[derive(Default)]
struct Slot {
    pending: Option<CheckpointFiles>,
    writing: bool,
    /// The training thread is done: the writer ends once nothing is pending.
    closed: bool,
    failed: Option<String>,
}

impl CheckpointQueue {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        // A panic elsewhere cannot leave the slot inconsistent: it holds plain values.
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// The training thread's end of the queue; dropping it lets the writer finish.
struct CheckpointSink(Arc<CheckpointQueue>);

/// Longest wait for the writer at the end of a run.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(120);

impl CheckpointSink {
    /// Hand a checkpoint to the writer; fails if an earlier one could not be written.
    fn post(&self, files: CheckpointFiles) -> Result<(), DistributedError> {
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
    fn flush(&self) -> Result<(), DistributedError> {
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
async fn write_checkpoints(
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

/// What the training thread shares with the supervision.
struct TrainingLink {
    checkpoints: CheckpointSink,
    status: Arc<LearnerStatus>,
}

/// Check the env-server's spec against the learner's local model of the problem. Waits
/// up to `options.timeout` for the server, in slices, so that SIGINT/SIGTERM meanwhile ends
/// the wait at once ([`DistributedError::Interrupted`]) in a process that took the signals
/// over (`termination`).
pub(crate) fn handshake(
    options: &DistributedOptions,
    cfg: &TrainConfig,
    local: &lcrl_physics::EnvSpec,
    termination: Option<Termination>,
) -> Result<(), DistributedError> {
    const SLICE: Duration = Duration::from_millis(250);
    let deadline = Instant::now() + options.timeout;
    let client = loop {
        if termination.is_some_and(|t| t.requested()) {
            return Err(DistributedError::Interrupted {
                step: 0,
                checkpointed: false,
            });
        }
        let left = deadline.saturating_duration_since(Instant::now());
        match EnvClient::connect(
            &options.run,
            &cfg.problem,
            HANDSHAKE_ACTOR_ID,
            left.min(SLICE),
        ) {
            Ok(client) => break client,
            Err(ClientError::NoServer { problem, run, .. }) if left <= SLICE => {
                return Err(ClientError::NoServer {
                    problem,
                    run,
                    waited: options.timeout,
                }
                .into());
            }
            Err(ClientError::NoServer { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    };
    let remote = client.spec();
    let model = ModelSpec {
        problem: &local.problem,
        objective: cfg.objective.name(),
        obs_dim: local.obs_dim,
        action_dim: local.action_dim,
        observable_names: &local.observable_names,
        objective_names: &local.objective_names,
        table_hash: local.table_hash,
    };
    remote
        .check_model(
            &format!("env-server {}", remote.problem),
            &model,
            &format!("learner {}", cfg.problem),
        )
        .map_err(|e| DistributedError::Mismatch(e.to_string()))?;
    let p = &remote.protection;
    let protected = p.max_step_change.is_some()
        || p.max_change_per_s.is_some()
        || p.energy_interlock_margin.is_some();
    // A protected CEBAF machine (its state is its setting) starts every episode where it
    // stands, in band: a policy that reads the start state learns it there alone.
    if protected && cfg.td3.state_input && remote.state_dim == remote.action_dim {
        tracing::warn!(
            "the env-server protects its machine, so every episode starts where the machine \
             stands, in band; with td3.state_input = true the policy learns its start state \
             there alone, and the evaluation's starts over the whole unit ball may find it \
             out of band. The reward does not depend on the start state: td3.state_input = \
             false avoids this (docs/protected-machine.md)"
        );
    }
    // Behind an interlock the warm-up walks the machine around its setting: too narrow a
    // spread for the library's gradient descent to find the equation the filter needs.
    if p.energy_interlock_margin.is_some()
        && cfg.agent == lcrl_agents::config::AgentKind::SparseLcTd3
        && cfg.constraint.library_fit == lcrl_agents::config::LibraryFit::GradientDescent
    {
        tracing::warn!(
            "the env-server has an energy interlock: its warm-up stays near the machine's \
             setting, where constraint.library_fit = gradient-descent may not find the energy \
             equation the safety filter needs (32d: every move tripped); \
             constraint.library_fit = stlsq finds it at its first refit \
             (docs/protected-machine.md)"
        );
    }
    Ok(())
}

/// What the env-server applied for the run: `(machine_steps, interlock_trips)` from its
/// latest published counters; `None` (with a warning) when it cannot be asked.
fn machine_record(options: &DistributedOptions, cfg: &TrainConfig) -> Option<(u64, u64)> {
    let asked = EnvClient::connect(
        &options.run,
        &cfg.problem,
        HANDSHAKE_ACTOR_ID,
        options.timeout,
    )
    .and_then(|mut client| client.wait_for_status(Duration::from_secs(2), |_| true));
    match asked {
        Ok(Some(status)) => Some((
            status.steps_served,
            status.count(lcrl_proto::Status::InterlockTripped),
        )),
        Ok(None) => {
            tracing::warn!(
                "the env-server published no counters: summary.json has no machine_steps"
            );
            None
        }
        Err(e) => {
            tracing::warn!(
                "asking the env-server for its counters: {e}; summary.json has no machine_steps"
            );
            None
        }
    }
}

/// Train as the learner process of `options.run`: the training loop on a thread of its
/// own, supervised from a tokio runtime on this thread (see the module docs). Writes the
/// run directory (and `transport.json`) and returns the summary and the transport counts.
pub fn train_distributed(
    cfg: &TrainConfig,
    out: &Path,
    options: &DistributedOptions,
    termination: Termination,
) -> Result<(Summary, TransportStats), DistributedError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| DistributedError::Supervision(format!("starting the tokio runtime: {e}")))?;
    let queue = Arc::new(CheckpointQueue::default());
    let status = Arc::new(LearnerStatus::default());
    let (done_tx, done_rx) = tokio::sync::oneshot::channel();
    let link = TrainingLink {
        checkpoints: CheckpointSink(queue.clone()),
        status: status.clone(),
    };
    let (thread_cfg, thread_out, thread_options) =
        (cfg.clone(), out.to_path_buf(), options.clone());
    let training = std::thread::Builder::new()
        .name("training".into())
        .spawn(move || {
            let result = train_loop(
                &thread_cfg,
                &thread_out,
                &mut LogProgress,
                &thread_options,
                termination,
                &link,
            );
            // The sink goes before the result, so the writer is closing when it is read.
            drop(link);
            let _ = done_tx.send(result);
        })
        .map_err(|e| DistributedError::Supervision(format!("starting the training thread: {e}")))?;
    let supervision = Supervision {
        steps: cfg.steps,
        status,
        termination,
        status_every: options.status_every,
    };
    let result = rt.block_on(supervision.run(done_rx, queue, out.to_path_buf()));
    // The thread has sent its result (or died): joining does not block for long.
    if training.join().is_err() && result.is_ok() {
        return Err(DistributedError::Supervision(
            "the training thread panicked".into(),
        ));
    }
    result
}

/// The tokio side of the learner process.
struct Supervision {
    steps: u64,
    status: Arc<LearnerStatus>,
    termination: Termination,
    status_every: Duration,
}

impl Supervision {
    async fn run(
        self,
        done: tokio::sync::oneshot::Receiver<Result<(Summary, TransportStats), DistributedError>>,
        queue: Arc<CheckpointQueue>,
        dir: PathBuf,
    ) -> Result<(Summary, TransportStats), DistributedError> {
        let writer = tokio::spawn(write_checkpoints(queue, dir, self.status.clone()));
        let signal = lcrl_proto::wake::terminated(self.termination);
        tokio::pin!(signal, done);
        let mut status_line =
            tokio::time::interval(self.status_every.max(Duration::from_millis(100)));
        status_line.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        status_line.tick().await;
        let (mut last_updates, mut last_at) = (0u64, Instant::now());
        let mut signalled = false;
        let result = loop {
            tokio::select! {
                r = &mut done => break r.unwrap_or_else(|_| Err(DistributedError::Supervision(
                    "the training thread ended without a result (it panicked)".into(),
                ))),
                // The training loop reads the same flag between transitions; this only
                // says so at once.
                _ = &mut signal, if !signalled => {
                    signalled = true;
                    tracing::info!("signal received: the learner stops after its current transition");
                }
                _ = status_line.tick() => {
                    let s = &self.status;
                    let updates = s.updates.load(Ordering::Relaxed);
                    let rate = updates.saturating_sub(last_updates) as f64
                        / last_at.elapsed().as_secs_f64().max(1e-9);
                    (last_updates, last_at) = (updates, Instant::now());
                    let checkpoint = match s.checkpoint.load(Ordering::Relaxed) {
                        0 => "none".to_string(),
                        k => format!("step {}", k - 1),
                    };
                    tracing::info!(
                        "learner: step {}/{}  {updates} updates ({rate:.0}/s)  {}  last checkpoint {checkpoint}",
                        s.inserted.load(Ordering::Relaxed),
                        self.steps,
                        s.actors_line(),
                    );
                }
            }
        };
        // The training thread dropped its sink: the writer finishes what is pending.
        let written = writer
            .await
            .map_err(|e| DistributedError::Supervision(format!("the checkpoint writer: {e}")))?;
        match (result, written) {
            (Ok(r), Ok(_)) => Ok(r),
            (Ok(_), Err(e)) => Err(DistributedError::CheckpointWrite(e)),
            (Err(e), _) => Err(e),
        }
    }
}

/// The current state as checkpoint files (encoded here, on the training thread).
fn checkpoint_files(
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
struct Snapshot<'a> {
    learner: &'a Learner,
    policy_io: &'a PolicyIo,
    table_hash: u64,
    stats: &'a TransportStats,
    last_eval: &'a Evaluation,
    wall_s: f64,
    evaluate_on: EvaluateOn,
}

impl TrainingLink {
    fn checkpoint(&self, cfg: &TrainConfig, s: Snapshot<'_>) -> Result<(), DistributedError> {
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

/// Sequence numbers accounted for: each actor's last, summed.
fn accounted(stats: &TransportStats) -> u64 {
    stats.last_sequence.values().sum()
}

/// FNV-1a 64 of parameters' little-endian bytes: names a set of weights in the log.
pub fn weights_hash(params: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in params.iter().flat_map(|x| x.to_le_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The run's registration server, which only one learner can hold. A learner killed with
/// -9 left its server behind: node creation removes it, unless another process was
/// removing it at that moment; then wait for it. One still there after that belongs to a
/// live learner: [`DistributedError::LearnerPresent`].
fn claim_run(
    node: &lcrl_proto::iceoryx2::prelude::Node<lcrl_proto::iceoryx2::prelude::ipc::Service>,
    service: &lcrl_proto::iceoryx2::service::port_factory::request_response::PortFactory<
        lcrl_proto::iceoryx2::prelude::ipc::Service,
        register::RegisterRequest,
        (),
        register::RegisterResponse,
        (),
    >,
    run: &RunId,
) -> Result<
    lcrl_proto::iceoryx2::port::server::Server<
        lcrl_proto::iceoryx2::prelude::ipc::Service,
        register::RegisterRequest,
        (),
        register::RegisterResponse,
        (),
    >,
    DistributedError,
> {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        match register::registration_server(service) {
            Ok(server) => return Ok(server),
            Err(ServerRefused::Other(e)) => return Err(e.into()),
            Err(ServerRefused::Taken) if Instant::now() >= deadline => {
                return Err(DistributedError::LearnerPresent {
                    run: run.to_string(),
                });
            }
            Err(ServerRefused::Taken) => {
                let _ = node.blocking_cleanup_dead_nodes(Duration::from_millis(500));
                let _ = service.blocking_cleanup_dead_nodes(Duration::from_millis(500));
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// A publisher of a service that allows one (the policy's, the safety model's), after the
/// resources of dead nodes (a learner killed with -9 left its publisher behind) are gone:
/// node creation removes them, unless another process was removing them at that moment;
/// then wait for it.
fn create_sole_publisher<P>(
    node: &lcrl_proto::iceoryx2::prelude::Node<lcrl_proto::iceoryx2::prelude::ipc::Service>,
    clean_service: impl Fn(),
    create: impl Fn() -> Result<P, RuntimeError>,
) -> Result<P, RuntimeError> {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match create() {
            Ok(p) => return Ok(p),
            Err(e) if Instant::now() >= deadline => return Err(e),
            Err(e) => {
                tracing::warn!("{e}; removing dead nodes' resources and retrying");
                let cleaned = node.blocking_cleanup_dead_nodes(Duration::from_millis(500));
                clean_service();
                tracing::info!(
                    cleanups = cleaned.cleanups,
                    failed = cleaned.failed_cleanups,
                    "dead nodes"
                );
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// Learner updates between two publications of the safety model. The actors' filter needs
/// a model that agrees with the surrogate's fit, not its newest bits; a network surrogate
/// is tens of thousands of weights, which every update (`publish_every = 1`) would copy.
const SAFETY_MODEL_EVERY: u64 = 25;

/// The training loop, on the training thread: it owns every iceoryx2 port.
///
/// It waits for transitions in the listener's own blocking `timed_wait`, not through
/// [`lcrl_proto::wake::AsyncListener`] on the runtime: the subscriber that the wake-up is
/// for must live on this thread (ipc ports are not `Send`), so an async wait would have to
/// cross threads on every wake-up — once per transition in lockstep — for nothing gained;
/// the blocking wait sleeps in the kernel on the same file descriptor (no spin), and its
/// slice bounds how late the loop sees a signal or refreshes late joiners' history.
fn train_loop(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
    options: &DistributedOptions,
    termination: Termination,
    link: &TrainingLink,
) -> Result<(Summary, TransportStats), DistributedError> {
    cfg.validate().map_err(TrainError::from)?;
    let Setup {
        eval_env,
        spec,
        cebaf,
        policy_io,
        ..
    } = setup(cfg)?;
    handshake(options, cfg, &spec, Some(termination))?;
    let shape = agent_shape(&spec, cfg);
    let pareto = crate::train::pareto_problem(cfg, &cebaf)?;
    let mut learner = Learner::new(cfg, &spec, &shape)?;

    let resumed = match options.resume {
        true => Some(checkpoint::restore(out, cfg, &mut learner, None)?),
        false => None,
    };
    // Before the run directory is reopened: a refused resume leaves it as it was.
    let evaluate_on = choose_evaluate_on(
        options.evaluate_on,
        resumed.as_ref().map(|r| r.evaluate_on_env_server),
        out,
    )?;

    let names = RuntimeServiceNames::new(&options.run);
    let node = runtime::run_node(&options.run)?;
    // A killed learner's ports: removed when the node was created, unless another process
    // was removing them at that moment; wait for that here.
    let cleaned = node.blocking_cleanup_dead_nodes(Duration::from_secs(1));
    if cleaned.cleanups + cleaned.failed_cleanups > 0 {
        tracing::info!(
            removed = cleaned.cleanups,
            failed = cleaned.failed_cleanups,
            "resources of dead nodes of the run"
        );
    }
    // The run's one registration server: a second learner stops here, before it has
    // written anything.
    let registrations = register::registration_service(&node, &names)?;
    let registration_server = claim_run(&node, &registrations, &options.run)?;

    let mut run = match &resumed {
        Some(r) => crate::train::RunDir::reopen(out, cfg, r.step)?,
        None => crate::train::RunDir::create(out, cfg)?,
    };
    let wall_before = resumed.as_ref().map_or(0.0, |r| r.wall_s);
    let mut stats = TransportStats::default();
    let mut last_eval = Evaluation::default();
    if let Some(r) = resumed {
        // `checkpoint::restore` refuses a distributed resume without its runtime state.
        let runtime = r.runtime.unwrap_or_default();
        tracing::info!(
            "resumed from {} at step {}: {} updates, policy version {}, {} actors known",
            out.display(),
            r.step,
            learner.updates(),
            runtime.policy_version,
            runtime.transport.last_sequence.len()
        );
        stats = runtime.transport;
        stats.resumed_from.push(r.step);
        last_eval = r.last_eval.unwrap_or_default();
    }
    let resuming = options.resume;
    // A new run draws its registration key; a resumed one keeps its predecessor's, so the
    // tokens that learner handed out stay valid.
    if stats.registry.key == 0 {
        stats.registry = Registry::new();
    }
    let mut liveness = Liveness::new();

    let transitions = runtime::transition_service(&node, &names)?;
    let transition_sub = runtime::transition_subscriber(&transitions)?;
    let mut intake = Intake::new();
    let transitions_ready = runtime::listener(&node, &names.transitions_ready)?;
    let policy_service = runtime::policy_service(&node, &names)?;
    let param_count = learner.agent().policy().params().len();
    let policy_pub = create_sole_publisher(
        &node,
        || {
            let _ = policy_service.blocking_cleanup_dead_nodes(Duration::from_millis(500));
        },
        || runtime::policy_publisher(&policy_service, param_count),
    )?;
    let safety_service = runtime::safety_model_service(&node, &names)?;
    let safety_pub = create_sole_publisher(
        &node,
        || {
            let _ = safety_service.blocking_cleanup_dead_nodes(Duration::from_millis(500));
        },
        || runtime::safety_model_publisher(&safety_service),
    )?;
    let mut safety_published: Option<u64> = None;
    let policy_ready = runtime::notifier(&node, &names.policy_ready)?;

    // The actors' exploration schedule: told to each actor once, with its registration, and
    // read here for the σ their latest transitions were explored with.
    let exploration = crate::train::exploration(cfg);
    let settings = RunSettings {
        actor_seed: seeds::stream(cfg.seed, seeds::ACTOR),
        env_seed: seeds::stream(cfg.seed, seeds::ENV),
        warmup: exploration.warmup,
        decay_every: exploration.decay_every,
        sigma: exploration.sigma,
        decay: exploration.decay,
        preferences: shape.reward_dim as u32,
        decades: exploration.decades,
    };
    let mut header = PolicyHeader::default();
    header.set_layout(learner.agent().policy().layout())?;
    // `transitions` of a publication: the sequence numbers it accounts for, summed over
    // actors (inserted, and refused or lost ones: a lockstep actor waiting for weights
    // that account for its transition must not wait for one that will never be inserted).
    // Without losses, refusals or duplicates it is the number inserted.
    let publish = |header: &mut PolicyHeader,
                   stats: &mut TransportStats,
                   agent: &dyn Agent,
                   accounted: u64,
                   safety_published: &mut Option<u64>|
     -> Result<(), DistributedError> {
        let version = agent.updates();
        header.version = version;
        header.transitions = accounted;
        runtime::publish_policy(&policy_pub, header, agent.policy().params())?;
        stats.policies_published += 1;
        // The LC agents' surrogate for the actors' safety filter, once fitted.
        let due = safety_published
            .is_none_or(|last| header.final_flag != 0 || version >= last + SAFETY_MODEL_EVERY);
        if due && let Some(model) = agent.safety_model() {
            let bytes = model
                .to_bytes()
                .map_err(|e| DistributedError::Supervision(format!("encoding the {e}")))?;
            runtime::publish_safety_model(&safety_pub, version, &bytes)?;
            *safety_published = Some(version);
        }
        // A missed wake-up only delays an actor to its next wait slice.
        let _ = policy_ready.notify();
        Ok(())
    };
    // A resumed run's first policy is the checkpoint's, under the checkpoint's version. A
    // lockstep actor that outlived the killed learner waits for weights accounting for a
    // transition that died with it: this first policy accounts for everything sent before
    // it (what the checkpoint lacks is lost), which lets such an actor go on.
    let mut inserted = stats.inserted;
    let first_accounted = match resuming {
        true => u64::MAX,
        false => accounted(&stats),
    };
    // A window of four transition buffers per actor: more than the subscriber's buffer and
    // the learner's intake (filled from it when it runs dry) hold, so a learner that stops
    // leaves its actors blocked in a send, as the backpressure rules expect, not idle at
    // their grant; the subscriber's buffer, not the window, keeps actors near the policy.
    let mut budget = StepBudget::new(cfg.steps, 4 * runtime::TRANSITION_BUFFER as u64, resuming);
    let mut placement = Placement {
        resuming,
        heard: BTreeSet::new(),
        registered_here: BTreeSet::new(),
    };
    set_budget(
        &mut header,
        &mut budget,
        inserted,
        &mut intake,
        &transition_sub,
        &placement.candidates(&stats, &liveness),
    )?;
    publish(
        &mut header,
        &mut stats,
        learner.agent(),
        first_accounted,
        &mut safety_published,
    )?;
    // The weights' hash lets a reader of the log tell which weights went out first (a
    // resumed run's must be its checkpoint's).
    tracing::info!(
        "run {}: first policy published: version {}, step {}, weights FNV-1a {:#018x} \
         (lockstep: {}); waiting for actors",
        options.run,
        learner.updates(),
        inserted,
        weights_hash(learner.agent().policy().params()),
        options.lockstep
    );

    let publish_every = options.publish_every.max(1);
    let every = options.checkpoint_every;
    let mut next_checkpoint = match every {
        0 => u64::MAX,
        _ => (learner.updates() / every + 1) * every,
    };
    let started = Instant::now();
    // Connected here, on the training thread: the connection is thread-local.
    let (eval_env, served): (Box<dyn Env>, _) = match evaluate_on {
        EvaluateOn::Model => (eval_env, None),
        EvaluateOn::EnvServer => {
            let served = ServedEvaluation::connect(options, cfg)?;
            tracing::info!(
                "evaluations every {} steps on env-server {} of run {} (actor id {:#x})",
                cfg.eval.every,
                cfg.problem,
                options.run,
                EVALUATION_ACTOR_ID
            );
            (Box::new(served.clone()), Some(served))
        }
    };
    let mut scorer = crate::train::Scorer::new(eval_env, &spec, pareto, last_eval);
    // What a checkpoint reads of the loop's state, now. A macro rather than a closure: the
    // loop mutates what the snapshot borrows between checkpoints.
    macro_rules! snapshot {
        () => {
            Snapshot {
                learner: &learner,
                policy_io: &policy_io,
                table_hash: spec.table_hash,
                stats: &stats,
                last_eval: &scorer.last_eval,
                wall_s: wall_before + started.elapsed().as_secs_f64(),
                evaluate_on,
            }
        };
    }
    let mut since_publish = 0u64;
    // Training episodes' returns and the exploration σ, as the actors' own schedules give
    // it after their latest transition (its sequence number is the actor's step count).
    let mut returns = crate::diagnostics::EpisodeReturns::new(spec.episode_len);
    let mut last_refresh = Instant::now();
    let mut last_publish = Instant::now();
    let status = &link.status;
    status.inserted.store(inserted, Ordering::Relaxed);
    status.updates.store(learner.updates(), Ordering::Relaxed);
    while inserted < cfg.steps {
        if termination.requested() {
            // Between transitions the state is whole: keep it for a resume.
            if every > 0 {
                link.checkpoint(cfg, snapshot!())?;
                link.checkpoints.flush()?;
                tracing::info!("interrupted at step {inserted}: checkpoint written");
            }
            return Err(DistributedError::Interrupted {
                step: inserted,
                checkpointed: every > 0,
            });
        }
        // Late joiners get the history sample only when the publisher looks for them.
        if last_refresh.elapsed() >= Duration::from_millis(20) {
            let _ = policy_pub.update_connections();
            last_refresh = Instant::now();
        }
        // Everything waiting goes into the intake when it runs dry; it hands transitions
        // out taking turns over the actors (see [`Intake`]).
        let Some(msg) = intake.pop() else {
            let run_name = options.run.as_str();
            let mut joined = Vec::new();
            register::serve_registrations(&registration_server, settings, |request| {
                let outcome = stats.registry.register(run_name, request);
                match &outcome {
                    Ok(_) => {
                        tracing::info!(
                            "actor {} registered (incarnation {:#018x}, pid {})",
                            request.actor_id,
                            request.incarnation,
                            request.pid
                        );
                        joined.push((request.actor_id, request.incarnation));
                    }
                    Err((_, why)) => tracing::warn!("registration refused: {why}"),
                }
                outcome
            })?;
            liveness.look(&stats.registry, status, options)?;
            // A new actor waits for its first grant: publish one now.
            let regrant = !joined.is_empty();
            for (id, incarnation) in joined {
                liveness.gone.remove(&id);
                // Not idle until it had time to step.
                liveness.last_heard.insert(id, Instant::now());
                placement.registered_here.insert((id, incarnation));
            }
            let mut took = 0usize;
            loop {
                match transition_sub.receive() {
                    Ok(Some(sample)) => {
                        intake.push(*sample.payload());
                        took += 1;
                    }
                    Ok(None) => break,
                    Err(e) => {
                        return Err(RuntimeError::Ipc {
                            during: "receiving transitions".into(),
                            reason: format!("{e:?}"),
                        }
                        .into());
                    }
                }
            }
            // Actors at their share of the step budget wait for a policy that wants more:
            // when transitions fell short (refused, or an actor gone), say how many.
            if took == 0 && (regrant || last_publish.elapsed() >= BUDGET_REFRESH) {
                set_budget(
                    &mut header,
                    &mut budget,
                    inserted,
                    &mut intake,
                    &transition_sub,
                    &placement.candidates(&stats, &liveness),
                )?;
                if intake.is_empty() {
                    let accounted = accounted(&stats);
                    publish(
                        &mut header,
                        &mut stats,
                        learner.agent(),
                        accounted,
                        &mut safety_published,
                    )?;
                }
                last_publish = Instant::now();
            }
            if took == 0 {
                match transitions_ready.timed_wait(|_| {}, Duration::from_millis(10)) {
                    // A signal cut the wait short: the loop's top reads the termination.
                    Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                    Err(e) => {
                        return Err(RuntimeError::Ipc {
                            during: "waiting for transitions".into(),
                            reason: format!("{e:?}"),
                        }
                        .into());
                    }
                }
            }
            continue;
        };
        let first_since_resume = resuming && !placement.heard.contains(&msg.actor_id);
        // Version and layout first: nothing else is read of a message of another layout.
        let view = match admission::check_form(&msg, learner.replay()) {
            Ok(view) => view,
            Err(reason) => {
                // A registered sender's refused transition still takes its sequence number
                // (its header is the same at any layout), so that the next one it sends
                // shows no gap: the refusal counts it already.
                if stats.registry.admits(&msg) {
                    let _ = stats.arrival(
                        msg.actor_id,
                        msg.incarnation,
                        msg.sequence,
                        first_since_resume,
                    );
                }
                stats.refuse(msg.actor_id, reason);
                continue;
            }
        };
        if !stats.registry.admits(&msg) {
            stats.refuse(msg.actor_id, Refusal::Unregistered);
            continue;
        }
        liveness.last_heard.insert(msg.actor_id, Instant::now());
        if stats.arrival(
            msg.actor_id,
            msg.incarnation,
            msg.sequence,
            first_since_resume,
        ) == Arrival::Duplicate
        {
            continue;
        }
        placement.heard.insert(msg.actor_id);
        // A registered sender's refused transition still counts for its sequence numbers
        // (above): a lockstep actor waits for weights accounting for it.
        if let Err(reason) = admission::check_values(&view) {
            stats.refuse(msg.actor_id, reason);
            continue;
        }
        learner.insert(&view)?;
        *stats.received_per_actor.entry(msg.actor_id).or_insert(0) += 1;
        inserted += 1;
        stats.inserted = inserted;
        if let Some(r) =
            returns.transition(msg.actor_id, msg.incarnation, view.reward, view.done >= 0.5)
        {
            run.diagnostics.episode_return(r);
        }

        let step = inserted;
        let at = crate::diagnostics::LoopState {
            step,
            explore_sigma: exploration.sigma_at(msg.sequence),
            replay_size: learner.replay().len(),
        };
        learner.step(step, |update, agent| -> Result<(), DistributedError> {
            scorer.count_update();
            run.diagnostics.update(update, agent, at)?;
            since_publish += 1;
            Ok(())
        })?;
        status.inserted.store(inserted, Ordering::Relaxed);
        status.updates.store(learner.updates(), Ordering::Relaxed);
        // The last step's weights go out with the final flag below.
        if inserted < cfg.steps && (options.lockstep || since_publish >= publish_every) {
            set_budget(
                &mut header,
                &mut budget,
                inserted,
                &mut intake,
                &transition_sub,
                &placement.candidates(&stats, &liveness),
            )?;
            last_publish = Instant::now();
            let accounted = accounted(&stats);
            publish(
                &mut header,
                &mut stats,
                learner.agent(),
                accounted,
                &mut safety_published,
            )?;
            since_publish = 0;
        }
        let mut restarts = 0;
        while let Err(e) = scorer.maybe_score(step, cfg, learner.agent_mut(), &mut run, progress) {
            match &served {
                Some(served) => {
                    served.recover(e, step, &mut restarts, options, cfg, termination)?;
                }
                None => return Err(e.into()),
            }
        }
        // After the step's evaluation, as in serial mode: a resume keeps metrics rows up to
        // the checkpoint's step and the checkpoint's latest evaluation is that row.
        if every > 0 && (learner.updates() >= next_checkpoint || step == cfg.steps) {
            link.checkpoint(cfg, snapshot!())?;
            next_checkpoint = (learner.updates() / every + 1) * every;
        }
    }
    progress.finish();

    // The final policy tells actors to stop; dropping the subscriber releases any actor
    // blocked in a retrying send.
    header.final_flag = 1;
    budget.close(&mut header);
    let accounted = accounted(&stats);
    publish(
        &mut header,
        &mut stats,
        learner.agent(),
        accounted,
        &mut safety_published,
    )?;
    stats.after_end += intake.len() as u64;
    while let Ok(Some(sample)) = transition_sub.receive() {
        stats.after_end += 1;
        drop(sample);
    }
    drop(transition_sub);
    let deadline = Instant::now() + Duration::from_secs(5);
    while policy_service.dynamic_config().number_of_subscribers() > 0 && Instant::now() < deadline {
        let _ = policy_pub.update_connections();
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::info!(
        inserted = stats.inserted,
        gaps = stats.gaps,
        duplicates = stats.duplicates,
        refused = stats.refused,
        after_end = stats.after_end,
        lost_at_restart = stats.lost_at_restart,
        restarts = stats.restarts,
        per_actor = ?stats.received_per_actor,
        "transport"
    );

    // The last checkpoint is on disk before the end-of-run files (which rewrite
    // `checkpoint.safetensors` with the same final weights) and before success is reported.
    link.checkpoints.flush()?;
    let machine = machine_record(options, cfg);
    let summary = finish_run(RunEnd {
        cfg,
        run: &run,
        agent: learner.agent(),
        policy_io: &policy_io,
        table_hash: spec.table_hash,
        cebaf: cebaf.as_ref(),
        pareto,
        last_front: scorer.last_front,
        last_eval: &scorer.last_eval,
        started,
        wall_before,
        machine,
    })?;
    let json = serde_json::to_vec_pretty(&stats.public())
        .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    run.write("transport.json", &json)?;
    if served.is_some() {
        RemoteEnv::disconnect();
    }
    Ok((summary, stats))
}

/// Where this run scores its evaluations: the given choice, else a resumed run's
/// checkpoint's, else the model. A resume given another choice than its checkpoint's is
/// refused as a differing configuration (exit status 2, like any other differing setting).
fn choose_evaluate_on(
    given: Option<EvaluateOn>,
    checkpoint_env_server: Option<bool>,
    out: &Path,
) -> Result<EvaluateOn, DistributedError> {
    let saved = checkpoint_env_server.map(|on| match on {
        true => EvaluateOn::EnvServer,
        false => EvaluateOn::Model,
    });
    match (given, saved) {
        (Some(given), Some(saved)) if given != saved => Err(CheckpointError::ConfigMismatch {
            path: out.join(checkpoint::STATE_FILE),
            differences: vec![format!("evaluate-on: {} → {}", saved.name(), given.name())],
        }
        .into()),
        (Some(choice), _) | (None, Some(choice)) => Ok(choice),
        (None, None) => Ok(EvaluateOn::Model),
    }
}

/// The env-server client's error behind an evaluation's `error` (a reset or step of a
/// [`RemoteEnv`] that failed, in the evaluation or in the Pareto front's), or `error` itself.
pub(crate) fn client_cause(error: TrainError) -> Result<ClientError, TrainError> {
    match error {
        TrainError::Env(e) => into_client_error(e).map_err(TrainError::Env),
        TrainError::Pareto(ParetoError::Env(e)) => {
            into_client_error(e).map_err(|e| TrainError::Pareto(ParetoError::Env(e)))
        }
        other => Err(other),
    }
}

/// The evaluation's env-server machine (`--evaluate-on env-server`), shared by the scorer,
/// which resets and steps it as its [`Env`], and the training loop, which recovers it after
/// a failure. Both are on the training thread, which holds the connection ([`RemoteEnv`]
/// keeps it thread-local); the mutex only makes the shared handle `Send`, as `Env` must be.
#[derive(Clone)]
struct ServedEvaluation {
    env: Arc<Mutex<RemoteEnv>>,
    /// The server's spec, checked against the model by the handshake (and again against a
    /// restarted server's by [`RemoteEnv::reconnect`]).
    spec: EnvSpec,
}

impl ServedEvaluation {
    fn connect(options: &DistributedOptions, cfg: &TrainConfig) -> Result<Self, DistributedError> {
        // Every evaluation resets with its own seeds (`eval.seed + i`, as on the model), so
        // the first seed is never used; the evaluation's is the natural one.
        let env = RemoteEnv::connect(
            &options.run,
            &cfg.problem,
            EVALUATION_ACTOR_ID,
            options.timeout,
            cfg.eval.seed,
        )?;
        Ok(Self {
            spec: env.spec().clone(),
            env: Arc::new(Mutex::new(env)),
        })
    }

    fn lock(&self) -> MutexGuard<'_, RemoteEnv> {
        // A panic elsewhere cannot leave the connection half-changed for a caller here.
        self.env.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// After the evaluation at `step` failed with `error`: `Ok(())` to score it again from
    /// its first configuration, or the error to end the run with.
    ///
    /// - Not a failure of the connection ([`client_cause`]): `error` is the learner's own.
    /// - A lost env-server (killed, restarting, not answering): wait for it to come back,
    ///   as actors do, for up to the learner's timeout, then run the whole evaluation again:
    ///   a half-scored evaluation is no evaluation, and against a simulator the restarted
    ///   one gives the same numbers (the seeds are the evaluation's own). An episode voided
    ///   by the server's watchdog is restarted the same way. (A request in flight to a
    ///   server killed outright is given up only after the round-trip timeout, the
    ///   learner's timeout too; a stopped server is noticed at once.) At most
    ///   [`EVALUATION_RESTARTS`] restarts per evaluation; then [`DistributedError::Evaluation`].
    /// - Any other refusal (machine protection refused the policy's action, a protocol
    ///   error): the machine's answer to this policy, which a retry would only repeat, so
    ///   [`DistributedError::Evaluation`] at once. The run's checkpoints remain for a resume.
    /// - SIGINT/SIGTERM while waiting: [`DistributedError::Interrupted`], without a
    ///   checkpoint of this step (its evaluation is missing; the previous one is on disk).
    fn recover(
        &self,
        error: TrainError,
        step: u64,
        restarts: &mut u32,
        options: &DistributedOptions,
        cfg: &TrainConfig,
        termination: Termination,
    ) -> Result<(), DistributedError> {
        let cause = client_cause(error)?;
        let mut env = self.lock();
        let failed = |cause: ClientError, outcome: String| DistributedError::Evaluation {
            step,
            problem: cfg.problem.clone(),
            run: options.run.to_string(),
            cause: Box::new(cause),
            outcome,
        };
        let voided = matches!(
            &cause,
            ClientError::Refused {
                status: Status::WatchdogRestored,
                ..
            }
        );
        if !server_lost(&cause) && !voided {
            return Err(failed(
                cause,
                "not retried: the server refused the policy's own request".into(),
            ));
        }
        if *restarts >= EVALUATION_RESTARTS {
            return Err(failed(
                cause,
                format!("given up after restarting the evaluation {EVALUATION_RESTARTS} times"),
            ));
        }
        *restarts += 1;
        if voided {
            tracing::warn!("evaluation at step {step}: {cause}; scoring it again");
            return Ok(());
        }
        tracing::warn!(
            "evaluation at step {step}: env-server {} of run {} lost ({cause}); waiting up to \
             {:?} for it to come back",
            cfg.problem,
            options.run,
            options.timeout
        );
        let rejoined = env.rejoin(
            Some(options.timeout),
            RECONNECT_SLICE,
            || Ok(!termination.requested()),
            |rest| {
                std::thread::sleep(rest);
                true
            },
        )?;
        match rejoined {
            Rejoin::Back {
                server_instance,
                after,
            } => {
                tracing::info!(
                    "env-server {} of run {} back after {:.1} s (server instance \
                     {server_instance:#018x}); scoring the evaluation at step {step} again",
                    cfg.problem,
                    options.run,
                    after.as_secs_f64(),
                );
                Ok(())
            }
            Rejoin::GaveUp => Err(failed(
                cause,
                format!(
                    "no env-server came back within {:?} (the learner's timeout)",
                    options.timeout
                ),
            )),
            Rejoin::Stopped => Err(DistributedError::Interrupted {
                step,
                checkpointed: false,
            }),
        }
    }
}

impl Env for ServedEvaluation {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.lock().reset(seed)
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
        self.lock().reset_to(state)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        self.lock().step(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resume_keeps_its_checkpoints_evaluation_target_and_refuses_another() {
        use EvaluateOn::{EnvServer, Model};
        let out = Path::new("run");
        let choose = |given, saved| choose_evaluate_on(given, saved, out);
        assert_eq!(choose(None, None).ok(), Some(Model));
        assert_eq!(choose(Some(EnvServer), None).ok(), Some(EnvServer));
        assert_eq!(choose(None, Some(true)).ok(), Some(EnvServer));
        assert_eq!(choose(None, Some(false)).ok(), Some(Model));
        assert_eq!(choose(Some(EnvServer), Some(true)).ok(), Some(EnvServer));
        for (given, saved, line) in [
            (Model, true, "evaluate-on: env-server → model"),
            (EnvServer, false, "evaluate-on: model → env-server"),
        ] {
            match choose(Some(given), Some(saved)) {
                Err(DistributedError::Train(TrainError::State(
                    CheckpointError::ConfigMismatch { differences, .. },
                ))) => assert_eq!(differences, vec![line.to_string()]),
                other => panic!("{given:?} over {saved}: {other:?}"),
            }
        }
    }

    #[test]
    fn a_restarted_actor_counts_afresh_and_its_late_old_transitions_are_checked_apart() {
        let mut s = TransportStats::default();
        for seq in 1..=5 {
            assert_eq!(s.arrival(0, 100, seq, false), Arrival::Insert);
        }
        assert_eq!(s.arrival(1, 50, 1, false), Arrival::Insert);
        // Restart of actor 0 under a later incarnation: sequence 1 again is new.
        assert_eq!(s.arrival(0, 200, 1, false), Arrival::Insert);
        assert_eq!(s.restarts, 1);
        assert_eq!(s.last_sequence[&0], 1);
        // The old incarnation's transitions still in the buffer: new, then a repeat.
        assert_eq!(s.arrival(0, 100, 6, false), Arrival::Insert);
        assert_eq!(s.arrival(0, 100, 6, false), Arrival::Duplicate);
        assert_eq!(s.arrival(0, 200, 2, false), Arrival::Insert);
        assert_eq!(s.arrival(0, 200, 2, false), Arrival::Duplicate);
        assert_eq!((s.gaps, s.duplicates, s.restarts), (0, 2, 1));
        assert_eq!(s.incarnation[&0], 200);
        assert_eq!(s.previous_incarnation[&0], (100, 6));
        // Sum of the current incarnations' last sequence numbers.
        assert_eq!(accounted(&s), 2 + 1);
    }

    #[test]
    fn after_a_resume_a_kept_incarnation_jumps_as_lost_and_a_later_one_as_a_restart() {
        let mut s = TransportStats::default();
        for seq in 1..=3 {
            s.arrival(0, 100, seq, false);
            s.arrival(1, 300, seq, false);
        }
        // Actor 0 outlived the learner: same incarnation, a jump lost with the learner.
        assert_eq!(s.arrival(0, 100, 8, true), Arrival::Insert);
        // Actor 1 was restarted meanwhile: a restart, no loss, no gap.
        assert_eq!(s.arrival(1, 400, 1, true), Arrival::Insert);
        assert_eq!((s.lost_at_restart, s.gaps, s.restarts), (4, 0, 1));
        // Within an incarnation a skipped number is a gap.
        assert_eq!(s.arrival(1, 400, 3, false), Arrival::Insert);
        assert_eq!(s.gaps, 1);
    }
}
