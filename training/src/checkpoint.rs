//! Checkpoints of a training run, and resuming from them.
//!
//! Beside `checkpoint.safetensors` (the weights, for other tools) a run directory holds
//! `state.bin`: everything the training loop carries from one update to the next, in
//! bincode 2 through serde, so that a resumed run continues bit for bit where the
//! checkpointed one stood:
//!
//! - the configuration it was made with (TOML text), the step, update and episode counters;
//! - the agent ([`AgentState`]): every network and target network, every Adam's `(t, m, v)`
//!   and learning rate, the target-noise generator, the surrogate's fit state;
//! - the replay buffer and the generator that samples its batches;
//! - serial mode: the actor ([`ActorSnapshot`]: exploration generator, step count, episode
//!   in progress, preference weights), and the number of episodes its environment started;
//! - distributed mode ([`RuntimeState`]): the policy version and the transport counts
//!   ([`TransportStats`]: transitions inserted per actor, each actor's incarnation and last
//!   sequence number, gaps, duplicates, restarts, …), so a resumed learner publishes the
//!   checkpoint's weights under the checkpoint's version, tells transitions lost with a
//!   killed learner from gaps, and an actor that outlived it from a restarted one.
//!
//! **The environment's generator** is not stored: the simulators draw from it only when an
//! episode starts (`reset(None)`), so a fresh environment built from the same seed and reset
//! as many times as the checkpointed one gives the same generator state
//! ([`replay_env_resets`]). For this to hold the actor must be between episodes, so serial
//! mode writes a due checkpoint at the first episode end once it is due (at once for CEBAF,
//! whose episodes are one step long; Pendulum's at most 199 steps later).
//!
//! The file is `LCRLSTAT`, a format version, the payload's length and its FNV-1a 64 hash,
//! then the payload; a wrong magic, version, length or hash is refused before decoding, and
//! a resume with a configuration that differs in any key but `steps` is refused, naming the
//! keys. It is written to a temporary file, synced and renamed, so a crash leaves either the
//! previous checkpoint or the new one. Both modes read one view of their state
//! ([`CheckpointView`]: the [`Learner`], plus the actor of serial mode or the transport of
//! distributed mode), encode it with [`state_bytes`] on the training thread and write the
//! weights, then `state.bin`, with [`write_files`] (distributed mode from another thread);
//! both resume through [`restore`].

use std::path::{Path, PathBuf};

use lcrl_actor::{Actor, ActorState};
use lcrl_physics::{Env, EnvError};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::atomic_file;
use crate::config::TrainConfig;
use crate::learner::Learner;
use crate::metrics::Evaluation;
use crate::transport::TransportStats;
use lcrl_agents::replay::ReplayBuffer;
use lcrl_agents::{AgentError, AgentState};

/// Name of the state file in a run directory.
pub const STATE_FILE: &str = "state.bin";

/// The checkpoint's weights, for other tools (`learner evaluate`, `actor --policy`).
pub const WEIGHTS_FILE: &str = "checkpoint.safetensors";
/// Version of the [`TrainingState`] layout; bumped on any change to it (2: [`RuntimeState`];
/// 3: actors' incarnations and restarts in [`TransportStats`]; 4: its refusals by reason and
/// the registry of actors).
pub const FORMAT_VERSION: u32 = 4;
const MAGIC: &[u8; 8] = b"LCRLSTAT";
/// Magic, version (u32), payload length (u64), payload hash (u64).
const HEADER_LEN: usize = 8 + 4 + 8 + 8;
/// Configuration keys a resume may change: the run's length (to extend a run), how often
/// it writes checkpoints, what it logs and how many threads an update uses (which change no
/// result).
pub const RESUMABLE_KEYS: &[&str] = &[
    "steps",
    "runtime.checkpoint_every",
    "log.train_every",
    "log.tensorboard",
    "td3.threads",
];

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not an lcrl training state (no LCRLSTAT header)")]
    NotAState { path: PathBuf },
    #[error("{path}: training-state format version {found}; this build reads version {expected}")]
    Version {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("{path}: {what}: the file is truncated or corrupted")]
    Corrupt { path: PathBuf, what: String },
    #[error("{path}: cannot decode the training state: {message}")]
    Decode { path: PathBuf, message: String },
    #[error("cannot encode the training state: {0}")]
    Encode(String),
    #[error(
        "{path} was written by a run with another configuration; differing keys: {}",
        differences.join("; ")
    )]
    ConfigMismatch {
        path: PathBuf,
        /// `key: checkpoint value → this run's value`, one per differing key.
        differences: Vec<String>,
    },
    #[error(
        "{path} is not the checkpoint of the run in {}: its configuration differs from \
         config.toml there; differing keys (state.bin → config.toml): {}",
        path.parent().map_or_else(String::new, |d| d.display().to_string()),
        differences.join("; ")
    )]
    ForeignState {
        path: PathBuf,
        differences: Vec<String>,
    },
    #[error("{path}: the checkpoint's configuration does not parse: {message}")]
    Config { path: PathBuf, message: String },
    #[error("{0}")]
    Restore(String),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error(
        "the agent's {what} holds NaN or infinite values at step {step}: training diverged; \
         no checkpoint was written, and the last one in the run directory is the last good one"
    )]
    NonFinite { what: String, step: u64 },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// [`ActorState`] in serialisable form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorSnapshot {
    pub rng: ChaCha8Rng,
    pub steps: u64,
    pub obs: Option<Vec<f32>>,
    pub alpha: Vec<f32>,
}

