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

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use lcrl_actor::remote::{RemoteError, into_client_error};
use lcrl_proto::runtime::RuntimeError;
use lcrl_proto::{ClientError, EnvClient, ModelSpec, RunId, Termination};

use crate::checkpoint::{self, CheckpointError};
use crate::config::TrainConfig;
use crate::pareto::ParetoError;
use crate::run::{LogProgress, Summary, TrainError};
use crate::transport::TransportStats;

mod checkpoint_writer;
mod liveness;
mod ports;
mod served;
mod status;
mod training_loop;

use checkpoint_writer::{CheckpointQueue, CheckpointSink, write_checkpoints};
use status::LearnerStatus;
use training_loop::train_loop;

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
                    tracing::info!("{}", s.line(self.steps, updates, rate));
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

/// FNV-1a 64 of parameters' little-endian bytes: names a set of weights in the log.
pub fn weights_hash(params: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in params.iter().flat_map(|x| x.to_le_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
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

#[cfg(test)]
mod tests {
    use super::training_loop::accounted;
    use super::*;
    use crate::transport::Arrival;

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