impl From<ActorState> for ActorSnapshot {
    fn from(s: ActorState) -> Self {
        Self {
            rng: s.rng,
            steps: s.steps,
            obs: s.obs,
            alpha: s.alpha,
        }
    }
}

impl From<ActorSnapshot> for ActorState {
    fn from(s: ActorSnapshot) -> Self {
        Self {
            rng: s.rng,
            steps: s.steps,
            obs: s.obs,
            alpha: s.alpha,
        }
    }
}

/// Distributed mode's part of a checkpoint: what the learner process carries besides the
/// training state proper.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RuntimeState {
    /// Version of the policy at the checkpoint (the learner's updates): the version under
    /// which a resumed learner publishes the checkpoint's weights first.
    pub policy_version: u64,
    /// What had arrived from the actors, including each actor's last sequence number.
    pub transport: TransportStats,
}

/// Everything in `state.bin`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    /// The run's configuration as `config.toml` text (TOML rather than bincode so that the
    /// comparison on resume can name keys, and optional keys round-trip).
    pub config_toml: String,
    /// Environment steps (transitions inserted) done.
    pub step: u64,
    /// Learner updates done.
    pub updates: u64,
    /// Serial mode: episodes the actor's environment started (resets to replay).
    pub episodes: u64,
    /// Wall time of the run up to the checkpoint, seconds (resumed runs add theirs).
    pub wall_s: f64,
    /// The latest evaluation, for the summary of a run resumed after it.
    pub last_eval: Option<Evaluation>,
    pub agent: AgentState,
    pub replay: ReplayBuffer,
    /// The generator that samples the replay buffer's batches.
    pub sample_rng: ChaCha8Rng,
    /// Serial mode's actor; `None` in distributed mode, where actors keep their own.
    pub actor: Option<ActorSnapshot>,
    /// Any further counters, by name (additions that need no format change): distributed
    /// mode writes [`EVALUATE_ON_ENV_SERVER`].
    pub counters: Vec<(String, u64)>,
    /// Distributed mode's runtime state; `None` in serial mode.
    pub runtime: Option<RuntimeState>,
}

/// [`TrainingState`] with the replay buffer borrowed, so a checkpoint does not copy it.
/// Field for field the same layout: bincode writes fields in order, by type.
#[derive(Serialize)]
struct TrainingStateRef<'a> {
    config_toml: &'a str,
    step: u64,
    updates: u64,
    episodes: u64,
    wall_s: f64,
    last_eval: &'a Option<Evaluation>,
    agent: &'a AgentState,
    replay: &'a ReplayBuffer,
    sample_rng: &'a ChaCha8Rng,
    actor: &'a Option<ActorSnapshot>,
    counters: &'a [(String, u64)],
    runtime: &'a Option<RuntimeState>,
}

impl<'a> From<&'a TrainingState> for TrainingStateRef<'a> {
    fn from(s: &'a TrainingState) -> Self {
        Self {
            config_toml: &s.config_toml,
            step: s.step,
            updates: s.updates,
            episodes: s.episodes,
            wall_s: s.wall_s,
            last_eval: &s.last_eval,
            agent: &s.agent,
            replay: &s.replay,
            sample_rng: &s.sample_rng,
            actor: &s.actor,
            counters: &s.counters,
            runtime: &s.runtime,
        }
    }
}

/// FNV-1a 64 of the payload: detects truncation and flipped bytes before decoding.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn encode_ref(state: &TrainingStateRef<'_>) -> Result<Vec<u8>, CheckpointError> {
    let payload = bincode::serde::encode_to_vec(state, bincode::config::standard())
        .map_err(|e| CheckpointError::Encode(e.to_string()))?;
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&fnv1a(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    Ok(out)
}

/// The bytes of `state.bin` for a state (header and bincode payload).
pub fn to_bytes(state: &TrainingState) -> Result<Vec<u8>, CheckpointError> {
    encode_ref(&state.into())
}

/// Decodes `state.bin` bytes; `path` names the source in errors.
pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<TrainingState, CheckpointError> {
    let path = path.to_path_buf();
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(CheckpointError::NotAState { path });
    }
    if bytes.len() < HEADER_LEN {
        return Err(CheckpointError::Corrupt {
            path,
            what: format!("{} bytes, shorter than the header", bytes.len()),
        });
    }
    let word = |at: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&bytes[at..at + 8]);
        u64::from_le_bytes(b)
    };
    let mut v = [0u8; 4];
    v.copy_from_slice(&bytes[8..12]);
    let found = u32::from_le_bytes(v);
    if found != FORMAT_VERSION {
        return Err(CheckpointError::Version {
            path,
            found,
            expected: FORMAT_VERSION,
        });
    }
    let (len, hash) = (word(12), word(20));
    let payload = &bytes[HEADER_LEN..];
    if payload.len() as u64 != len {
        return Err(CheckpointError::Corrupt {
            path,
            what: format!("payload of {} bytes, the header says {len}", payload.len()),
        });
    }
    if fnv1a(payload) != hash {
        return Err(CheckpointError::Corrupt {
            path,
            what: "checksum mismatch".to_string(),
        });
    }
    let (state, used): (TrainingState, usize) =
        bincode::serde::decode_from_slice(payload, bincode::config::standard()).map_err(|e| {
            CheckpointError::Decode {
                path: path.clone(),
                message: e.to_string(),
            }
        })?;
    if used != payload.len() {
        return Err(CheckpointError::Decode {
            path,
            message: format!("{} trailing bytes", payload.len() - used),
        });
    }
    Ok(state)
}

/// Writes `bytes` to `dir/name` atomically ([`atomic_file::replace`]).
fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), CheckpointError> {
    let path = dir.join(name);
    atomic_file::replace(&path, bytes).map_err(io_err(&path))
}

/// Writes each `(name, bytes)` into `dir` atomically, in order, then syncs the directory so
/// the renames themselves survive a crash of the machine (a killed process needs only the
/// renames). A crash between two files leaves the earlier ones new and the later ones old:
/// put `state.bin`, what a resume reads, last.
pub fn write_files(dir: &Path, files: &[(&str, &[u8])]) -> Result<(), CheckpointError> {
    for (name, bytes) in files {
        write_atomic(dir, name, bytes)?;
    }
    atomic_file::sync_dir(dir).map_err(io_err(dir))
}

/// Writes `dir/state.bin` atomically.
pub fn write_state(dir: &Path, state: &TrainingState) -> Result<(), CheckpointError> {
    write_atomic(dir, STATE_FILE, &to_bytes(state)?)
}

/// Reads and checks `dir/state.bin` (header, checksum, decoding; not the configuration).
pub fn read_state(dir: &Path) -> Result<TrainingState, CheckpointError> {
    let path = dir.join(STATE_FILE);
    let bytes = std::fs::read(&path).map_err(io_err(&path))?;
    from_bytes(&bytes, &path)
}

/// Every leaf of a TOML table as `a.b.c = value`.
fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<(String, String)>) {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => flatten(&key, t, out),
            other => out.push((key, other.to_string())),
        }
    }
}

fn parse_config(text: &str, path: &Path) -> Result<TrainConfig, CheckpointError> {
    toml::from_str(text).map_err(|e: toml::de::Error| CheckpointError::Config {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// The keys (other than [`RESUMABLE_KEYS`]) whose values differ between a checkpoint's
/// configuration and `cfg`, as `key: checkpoint → run`.
pub fn config_differences(
    state: &TrainingState,
    cfg: &TrainConfig,
    path: &Path,
) -> Result<Vec<String>, CheckpointError> {
    let saved = parse_config(&state.config_toml, path)?;
    let table = |c: &TrainConfig| {
        toml::Table::try_from(c).map_err(|e| CheckpointError::Config {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    };
    let (mut a, mut b) = (Vec::new(), Vec::new());
    flatten("", &table(&saved)?, &mut a);
    flatten("", &table(cfg)?, &mut b);
    let lookup = |v: &[(String, String)], k: &str| {
        v.iter()
            .find(|(key, _)| key == k)
            .map(|(_, x)| x.clone())
            .unwrap_or_else(|| "(unset)".to_string())
    };
    let mut keys: Vec<&String> = a.iter().chain(&b).map(|(k, _)| k).collect();
    keys.sort();
    keys.dedup();
    Ok(keys
        .into_iter()
        .filter(|k| !RESUMABLE_KEYS.contains(&k.as_str()))
        .filter_map(|k| {
            let (x, y) = (lookup(&a, k), lookup(&b, k));
            (x != y).then(|| format!("{k}: {x} → {y}"))
        })
        .collect())
}

/// Refuses a checkpoint made with another configuration (any key but [`RESUMABLE_KEYS`]).
pub fn check_config(
    state: &TrainingState,
    cfg: &TrainConfig,
    path: &Path,
) -> Result<(), CheckpointError> {
    let differences = config_differences(state, cfg, path)?;
    if differences.is_empty() {
        Ok(())
    } else {
        Err(CheckpointError::ConfigMismatch {
            path: path.to_path_buf(),
            differences,
        })
    }
}

/// The configuration to resume `dir` with: the checkpoint's own, with `steps` replaced when
/// given (to extend a run). What `learner train --resume DIR [--steps N]` trains.
pub fn resume_config(dir: &Path, steps: Option<u64>) -> Result<TrainConfig, CheckpointError> {
    state_config(&read_state(dir)?, dir, steps)
}

/// [`resume_config`] of a state already read from `dir`; refuses a state whose configuration
/// is not the one in `dir/config.toml` (in any key but [`RESUMABLE_KEYS`]): a `state.bin`
/// copied from another run (another problem, agent or seed) would otherwise be continued in
/// this run's directory under this run's name.
pub fn state_config(
    state: &TrainingState,
    dir: &Path,
    steps: Option<u64>,
) -> Result<TrainConfig, CheckpointError> {
    let path = dir.join(STATE_FILE);
    let mut cfg = parse_config(&state.config_toml, &path)?;
    let run_config = dir.join("config.toml");
    // A run directory always has one; without it there is nothing to compare with.
    if let Ok(text) = std::fs::read_to_string(&run_config) {
        let run = parse_config(&text, &run_config)?;
        let differences = config_differences(state, &run, &path)?;
        if !differences.is_empty() {
            return Err(CheckpointError::ForeignState { path, differences });
        }
    }
    if let Some(steps) = steps {
        cfg.steps = steps;
    }
    Ok(cfg)
}

/// Brings a freshly built environment (seeded as the checkpointed run's) to the generator
/// state of one that has started `episodes` episodes: the simulators draw from their
/// generator only on `reset(None)`.
pub fn replay_env_resets(env: &mut dyn Env, episodes: u64) -> Result<(), EnvError> {
    for _ in 0..episodes {
        env.reset(None)?;
    }
    Ok(())
}

/// Serial mode's parts of a resume: its in-process actor and its training environment.
pub struct ActorParts<'a> {
    pub actor: &'a mut Actor,
    pub env: &'a mut dyn Env,
}

/// What a resumed run continues from.
#[derive(Debug, Clone, PartialEq)]
pub struct Resumed {
    /// Environment steps (transitions inserted) at the checkpoint.
    pub step: u64,
    /// Episodes the training environment started (serial mode; 0 for distributed).
    pub episodes: u64,
    pub wall_s: f64,
    pub last_eval: Option<Evaluation>,
    /// Distributed mode's runtime state: policy version and transport counters.
    pub runtime: Option<RuntimeState>,
    /// The run scored its evaluations on its env-server (`--evaluate-on env-server`), as
    /// recorded under [`EVALUATE_ON_ENV_SERVER`]; false for a checkpoint from before the
    /// option, and for serial runs.
    pub evaluate_on_env_server: bool,
}

/// The `counters` entry of a distributed checkpoint recording where the run scores its
/// evaluations (1: its env-server, 0: the learner's model), so a resume can refuse another
/// choice. A counter, not a `config.toml` key: it changes no result against the simulator.
pub const EVALUATE_ON_ENV_SERVER: &str = "evaluate_on_env_server";

/// Refuses a state that cannot continue `cfg`: another configuration, or no steps left.
fn check_resumable(
    state: &TrainingState,
    cfg: &TrainConfig,
    path: &Path,
) -> Result<(), CheckpointError> {
    check_config(state, cfg, path)?;
    if state.step >= cfg.steps {
        return Err(CheckpointError::Restore(format!(
            "{}: the checkpoint is at step {} and the run has {} steps: nothing to resume \
             (pass more --steps to extend it)",
            path.display(),
            state.step,
            cfg.steps
        )));
    }
    Ok(())
}

/// Refuses a state of the other mode, or one whose counters disagree with each other:
/// serial mode needs its actor's state from between episodes; distributed mode needs its
/// runtime state, with step, updates, policy version and transitions inserted alike, or
/// the resumed run would count from a different point than its buffer and weights.
fn check_mode(state: &TrainingState, serial: bool, path: &Path) -> Result<(), CheckpointError> {
    let refuse = |why: String| {
        Err(CheckpointError::Restore(format!(
            "{}: {why}",
            path.display()
        )))
    };
    if serial {
        return match &state.actor {
            None => refuse(
                "a distributed run's checkpoint (no actor state); resume it in distributed \
                 mode (learner train --run-id ID --resume DIR)"
                    .into(),
            ),
            Some(actor) if actor.obs.is_some() => refuse(
                "checkpointed inside an episode; serial mode checkpoints between episodes".into(),
            ),
            Some(_) => Ok(()),
        };
    }
    let Some(runtime) = &state.runtime else {
        return refuse(
            "a serial run's checkpoint (no learner runtime state); resume it in serial mode \
             (learner train --serial --resume DIR)"
                .into(),
        );
    };
    let transport = &runtime.transport;
    if runtime.policy_version != state.updates
        || transport.inserted != state.step
        || state.replay.inserted() != state.step
    {
        return refuse(format!(
            "inconsistent counters: step {}, updates {}, policy version {}, transitions \
             inserted {} (transport) and {} (replay buffer)",
            state.step,
            state.updates,
            runtime.policy_version,
            transport.inserted,
            state.replay.inserted()
        ));
    }
    Ok(())
}

/// Restores `dir/state.bin` into a learner (and, in serial mode, its actor and
/// environment) built from `cfg`, after checking that the state can continue this run in
/// this mode: one rule for both modes. The replay buffer keeps the capacity the learner's
/// was built with when that is larger (a run extended with more steps). Serial mode's
/// environment replays the checkpoint's episode resets, which restores its generator.
pub fn restore(
    dir: &Path,
    cfg: &TrainConfig,
    learner: &mut Learner,
    serial: Option<ActorParts<'_>>,
) -> Result<Resumed, CheckpointError> {
    let path = dir.join(STATE_FILE);
    let state = read_state(dir)?;
    check_resumable(&state, cfg, &path)?;
    // A state written before this build refused to save diverged agents: resuming it would
    // publish NaN weights to every actor.
    if let Some(what) = state.agent.first_non_finite() {
        return Err(CheckpointError::Restore(format!(
            "{}: the agent's {what} holds NaN or infinite values (training had diverged when \
             it was written); it cannot be resumed",
            path.display()
        )));
    }
    check_mode(&state, serial.is_some(), &path)?;
    let TrainingState {
        step,
        updates,
        episodes,
        wall_s,
        last_eval,
        agent: state_agent,
        replay: state_replay,
        sample_rng: state_sample_rng,
        actor: state_actor,
        counters,
        runtime,
        ..
    } = state;
    let (agent, replay, sample_rng) = learner.parts_mut();
    if state_replay.shape() != replay.shape() {
        return Err(CheckpointError::Restore(format!(
            "{}: replay transitions of shape {:?}, this run stores {:?}",
            path.display(),
            state_replay.shape(),
            replay.shape()
        )));
    }
    agent.load_state(&state_agent)?;
    if agent.updates() != updates {
        return Err(CheckpointError::Restore(format!(
            "{}: {} updates in the header, {} in the agent state",
            path.display(),
            updates,
            agent.updates()
        )));
    }
    let capacity = replay.capacity();
    *replay = state_replay;
    if capacity > replay.capacity() {
        replay.grow(capacity);
    }
    *sample_rng = state_sample_rng;
    if let (Some(parts), Some(actor)) = (serial, state_actor) {
        parts
            .actor
            .restore_state(actor.into())
            .map_err(|e| CheckpointError::Restore(format!("{}: actor: {e}", path.display())))?;
        parts
            .actor
            .load_policy(learner.agent().policy().params())
            .map_err(|e| CheckpointError::Restore(format!("{}: policy: {e}", path.display())))?;
        replay_env_resets(parts.env, episodes).map_err(|e| {
            CheckpointError::Restore(format!(
                "{}: replaying the environment's resets: {e}",
                path.display()
            ))
        })?;
    }
    let evaluate_on_env_server = counters
        .iter()
        .any(|(name, value)| name == EVALUATE_ON_ENV_SERVER && *value != 0);
    Ok(Resumed {
        step,
        episodes,
        wall_s,
        last_eval,
        runtime,
        evaluate_on_env_server,
    })
}

/// A run's counters at a checkpoint.
#[derive(Debug, Clone, Copy)]
pub struct Counters {
    /// Environment steps (transitions inserted).
    pub step: u64,
    /// Episodes the training environment started (serial mode; 0 for distributed).
    pub episodes: u64,
    pub wall_s: f64,
}

/// What a checkpoint reads: the learner, and the parts only one mode has.
pub struct CheckpointView<'a> {
    pub learner: &'a Learner,
    /// Serial mode: the in-process actor (its generator and exploration schedule).
    pub actor: Option<&'a Actor>,
    /// Distributed mode: the transport's counters and where evaluations are scored.
    pub distributed: Option<DistributedPart<'a>>,
}

/// Distributed mode's part of a checkpoint.
#[derive(Clone, Copy)]
pub struct DistributedPart<'a> {
    pub transport: &'a TransportStats,
    /// Evaluations are scored on the env-server ([`EVALUATE_ON_ENV_SERVER`]).
    pub evaluate_on_env_server: bool,
}

/// The bytes of `state.bin` (the replay buffer is encoded in place, not copied first),
/// written here ([`write_files`]) or by a writer on another thread.
pub fn state_bytes(
    cfg: &TrainConfig,
    counters: Counters,
    last_eval: Option<&Evaluation>,
    view: CheckpointView<'_>,
) -> Result<Vec<u8>, CheckpointError> {
    let last_eval = last_eval.cloned();
    let agent = view.learner.agent();
    let agent_state = agent.save_state();
    // Checked before either file is written (the weights are encoded beside this state):
    // a diverged agent never replaces a good checkpoint.
    if let Some(what) = agent_state.first_non_finite() {
        return Err(CheckpointError::NonFinite {
            what,
            step: counters.step,
        });
    }
    let actor = view.actor.map(|a| ActorSnapshot::from(a.state()));
    let runtime = view.distributed.map(|d| RuntimeState {
        policy_version: agent.updates(),
        transport: d.transport.clone(),
    });
    let counter_entries: Vec<(String, u64)> = view
        .distributed
        .map(|d| {
            vec![(
                EVALUATE_ON_ENV_SERVER.to_string(),
                u64::from(d.evaluate_on_env_server),
            )]
        })
        .unwrap_or_default();
    let state = TrainingStateRef {
        config_toml: &cfg.to_toml(),
        step: counters.step,
        updates: agent.updates(),
        episodes: counters.episodes,
        wall_s: counters.wall_s,
        last_eval: &last_eval,
        agent: &agent_state,
        replay: view.learner.replay(),
        sample_rng: view.learner.sample_rng(),
        actor: &actor,
        counters: &counter_entries,
        runtime: &runtime,
    };
    encode_ref(&state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_agents::replay::{TransitionShape, TransitionView};
    use rand::{RngCore, SeedableRng};

    const SHAPE: TransitionShape = TransitionShape {
        obs: 2,
        action: 1,
        reward: 1,
        observables: 1,
        alpha: 0,
    };

    /// Transition `k`: every field holds `k` (so rows can be told apart).
    fn push(replay: &mut ReplayBuffer, k: f32) {
        replay
            .push(&TransitionView {
                obs: &[k, k],
                action: &[k],
                reward: &[k],
                next_obs: &[k, k],
                done: 1.0,
                observables: &[k],
                alpha: &[],
            })
            .expect("push");
    }

    /// An agent's state with one of each kind of entry.
    fn agent_state() -> AgentState {
        let mut agent = AgentState::new("td3");
        agent.put_tensor("actor", &[1.0, -2.5, f32::MIN_POSITIVE]);
        let mut adam = lcrl_nn::Adam::new(3, 1e-3);
        let mut p = [0.1f32, 0.2, 0.3];
        adam.step(&mut p, &[0.5, -0.5, 1.0]).expect("step");
        agent.put_adam("actor", &adam);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        rand::RngCore::next_u64(&mut rng);
        agent.put_rng("target_noise", &rng);
        agent.put_counter("updates", 17);
        agent.put_f64s("normal", &[1.0, f64::NAN]);
        agent
    }

    fn sample_state() -> TrainingState {
        let mut replay = ReplayBuffer::new(SHAPE, 8);
        for k in 0..5 {
            push(&mut replay, k as f32);
        }
        let agent = agent_state();
        TrainingState {
            config_toml: TrainConfig::defaults("8d", lcrl_agents::config::AgentKind::Td3).to_toml(),
            step: 5,
            updates: 17,
            episodes: 5,
            wall_s: 1.5,
            last_eval: Some(Evaluation {
                step: 4,
                heat: f64::NAN,
                ..Default::default()
            }),
            agent,
            replay,
            sample_rng: ChaCha8Rng::seed_from_u64(9),
            actor: Some(ActorSnapshot {
                rng: ChaCha8Rng::seed_from_u64(11),
                steps: 5,
                obs: None,
                alpha: vec![],
            }),
            counters: vec![("weights_version".into(), 4)],
            runtime: Some(RuntimeState {
                policy_version: 17,
                transport: TransportStats {
                    received_per_actor: [(0, 3), (5, 2)].into(),
                    last_sequence: [(0, 4), (5, 2)].into(),
                    incarnation: [(0, 0x1234_0000_0042), (5, 7)].into(),
                    previous_incarnation: [(0, (0x1000_0000_0041, 9))].into(),
                    restarts: 1,
                    inserted: 5,
                    lost_at_restart: 1,
                    resumed_from: vec![3],
                    ..Default::default()
                },
            }),
        }
    }

    #[test]
    fn a_state_round_trips_through_its_bytes() {
        let state = sample_state();
        let bytes = to_bytes(&state).expect("encode");
        let back = from_bytes(&bytes, Path::new("mem")).expect("decode");
        // NaN ≠ NaN: compare the parts without NaNs directly, the rest by their bits.
        assert_eq!(back.replay, state.replay);
        assert_eq!(back.sample_rng, state.sample_rng);
        assert_eq!(back.actor, state.actor);
        assert_eq!(back.agent.tensors, state.agent.tensors);
        assert_eq!(back.agent.optimisers, state.agent.optimisers);
        assert_eq!(back.agent.rngs, state.agent.rngs);
        assert_eq!(back.counters, state.counters);
        assert_eq!(back.runtime, state.runtime);
        let nan_bits = |s: &TrainingState| s.agent.f64_arrays[0].1[1].to_bits();
        assert_eq!(nan_bits(&back), nan_bits(&state));
        assert_eq!(to_bytes(&back).expect("encode"), bytes);
        // A restored generator continues the same stream.
        let (mut a, mut b) = (
            state.agent.rng("target_noise").expect("rng"),
            back.agent.rngs[0].1.clone(),
        );
        assert_eq!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn config_differences_name_every_changed_key_but_steps() {
        let state = sample_state();
        let mut cfg = TrainConfig::defaults("8d", lcrl_agents::config::AgentKind::Td3);
        cfg.steps += 100;
        // Threads per update change the time, not the bits: a resume may choose them.
        cfg.td3.threads = 3 - cfg.td3.threads;
        assert!(
            config_differences(&state, &cfg, Path::new("s"))
                .expect("diff")
                .is_empty()
        );
        cfg.seed = 99;
        cfg.td3.hidden = vec![8];
        let d = config_differences(&state, &cfg, Path::new("s")).expect("diff");
        assert_eq!(d.len(), 2, "{d:?}");
        assert!(d[0].starts_with("seed: 0 → 99"), "{d:?}");
        assert!(d[1].starts_with("td3.hidden: [256, 256] → [8]"), "{d:?}");
    }

    #[test]
    fn grown_buffers_keep_their_rows_oldest_first() {
        // Wrapped: capacity 4 after 6 pushes holds 2, 3, 4, 5 (slots 4, 5, 2, 3).
        let mut replay = ReplayBuffer::new(SHAPE, 4);
        for k in 0..6 {
            push(&mut replay, k as f32);
        }
        replay.grow(6);
        push(&mut replay, 6.0);
        assert_eq!(
            (replay.len(), replay.capacity(), replay.inserted()),
            (5, 6, 7)
        );
        assert_eq!(replay.stored().1, &[2.0, 3.0, 4.0, 5.0, 6.0]);
        // Unfilled: growing is the same as having been built larger.
        let (mut small, mut large) = (ReplayBuffer::new(SHAPE, 3), ReplayBuffer::new(SHAPE, 7));
        for k in 0..3 {
            push(&mut small, k as f32);
            push(&mut large, k as f32);
        }
        small.grow(7);
        assert_eq!(small, large);
    }
}

#[cfg(test)]
mod non_finite_tests {
    use super::*;
    use lcrl_agents::config::AgentKind;

    #[test]
    fn a_diverged_agent_gives_no_checkpoint_bytes_and_names_the_tensor() {
        let cfg = TrainConfig::defaults("8d", AgentKind::SparseLcTd3);
        let spec = crate::run::setup(&cfg).unwrap().spec;
        let mut learner =
            Learner::new(&cfg, &spec, &crate::config::agent_shape(&spec, &cfg)).unwrap();
        let counters = Counters {
            step: 700,
            episodes: 0,
            wall_s: 1.0,
        };
        let view = |learner: &Learner| -> Result<Vec<u8>, CheckpointError> {
            let view = CheckpointView {
                learner,
                actor: None,
                distributed: None,
            };
            state_bytes(&cfg, counters, None, view)
        };
        assert!(view(&learner).is_ok(), "a fresh agent is finite");
        let mut state = learner.agent().save_state();
        let name = state.tensors[1].name.clone();
        state.tensors[1].values[0] = f32::NAN;
        learner.agent_mut().load_state(&state).unwrap();
        match view(&learner) {
            Err(CheckpointError::NonFinite { what, step: 700 }) => assert_eq!(what, name),
            other => panic!("a NaN weight was encoded: {:?}", other.map(|b| b.len())),
        }
        // An optimiser's moment blown to infinity is caught too.
        let mut state = learner.agent().save_state();
        state.tensors[1].values[0] = 0.0;
        state.optimisers[0].v[0] = f32::INFINITY;
        learner.agent_mut().load_state(&state).unwrap();
        let err = view(&learner).expect_err("an infinite moment was encoded");
        assert!(err.to_string().contains("its optimiser"), "{err}");
    }

    #[test]
    fn a_state_with_nan_weights_written_elsewhere_is_not_resumed() {
        let cfg = TrainConfig::defaults("8d", AgentKind::SparseLcTd3);
        let spec = crate::run::setup(&cfg).unwrap().spec;
        let shape = crate::config::agent_shape(&spec, &cfg);
        let mut learner = Learner::new(&cfg, &spec, &shape).unwrap();
        let counters = Counters {
            step: 700,
            episodes: 0,
            wall_s: 1.0,
        };
        let view = CheckpointView {
            learner: &learner,
            actor: None,
            distributed: None,
        };
        let bytes = state_bytes(&cfg, counters, None, view).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut state = from_bytes(&bytes, &dir.path().join(STATE_FILE)).unwrap();
        // As an older build (or another tool) could have written it.
        state.agent.tensors[0].values[2] = f32::NAN;
        write_state(dir.path(), &state).unwrap();
        let Err(err) = restore(dir.path(), &cfg, &mut learner, None) else {
            panic!("a NaN state was resumed");
        };
        assert!(err.to_string().contains("cannot be resumed"), "{err}");
    }
}
