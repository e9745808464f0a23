//! Serial training: environment, actor and learner in one process, no IPC (Sample Factory's
//! debugging mode, and the reference the distributed runtime must reproduce bit for bit).
//!
//! The loop is the paper's: the actor observes s and acts with exploration noise, the
//! transition `(s, a, r, s', d, o)` goes into the replay buffer, and after the warm-up the
//! learner makes `updates_per_step` updates per inserted transition, after which the actor
//! takes the new policy weights. Every `eval.every` steps the deterministic policy is scored.
//!
//! `pareto` runs (objective `Vector`: the reward is (−Ĥ, −T̂)) train the conditional
//! multi-objective agents: the actor draws α = (u, 1 − u) per episode, the replay buffer
//! stores it, and each evaluation scores the policy at `eval.preferences` values of α
//! ([`crate::pareto`]), logging the NH of its in-band front; at the end the run directory
//! also holds `front.csv` (the final policy's in-band points) and `optimum_front.csv` (the
//! reference optimiser's front).

use std::path::{Path, PathBuf};
use std::time::Instant;

use lcrl_actor::{Actor, Exploration};
use lcrl_nn::Mlp;
use lcrl_physics::optimum::{ReferenceOptimum, reference_optimum};
use lcrl_physics::pendulum;
use lcrl_physics::registry::{Choice, EnvOptions, build_env, load_linac};
use lcrl_physics::{BandConstraint, Env, EnvSpec, Linac, Objective, Problem};
use serde::{Deserialize, Serialize};

use crate::checkpoint;
use crate::config::{TrainConfig, objective_name, seeds};
use crate::learner::Learner;
use crate::metrics::{Evaluation, FileError, keep_rows_up_to};
use crate::pareto::{OptimumFront, ParetoEvaluation, evaluate_front, optimum_front};
use lcrl_agents::config::AgentKind;
use lcrl_agents::equation::ExactModel;
use lcrl_agents::replay::ReplayError;
use lcrl_agents::{Agent, AgentShape, preference_dim};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Registry(#[from] lcrl_physics::registry::RegistryError),
    #[error(transparent)]
    Env(#[from] lcrl_physics::EnvError),
    #[error(transparent)]
    Agent(#[from] lcrl_agents::AgentError),
    #[error(transparent)]
    Nn(#[from] lcrl_nn::NnError),
    #[error("policy: {0}")]
    Policy(#[from] lcrl_actor::LoadPolicyError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Optimum(#[from] lcrl_physics::optimum::OptimumError),
    #[error(transparent)]
    Pareto(#[from] crate::pareto::ParetoError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Checkpoint(String),
    #[error(
        "{}: this directory already holds a run (metrics.csv); choose another --out, or \
         continue it with --resume",
        .0.display()
    )]
    RunExists(PathBuf),
    #[error(transparent)]
    RunLock(#[from] crate::run_lock::RunLockError),
    #[error(transparent)]
    State(#[from] crate::checkpoint::CheckpointError),
    /// SIGINT/SIGTERM (serial mode); with checkpoints on, the state at `step` is in
    /// `state.bin`.
    #[error("interrupted at step {step}{}", if *checkpointed { " (checkpoint written: continue with --resume)" } else { "" })]
    Interrupted { step: u64, checkpointed: bool },
}

impl From<FileError> for TrainError {
    fn from(e: FileError) -> Self {
        TrainError::Io {
            path: e.path,
            source: e.source,
        }
    }
}

/// `summary.json` of a run. Read back leniently (`learner summarize`, `learner report`):
/// fields added later are ignored and missing ones take their defaults, so summaries from
/// older or newer builds can be gathered together.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Summary {
    pub problem: String,
    pub agent: String,
    pub objective: String,
    pub seed: u64,
    pub steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    pub final_eval: Evaluation,
    /// All evaluation configurations inside the true energy band (CEBAF).
    pub converged: bool,
    /// Gap of the run's objective to the reference optimum, in % (CEBAF only).
    pub gap_pct: Option<f64>,
    pub gap_heat_pct: Option<f64>,
    pub gap_trip_pct: Option<f64>,
    pub optimum: Option<OptimumSummary>,
    /// Sparse-LC-TD3's learned equation against the exact one (`equation.txt` in full).
    pub equation: Option<EquationSummary>,
    /// `pareto` runs: NH of the final policy's in-band front (`front.csv`) and of the
    /// reference optimiser's front (`optimum_front.csv`), in the problem's box.
    #[serde(default)]
    pub nh: Option<f64>,
    #[serde(default)]
    pub optimum_nh: Option<f64>,
    /// Distributed runs: the settings the env-server applied (steps, ramps' included) and
    /// the moves its energy interlock undid, as it counted them when the run ended (since
    /// the server started; with `--evaluate-on env-server`, the evaluations' too).
    #[serde(default)]
    pub machine_steps: Option<u64>,
    #[serde(default)]
    pub interlock_trips: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EquationSummary {
    pub learned: String,
    pub exact: String,
    pub intercept_rel_error: f64,
    /// Largest relative error over the linear action coefficients.
    pub max_coef_rel_error: f64,
    /// Terms above τ = 0.05 that the exact model does not have.
    pub spurious: Vec<String>,
}

/// The reference optimiser's numbers for the run's problem (they need the analytic model).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimumSummary {
    pub min_heat: f64,
    pub trip_at_min_heat: f64,
    pub min_trip: f64,
    pub heat_at_min_trip: f64,
    pub multi_heat: f64,
    pub multi_trip: f64,
}

/// What a run is trained on: the environment and, for CEBAF, its model for scoring.
pub(crate) struct Setup {
    pub env: Box<dyn Env>,
    pub eval_env: Box<dyn Env>,
    pub spec: EnvSpec,
    pub cebaf: Option<(&'static Problem, Linac)>,
    pub policy_io: PolicyIo,
}

/// Builds what a run is trained on, after the checks that need the problem's environment:
/// the cavity table is the one the run started with, the margin leaves a band, and the run
/// fits in memory ([`check_memory`]); so a refused run has allocated nothing large.
pub(crate) fn setup(cfg: &TrainConfig) -> Result<Setup, TrainError> {
    cfg.check_table()?;
    let choice = Choice::by_name(&cfg.problem)?;
    let options = |seed| EnvOptions {
        problem: &cfg.problem,
        table: cfg.table.as_deref(),
        objective: Some(cfg.objective),
        seed,
        t_max: matches!(choice, Choice::Pendulum).then_some(cfg.constraint.tmax),
    };
    let (env, _) = build_env(&options(seeds::stream(cfg.seed, seeds::ENV)))?;
    let (eval_env, _) = build_env(&options(cfg.eval.seed))?;
    let spec = env.spec().clone();
    cfg.validate_for(&spec)?;
    check_memory(cfg, &spec, available_memory())?;
    let cebaf = match choice {
        Choice::Cebaf(problem) => Some((problem, load_linac(problem, cfg.table.as_deref())?)),
        Choice::Pendulum => None,
    };
    let policy_io = PolicyIo::new(
        &spec,
        cebaf.as_ref().map(|(_, linac)| linac),
        &spec.objective_names[..preference_dim(spec.objective_names.len())],
    );
    Ok(Setup {
        env,
        eval_env,
        spec,
        cebaf,
        policy_io,
    })
}

/// The checks a run passes before it starts (those of [`TrainConfig::validate`] and of
/// [`setup`]: the problem, its table, the margin, the memory), for a command line to refuse
/// bad input before it creates or reopens anything.
pub fn preflight(cfg: &TrainConfig) -> Result<(), TrainError> {
    cfg.validate()?;
    setup(cfg).map(drop)
}

/// What a run allocates, in bytes, at the least: the replay buffer, the networks with their
/// target copies, gradients and Adam moments, and one batch workspace per network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryNeed {
    pub replay: f64,
    pub networks: f64,
    pub workspaces: f64,
    /// The evaluation's start states and the rows it records, per configuration (and per
    /// preference, for Pareto runs).
    pub evaluation: f64,
}

impl MemoryNeed {
    pub fn total(&self) -> f64 {
        self.replay + self.networks + self.workspaces + self.evaluation
    }
}

/// [`MemoryNeed`] of `cfg` on an environment of `spec`. In f64, so that absurd sizes give a
/// large number rather than an overflow.
pub fn memory_need(cfg: &TrainConfig, spec: &EnvSpec) -> MemoryNeed {
    const F32: f64 = 4.0;
    let shape = agent_shape(spec, cfg);
    let (sd, ad, rd, od) = (
        shape.state_dim as f64,
        shape.action_dim as f64,
        shape.reward_dim as f64,
        shape.observable_dim as f64,
    );
    let kd = preference_dim(shape.reward_dim) as f64;
    let layers = |inputs: f64, hidden: &[usize], outputs: f64| {
        let mut sizes = vec![inputs];
        sizes.extend(hidden.iter().map(|&h| h as f64));
        sizes.push(outputs);
        let params: f64 = sizes.windows(2).map(|w| (w[0] + 1.0) * w[1]).sum();
        let widest = sizes.iter().copied().fold(0.0, f64::max);
        // Activations of every layer, and the two widest-layer buffers of a Workspace.
        let workspace = cfg.td3.batch_size as f64 * (sizes.iter().sum::<f64>() + 2.0 * widest);
        (params, workspace)
    };
    let (actor, actor_ws) = layers(sd + kd, &cfg.td3.hidden, ad);
    let (critic, critic_ws) = layers(sd + ad + kd, &cfg.td3.hidden, rd);
    // Parameters, target copy, gradient, Adam's m and v.
    let mut networks = 5.0 * (actor + 2.0 * critic);
    let mut workspaces = actor_ws + 2.0 * critic_ws;
    if cfg.agent == AgentKind::LcTd3 {
        let (surrogate, surrogate_ws) = layers(sd + ad, &cfg.constraint.surrogate_hidden, od);
        networks += 4.0 * surrogate;
        workspaces += surrogate_ws;
    }
    let capacity = cfg.td3.replay_capacity.min(cfg.steps as usize).max(1) as f64;
    let row = 2.0 * sd + ad + rd + od + kd + 1.0;
    const F64: f64 = 8.0;
    let evaluated = cfg.eval.configurations as f64 * (cfg.eval.preferences.max(1) as f64);
    MemoryNeed {
        replay: F32 * capacity * row,
        networks: F32 * networks,
        workspaces: F32 * workspaces,
        evaluation: F64 * evaluated * (2.0 * sd + ad + rd + od),
    }
}

/// The memory this machine has available for a new process, in bytes: `MemAvailable` of
/// /proc/meminfo; `None` where it cannot be read (then no run is refused for its size).
pub fn available_memory() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}

/// Refuses a run whose [`memory_need`] exceeds `available` bytes, naming the sizes, before
/// anything is allocated (an allocation that fails aborts the process).
pub fn check_memory(
    cfg: &TrainConfig,
    spec: &EnvSpec,
    available: Option<f64>,
) -> Result<(), TrainError> {
    let Some(available) = available else {
        return Ok(());
    };
    let need = memory_need(cfg, spec);
    if need.total() <= available {
        return Ok(());
    }
    let gib = |b: f64| format!("{:.3} GiB", b / f64::from(1u32 << 30));
    Err(TrainError::Config(crate::config::ConfigError::Invalid(
        format!(
            "the run needs about {} of memory and this machine has {} available \
             (MemAvailable): td3.hidden {:?} and td3.batch_size {} take {} for the networks \
             and {} for their batch workspaces, td3.replay_capacity {} (of {} steps) {} for \
             the replay buffer, eval.configurations {} {} for the evaluations; choose \
             smaller sizes",
            gib(need.total()),
            gib(available),
            cfg.td3.hidden,
            cfg.td3.batch_size,
            gib(need.networks),
            gib(need.workspaces),
            cfg.td3.replay_capacity,
            cfg.steps,
            gib(need.replay),
            cfg.eval.configurations,
            gib(need.evaluation),
        ),
    )))
}

/// What one evaluation configuration (CEBAF) or episode (Pendulum) of the deterministic
/// policy gave: `learner evaluate` writes one row of `evaluation.csv` per row.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRow {
    /// The seed its start state was reset with.
    pub seed: u64,
    /// The start state, as the policy read it (without α).
    pub state: Vec<f32>,
    /// CEBAF: the policy's action, in `[-1, 1]`; empty for an episode of many steps.
    pub action: Vec<f32>,
    /// CEBAF: the configuration's reward; Pendulum: the episode's return.
    pub reward: f64,
    /// CEBAF observables (NaN for Pendulum).
    pub energy: f64,
    pub heat: f64,
    pub trip: f64,
    pub steps: usize,
    /// Steps inside the true constraint band (CEBAF: 1 or 0).
    pub in_band_steps: usize,
}

/// An evaluation's means with its rows, before the surrogate's error is known.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// `surrogate_error` is NaN: scoring needs no agent.
    pub eval: Evaluation,
    pub rows: Vec<EvalRow>,
    /// The states, actions and true constrained observable the surrogate is checked on.
    states: Vec<f32>,
    actions: Vec<f32>,
    observed: Vec<f64>,
}

/// Score the deterministic policy (see [`Evaluation`]).
pub fn evaluate(
    env: &mut dyn Env,
    policy: &Mlp,
    agent: &mut dyn Agent,
    cfg: &TrainConfig,
    band: &BandConstraint,
) -> Result<Evaluation, TrainError> {
    let scored = score(env, policy, cfg, band)?;
    let mut eval = scored.eval;
    eval.surrogate_error =
        surrogate_error(agent, &scored.states, &scored.actions, &scored.observed);
    Ok(eval)
}

/// [`evaluate`] without an agent: the means and every configuration's (or episode's) row.
pub fn score(
    env: &mut dyn Env,
    policy: &Mlp,
    cfg: &TrainConfig,
    band: &BandConstraint,
) -> Result<Scored, TrainError> {
    let spec = env.spec().clone();
    let mut action = vec![0.0f32; spec.action_dim];
    let mut env_action = Vec::new();
    let mut eval = Evaluation {
        heat: f64::NAN,
        trip: f64::NAN,
        energy: f64::NAN,
        surrogate_error: f64::NAN,
        ..Default::default()
    };
    let (mut states, mut actions, mut observed) = (Vec::new(), Vec::new(), Vec::new());
    let mut rows = Vec::new();
    if spec.episode_len == 1 {
        let n = cfg.eval.configurations;
        let (mut reward, mut heat, mut trip, mut energy, mut inside) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for i in 0..n {
            let seed = cfg.eval.seed + i as u64;
            let obs: Vec<f32> = env.reset(Some(seed))?.iter().map(|&x| x as f32).collect();
            policy.act(&obs, &mut action)?;
            lcrl_physics::to_env_units(
                &action,
                &spec.action_low,
                &spec.action_high,
                &mut env_action,
            );
            let step = env.step(&env_action)?;
            let o = step.observables[band.observable];
            let r = step.reward.iter().sum::<f64>();
            let row = EvalRow {
                seed,
                state: obs,
                action: action.clone(),
                reward: r,
                energy: step.observables[0],
                heat: step.observables.get(1).copied().unwrap_or(f64::NAN),
                trip: step.observables.get(2).copied().unwrap_or(f64::NAN),
                steps: 1,
                in_band_steps: usize::from(band.contains(o)),
            };
            reward += r;
            energy += row.energy;
            heat += row.heat;
            trip += row.trip;
            inside += row.in_band_steps;
            states.extend_from_slice(&row.state);
            actions.extend_from_slice(&action);
            observed.push(o);
            rows.push(row);
        }
        let nf = n as f64;
        eval.reward = reward / nf;
        eval.heat = heat / nf;
        eval.trip = trip / nf;
        eval.energy = energy / nf;
        eval.in_band = inside as f64 / nf;
    } else {
        let (mut total, mut inside, mut steps) = (0.0, 0usize, 0usize);
        for i in 0..cfg.eval.episodes {
            let seed = cfg.eval.seed + i as u64;
            let mut obs: Vec<f32> = env.reset(Some(seed))?.iter().map(|&x| x as f32).collect();
            let mut row = EvalRow {
                seed,
                state: obs.clone(),
                action: Vec::new(),
                reward: 0.0,
                energy: f64::NAN,
                heat: f64::NAN,
                trip: f64::NAN,
                steps: 0,
                in_band_steps: 0,
            };
            loop {
                policy.act(&obs, &mut action)?;
                lcrl_physics::to_env_units(
                    &action,
                    &spec.action_low,
                    &spec.action_high,
                    &mut env_action,
                );
                let step = env.step(&env_action)?;
                let o = step.observables[band.observable];
                let r = step.reward.iter().sum::<f64>();
                total += r;
                row.reward += r;
                inside += usize::from(band.contains(o));
                row.in_band_steps += usize::from(band.contains(o));
                steps += 1;
                row.steps += 1;
                if i == 0 {
                    states.extend_from_slice(&obs);
                    actions.extend_from_slice(&action);
                    observed.push(o);
                }
                if step.done() {
                    break;
                }
                obs = step.next_obs.iter().map(|&x| x as f32).collect();
            }
            rows.push(row);
        }
        eval.reward = total / cfg.eval.episodes.max(1) as f64;
        eval.in_band = inside as f64 / steps.max(1) as f64;
    }
    Ok(Scored {
        eval,
        rows,
        states,
        actions,
        observed,
    })
}

/// Score a conditional policy at every evaluation preference ([`crate::pareto`]); the
/// [`Evaluation`]'s means are over those preferences' configurations.
pub fn evaluate_pareto(
    env: &mut dyn Env,
    policy: &Mlp,
    agent: &mut dyn Agent,
    cfg: &TrainConfig,
    problem: &Problem,
    band: &BandConstraint,
) -> Result<(Evaluation, ParetoEvaluation), TrainError> {
    let (mut eval, front) = score_pareto(env, policy, cfg, problem, band)?;
    let observed: Vec<f64> = front.points.iter().map(|p| p.energy).collect();
    eval.surrogate_error = surrogate_error(agent, &front.states, &front.actions, &observed);
    Ok((eval, front))
}

/// [`evaluate_pareto`] without an agent (`surrogate_error` NaN).
pub fn score_pareto(
    env: &mut dyn Env,
    policy: &Mlp,
    cfg: &TrainConfig,
    problem: &Problem,
    band: &BandConstraint,
) -> Result<(Evaluation, ParetoEvaluation), TrainError> {
    let front = evaluate_front(
        env,
        policy,
        problem,
        band,
        cfg.eval.seed,
        cfg.eval.preferences,
    )?;
    let n = front.points.len().max(1) as f64;
    let mean =
        |f: fn(&crate::pareto::PolicyPoint) -> f64| front.points.iter().map(f).sum::<f64>() / n;
    let eval = Evaluation {
        reward: mean(|p| p.scalarised_reward),
        heat: mean(|p| p.heat),
        trip: mean(|p| p.trip),
        energy: mean(|p| p.energy),
        in_band: front.in_band_fraction(),
        surrogate_error: f64::NAN,
        nh: Some(front.nh),
        ..Default::default()
    };
    Ok((eval, front))
}

/// Mean of |ô − o| / max(|o|, 1e-6): the surrogate's relative error on given pairs.
fn surrogate_error(
    agent: &mut dyn Agent,
    states: &[f32],
    actions: &[f32],
    observed: &[f64],
) -> f64 {
    match agent.predict_observable(states, actions, observed.len()) {
        Some(pred) if !observed.is_empty() => {
            pred.iter()
                .zip(observed)
                .map(|(&p, &o)| (f64::from(p) - o).abs() / o.abs().max(1e-6))
                .sum::<f64>()
                / observed.len() as f64
        }
        _ => f64::NAN,
    }
}

/// Run directory: `config.toml`, `metrics.csv`, `train.csv` and `tensorboard/`
/// ([`crate::diagnostics`]), `summary.json`, `equation.txt` (sparse agents),
/// `checkpoint.safetensors`.
pub struct RunDir {
    pub path: PathBuf,
    metrics: csv::Writer<std::fs::File>,
    pub diagnostics: crate::diagnostics::TrainLog,
    /// Held for the run's whole life: no second learner writes here meanwhile.
    _lock: crate::run_lock::RunLock,
}

impl RunDir {
    /// Refuses a directory that already holds a run (a new run would overwrite it).
    pub fn check_new(path: &Path) -> Result<(), TrainError> {
        let metrics_path = path.join("metrics.csv");
        if metrics_path.exists() {
            return Err(TrainError::RunExists(path.to_path_buf()));
        }
        Ok(())
    }

    /// Create (or reuse an empty) directory; refuse one that already holds a run.
    pub fn create(path: &Path, cfg: &TrainConfig) -> Result<Self, TrainError> {
        Self::check_new(path)?;
        std::fs::create_dir_all(path).map_err(FileError::at(path))?;
        let lock = crate::run_lock::RunLock::acquire(path)?;
        // Another learner may have made it a run between the check and the lock.
        Self::check_new(path)?;
        let metrics_path = path.join("metrics.csv");
        let config_path = path.join("config.toml");
        std::fs::write(&config_path, cfg.to_toml()).map_err(FileError::at(&config_path))?;
        let file = std::fs::File::create(&metrics_path).map_err(FileError::at(&metrics_path))?;
        let mut metrics = csv::Writer::from_writer(file);
        metrics
            .write_record(Evaluation::CSV_COLUMNS)
            .and_then(|()| metrics.flush().map_err(csv::Error::from))
            .map_err(FileError::csv(&metrics_path))?;
        let mut diagnostics = crate::diagnostics::TrainLog::create(path, &cfg.log)?;
        diagnostics.configuration(0, &cfg.to_toml())?;
        Ok(Self {
            path: path.to_path_buf(),
            metrics,
            diagnostics,
            _lock: lock,
        })
    }

    /// Reopen a run directory to resume it after `step`: `config.toml` rewritten (a resume
    /// may change `steps`), `metrics.csv` and `train.csv` cut back to their rows up to
    /// `step` (later ones were logged by the run after its checkpoint) and appended to.
    pub fn reopen(path: &Path, cfg: &TrainConfig, step: u64) -> Result<Self, TrainError> {
        let lock = crate::run_lock::RunLock::acquire(path)?;
        // A learner killed while writing a checkpoint left its temporary file (the
        // checkpoint itself is whole: the old one or the new).
        let removed = crate::atomic_file::remove_leftovers(path).map_err(FileError::at(path))?;
        if removed > 0 {
            tracing::info!(
                "{}: removed {removed} temporary file(s) of an interrupted checkpoint write",
                path.display()
            );
        }
        let metrics_path = path.join("metrics.csv");
        keep_rows_up_to(&metrics_path, step)?;
        let config_path = path.join("config.toml");
        std::fs::write(&config_path, cfg.to_toml()).map_err(FileError::at(&config_path))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&metrics_path)
            .map_err(FileError::at(&metrics_path))?;
        let metrics = csv::Writer::from_writer(file);
        let mut diagnostics = crate::diagnostics::TrainLog::reopen(path, &cfg.log, step)?;
        // A resume may change steps: the configuration it runs under, from where it goes on.
        diagnostics.configuration(step, &cfg.to_toml())?;
        Ok(Self {
            path: path.to_path_buf(),
            metrics,
            diagnostics,
            _lock: lock,
        })
    }

    pub fn log(&mut self, eval: &Evaluation) -> Result<(), TrainError> {
        let p = self.path.join("metrics.csv");
        // Flushed row by row, so that a killed run leaves whole rows.
        self.metrics
            .write_record(eval.csv_cells())
            .and_then(|()| self.metrics.flush().map_err(csv::Error::from))
            .map_err(FileError::csv(&p))?;
        Ok(self.diagnostics.evaluation(eval)?)
    }

    pub fn write(&self, name: &str, contents: &[u8]) -> Result<(), TrainError> {
        let p = self.path.join(name);
        Ok(crate::atomic_file::write(&p, contents).map_err(FileError::at(&p))?)
    }
}

/// What the policy reads and what it sets: the checkpoint's policy card
/// ([`lcrl_nn::policy_file`]) without the network's shape.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyIo {
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    /// Physical range of each output, which the policy's `[-1, 1]` spans.
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    pub units: &'static str,
}

impl PolicyIo {
    /// CEBAF: each cavity's gradient (normalised to `[-1, 1]`, the state) in, its gradient
    /// setpoint in MV/m out; Pendulum: `cos θ, sin θ, θ̇` in, the torque out. A conditional
    /// policy reads the preference weights `α` after the state.
    pub fn new(spec: &EnvSpec, linac: Option<&Linac>, preferences: &[String]) -> Self {
        let (mut inputs, outputs, low, high, units) = match linac {
            Some(linac) => (
                linac
                    .cavities
                    .iter()
                    .map(|c| format!("{} gradient, normalised to [-1, 1]", c.id))
                    .collect::<Vec<_>>(),
                linac.cavities.iter().map(|c| c.id.clone()).collect(),
                linac.cavities.iter().map(|c| c.min_gradient()).collect(),
                linac.cavities.iter().map(|c| c.max_gradient()).collect(),
                "MV/m",
            ),
            None => (
                vec![
                    "cos theta".into(),
                    "sin theta".into(),
                    "theta dot (rad/s)".into(),
                ],
                vec!["torque".into()],
                spec.action_low.clone(),
                spec.action_high.clone(),
                "N m",
            ),
        };
        inputs.extend(preferences.iter().map(|p| format!("alpha.{p}")));
        Self {
            inputs,
            outputs,
            low,
            high,
            units,
        }
    }
}

/// Safetensors bytes of every agent tensor (PyTorch: `safetensors.torch.load_file`), with a
/// metadata card that makes the policy runnable without lcrl ([`lcrl_nn::policy_file`]) and
/// says which run made it.
pub fn checkpoint_bytes(
    agent: &dyn Agent,
    cfg: &TrainConfig,
    io: &PolicyIo,
    table_hash: u64,
    step: u64,
) -> Result<Vec<u8>, TrainError> {
    let card = lcrl_nn::PolicyCard::new(
        "actor",
        agent.policy(),
        io.inputs.clone(),
        io.outputs.clone(),
        io.low.clone(),
        io.high.clone(),
        io.units,
    )
    .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    let mut meta = card.to_metadata();
    meta.extend([
        (
            "lcrl.version".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("problem".to_string(), cfg.problem.clone()),
        ("agent".to_string(), cfg.agent.name().to_string()),
        (
            "objective".to_string(),
            objective_name(cfg.objective).to_string(),
        ),
        ("table_hash".to_string(), format!("{table_hash:016x}")),
        ("step".to_string(), step.to_string()),
        ("updates".to_string(), agent.updates().to_string()),
    ]);
    if let Some(terms) = agent.library_terms() {
        let json =
            serde_json::to_string(&terms).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        meta.push(("library.terms".to_string(), json));
    }
    lcrl_nn::policy_file::write_tensors(&agent.tensors(), meta)
        .map_err(|e| TrainError::Checkpoint(e.to_string()))
}

/// The agent's shape and constraint for an environment.
pub fn agent_shape(spec: &EnvSpec, cfg: &TrainConfig) -> AgentShape {
    AgentShape {
        state_dim: spec.obs_dim,
        action_dim: spec.action_dim,
        reward_dim: spec.objective_names.len(),
        observable_dim: spec.observable_names.len(),
        constraint: spec.constraint.tightened(cfg.constraint.margin),
    }
}

/// A progress reporter: a bar on a terminal, log lines otherwise.
pub trait Progress {
    fn on_eval(&mut self, eval: &Evaluation, total_steps: u64);
    fn finish(&mut self) {}
}

/// Plain log lines through `tracing`.
pub struct LogProgress;

impl Progress for LogProgress {
    fn on_eval(&mut self, e: &Evaluation, total: u64) {
        tracing::info!("{}", progress_line(e, total));
    }
}

/// The log line of one evaluation. The surrogate error appears only for an agent that has
/// a surrogate (TD3's is NaN: the CSV leaves its cell empty, and so does this line).
pub fn progress_line(e: &Evaluation, total: u64) -> String {
    let surrogate = match e.surrogate_error.is_finite() {
        true => format!("  surrogate err {:.2e}", e.surrogate_error),
        false => String::new(),
    };
    match e.nh {
        Some(nh) => format!(
            "step {}/{}  NH {:.2}  in-band {:.0}% of preferences  mean heat {:.3}  mean trip \
             {:.4}{surrogate}  {:.0} updates/s",
            e.step,
            total,
            nh,
            100.0 * e.in_band,
            e.heat,
            e.trip,
            e.updates_per_s
        ),
        None => format!(
            "step {}/{}  reward {:.4}  heat {:.3}  trip {:.4}  energy {:.3}  in-band \
             {:.0}%{surrogate}  {:.0} updates/s",
            e.step,
            total,
            e.reward,
            e.heat,
            e.trip,
            e.energy,
            100.0 * e.in_band,
            e.updates_per_s
        ),
    }
}

#[cfg(test)]
mod progress_line_tests {
    use super::*;

    #[test]
    fn the_line_names_the_surrogate_error_only_where_there_is_one() {
        let mut e = Evaluation {
            step: 1000,
            surrogate_error: f64::NAN,
            ..Evaluation::default()
        };
        let td3 = progress_line(&e, 5000);
        assert!(!td3.contains("surrogate") && !td3.contains("NaN"), "{td3}");
        assert!(td3.starts_with("step 1000/5000  reward"), "{td3}");
        e.surrogate_error = 1.5e-7;
        let lc = progress_line(&e, 5000);
        assert!(lc.contains("surrogate err 1.50e-7"), "{lc}");
        e.nh = Some(75.1);
        let pareto = progress_line(&e, 5000);
        assert!(
            pareto.contains("NH 75.10") && pareto.contains("surrogate err"),
            "{pareto}"
        );
    }
}

/// Train in one process. Writes the run directory and returns the summary.
pub fn train_serial(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
) -> Result<Summary, TrainError> {
    train_serial_with(cfg, out, progress, &SerialOptions::default())
}

/// Checkpointing and resuming of a serial run ([`crate::checkpoint`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SerialOptions {
    /// Write `state.bin` and `checkpoint.safetensors` every this many updates (at the first
    /// episode end once due) and at the end of the run; 0: only the final weights.
    pub checkpoint_every: u64,
    /// Continue the run in `out` from its `state.bin` instead of starting one.
    pub resume: bool,
}

/// `Some(problem)` for a pareto run (conditional multi-objective agents), which needs a CEBAF
/// problem's model to score its front; `None` for single-objective runs.
pub(crate) fn pareto_problem(
    cfg: &TrainConfig,
    cebaf: &Option<(&'static Problem, Linac)>,
) -> Result<Option<&'static Problem>, TrainError> {
    match (cfg.objective, cebaf) {
        (Objective::Vector, Some((problem, _))) => Ok(Some(*problem)),
        (Objective::Vector, None) => Err(TrainError::Config(crate::config::ConfigError::Invalid(
            format!("pareto runs need a CEBAF problem, not {}", cfg.problem),
        ))),
        _ => Ok(None),
    }
}

/// The actors' exploration schedule of a configuration.
pub(crate) fn exploration(cfg: &TrainConfig) -> Exploration {
    Exploration {
        warmup: cfg.td3.warmup,
        sigma: cfg.td3.exploration_noise,
        decay: cfg.td3.exploration_decay,
        decay_every: cfg.td3.exploration_decay_every,
        decades: cfg.td3.exploration_decades,
    }
}

/// Scores the deterministic policy every `eval.every` steps, for the serial and the
/// distributed learner alike: evaluates it (its front too, for pareto runs), logs the row
/// with the updates/s since the last one, and reports progress.
pub(crate) struct Scorer {
    eval_env: Box<dyn Env>,
    /// The true constraint band (evaluation never uses the training margin).
    true_band: BandConstraint,
    pareto: Option<&'static Problem>,
    window_start: Instant,
    window_updates: u64,
    pub last_eval: Evaluation,
    pub last_front: Option<ParetoEvaluation>,
}

impl Scorer {
    pub(crate) fn new(
        eval_env: Box<dyn Env>,
        spec: &EnvSpec,
        pareto: Option<&'static Problem>,
        last_eval: Evaluation,
    ) -> Self {
        Self {
            eval_env,
            true_band: spec.constraint,
            pareto,
            window_start: Instant::now(),
            window_updates: 0,
            last_eval,
            last_front: None,
        }
    }

    pub(crate) fn count_update(&mut self) {
        self.window_updates += 1;
    }

    /// Score at `step` if an evaluation is due (every `eval.every` steps, and at the end).
    pub(crate) fn maybe_score(
        &mut self,
        step: u64,
        cfg: &TrainConfig,
        agent: &mut dyn Agent,
        run: &mut RunDir,
        progress: &mut dyn Progress,
    ) -> Result<(), TrainError> {
        if !(step.is_multiple_of(cfg.eval.every) || step == cfg.steps) {
            return Ok(());
        }
        let policy = agent.policy().clone();
        let env = self.eval_env.as_mut();
        let mut eval = match self.pareto {
            Some(problem) => {
                let (eval, front) =
                    evaluate_pareto(env, &policy, agent, cfg, problem, &self.true_band)?;
                self.last_front = Some(front);
                eval
            }
            None => evaluate(env, &policy, agent, cfg, &self.true_band)?,
        };
        eval.step = step;
        eval.updates_per_s =
            self.window_updates as f64 / self.window_start.elapsed().as_secs_f64().max(1e-9);
        (self.window_start, self.window_updates) = (Instant::now(), 0);
        run.log(&eval)?;
        progress.on_eval(&eval, cfg.steps);
        self.last_eval = eval;
        Ok(())
    }
}

/// [`train_serial`] with checkpoints and resuming: a resumed run ends with the weights,
/// counters and files an uninterrupted run of the same configuration would have.
pub fn train_serial_with(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
    options: &SerialOptions,
) -> Result<Summary, TrainError> {
    serial(cfg, out, progress, options, None)
}

/// [`train_serial_with`], stopping on SIGINT/SIGTERM (`termination`): at the end of the
/// episode in progress (at once on CEBAF, whose episodes are one step), after writing a
/// checkpoint there when checkpoints are on; then [`TrainError::Interrupted`].
pub fn train_serial_interruptible(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
    options: &SerialOptions,
    termination: lcrl_proto::Termination,
) -> Result<Summary, TrainError> {
    serial(cfg, out, progress, options, Some(termination))
}

fn serial(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
    options: &SerialOptions,
    termination: Option<lcrl_proto::Termination>,
) -> Result<Summary, TrainError> {
    cfg.validate()?;
    let Setup {
        mut env,
        eval_env,
        spec,
        cebaf,
        policy_io,
    } = setup(cfg)?;
    let shape = agent_shape(&spec, cfg);
    let pareto = pareto_problem(cfg, &cebaf)?;
    let mut learner = Learner::new(cfg, &spec, &shape)?;

    let exploration = exploration(cfg);
    // Conditional agents: α drawn per episode from the actor's own stream.
    let mut actor = Actor::new(
        learner.agent().policy().clone(),
        exploration,
        seeds::stream(cfg.seed, seeds::ACTOR),
    )
    .with_preferences(shape.reward_dim);

    let resumed = match options.resume {
        true => Some(checkpoint::restore(
            out,
            cfg,
            &mut learner,
            Some(checkpoint::ActorParts {
                actor: &mut actor,
                env: env.as_mut(),
            }),
        )?),
        false => None,
    };
    let mut run = match &resumed {
        Some(r) => RunDir::reopen(out, cfg, r.step)?,
        None => RunDir::create(out, cfg)?,
    };
    let first_step = resumed.as_ref().map_or(1, |r| r.step + 1);
    let wall_before = resumed.as_ref().map_or(0.0, |r| r.wall_s);
    // Episodes the training env started: a resume replays as many resets.
    let mut episodes = resumed.as_ref().map_or(0, |r| r.episodes);
    let every = options.checkpoint_every;
    let mut next_checkpoint = match every {
        0 => u64::MAX,
        _ => (learner.updates() / every + 1) * every,
    };

    let started = Instant::now();
    let last_eval = resumed.and_then(|r| r.last_eval).unwrap_or_default();
    let mut scorer = Scorer::new(eval_env, &spec, pareto, last_eval);
    // A resume starts between episodes (its checkpoint was written at an episode's end).
    let mut episode_return = 0.0f64;
    for step in first_step..=cfg.steps {
        if !actor.in_episode() {
            episodes += 1;
        }
        let outcome = actor
            .step(env.as_mut(), &mut learner)
            .map_err(|e| match e {
                lcrl_actor::ActorError::Env(e) => TrainError::Env(e),
                lcrl_actor::ActorError::Policy(e) => TrainError::Nn(e),
                lcrl_actor::ActorError::Adder(e) => TrainError::Replay(e),
                // Serial mode sets no safety filter.
                lcrl_actor::ActorError::Safety(e) => {
                    TrainError::Agent(lcrl_agents::AgentError::Config(e.to_string()))
                }
            })?;
        // The rewards as the replay buffer holds them (f32), as distributed mode sums them.
        episode_return += outcome
            .reward
            .iter()
            .map(|&r| f64::from(r as f32))
            .sum::<f64>();
        if outcome.episode_done {
            run.diagnostics.episode_return(episode_return);
            episode_return = 0.0;
        }
        let at = crate::diagnostics::LoopState {
            step,
            explore_sigma: exploration.sigma_at(actor.steps()),
            replay_size: learner.replay().len(),
        };
        let learned = learner.step(step, |stats, agent| -> Result<(), TrainError> {
            scorer.count_update();
            run.diagnostics.update(stats, agent, at)?;
            Ok(())
        })?;
        if learned {
            actor.load_policy(learner.agent().policy().params())?;
        }
        scorer.maybe_score(step, cfg, learner.agent_mut(), &mut run, progress)?;
        // A stop waits for the episode's end, where the state can be checkpointed.
        let stopping = termination.is_some_and(|t| t.requested()) && !actor.in_episode();
        // Between episodes only: the env's generator is restored by replaying its resets.
        if every > 0
            && !actor.in_episode()
            && (learner.updates() >= next_checkpoint || step == cfg.steps || stopping)
        {
            let counters = checkpoint::Counters {
                step,
                episodes,
                wall_s: wall_before + started.elapsed().as_secs_f64(),
            };
            let view = checkpoint::CheckpointView {
                learner: &learner,
                actor: Some(&actor),
                distributed: None,
            };
            let evaluated = (scorer.last_eval.step > 0).then_some(&scorer.last_eval);
            let weights =
                checkpoint_bytes(learner.agent(), cfg, &policy_io, spec.table_hash, step)?;
            let state = checkpoint::state_bytes(cfg, counters, evaluated, view)?;
            checkpoint::write_files(
                out,
                &[
                    (checkpoint::WEIGHTS_FILE, weights.as_slice()),
                    (checkpoint::STATE_FILE, state.as_slice()),
                ],
            )?;
            next_checkpoint = (learner.updates() / every + 1) * every;
        }
        if stopping && step < cfg.steps {
            return Err(TrainError::Interrupted {
                step,
                checkpointed: every > 0,
            });
        }
    }
    progress.finish();
    finish_run(RunEnd {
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
        machine: None,
    })
}

/// The end of a run, serial or distributed: what [`finish_run`] needs.
pub(crate) struct RunEnd<'a> {
    pub cfg: &'a TrainConfig,
    pub run: &'a RunDir,
    pub agent: &'a dyn Agent,
    pub policy_io: &'a PolicyIo,
    pub table_hash: u64,
    pub cebaf: Option<&'a (&'static Problem, Linac)>,
    pub pareto: Option<&'static Problem>,
    pub last_front: Option<ParetoEvaluation>,
    pub last_eval: &'a Evaluation,
    pub started: Instant,
    /// Wall time of the run before a resume.
    pub wall_before: f64,
    /// The env-server's `(machine_steps, interlock_trips)` (distributed runs).
    pub machine: Option<(u64, u64)>,
}

/// Write the end-of-run files (fronts, equation, final weights, summary) and return the
/// summary.
pub(crate) fn finish_run(end: RunEnd<'_>) -> Result<Summary, TrainError> {
    let RunEnd {
        cfg,
        run,
        agent,
        policy_io,
        table_hash,
        cebaf,
        pareto,
        last_front,
        last_eval,
        started,
        wall_before,
        machine,
    } = end;
    let optimum = match cebaf {
        Some((problem, linac)) => Some(reference_optimum(problem, linac, 0)?),
        None => None,
    };
    let fronts: Option<(ParetoEvaluation, OptimumFront)> = match (cebaf, last_front) {
        (Some((problem, linac)), Some(front)) if pareto.is_some() => {
            let optimum_front = optimum_front(problem, linac, cfg.eval.optimum_front_points)?;
            run.write("front.csv", front.front_csv().as_bytes())?;
            run.write("optimum_front.csv", optimum_front.csv().as_bytes())?;
            Some((front, optimum_front))
        }
        _ => None,
    };
    let exact = match cebaf {
        Some((_, linac)) => {
            let (intercept, coefs) = linac.energy_equation();
            Some(ExactModel::linear(intercept, &coefs))
        }
        None if cfg.problem == pendulum::PROBLEM_NAME => {
            // The action space of every Pendulum environment (its spec's bounds).
            Some(crate::pendulum::exact_kinetic_energy(
                -pendulum::MAX_TORQUE,
                pendulum::MAX_TORQUE,
            ))
        }
        None => None,
    };
    let equation = agent.equation(exact.as_ref());
    match (
        &equation,
        agent.learned_equation("KE'", lcrl_agents::equation::DEFAULT_TAU),
    ) {
        (Some(report), _) => run.write("equation.txt", report.to_string().as_bytes())?,
        // No exact model to compare with: the learned equation alone.
        (None, Some(learned)) => run.write("equation.txt", format!("{learned}\n").as_bytes())?,
        (None, None) => {}
    }
    let mut summary = summarise(
        cfg,
        agent,
        last_eval,
        optimum.as_ref(),
        equation.as_ref(),
        started,
    );
    summary.wall_s += wall_before;
    summary.machine_steps = machine.map(|(steps, _)| steps);
    summary.interlock_trips = machine.map(|(_, trips)| trips);
    if let Some((front, optimum_front)) = &fronts {
        summary.nh = Some(front.nh);
        summary.optimum_nh = Some(optimum_front.nh);
    }
    let weights = checkpoint_bytes(agent, cfg, policy_io, table_hash, cfg.steps)?;
    run.write(crate::checkpoint::WEIGHTS_FILE, &weights)?;
    let json =
        serde_json::to_vec_pretty(&summary).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    run.write("summary.json", &json)?;
    Ok(summary)
}

/// Gaps of an evaluation to the reference optimum, in % ([`Summary`]'s `gap_*_pct`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gaps {
    /// Of the run's objective.
    pub objective: Option<f64>,
    pub heat: Option<f64>,
    pub trip: Option<f64>,
}

impl Gaps {
    pub fn new(cfg: &TrainConfig, eval: &Evaluation, optimum: Option<&ReferenceOptimum>) -> Self {
        // A pareto run's means span every preference: no single optimum to compare them with
        // (its NH beside the optimiser front's is the comparison).
        let optimum_gaps = optimum.filter(|_| cfg.objective != Objective::Vector);
        let heat = optimum_gaps.map(|o| pct(eval.heat, o.min_heat.heat));
        let trip = optimum_gaps.map(|o| pct(eval.trip, o.min_trip.trip));
        let objective = match cfg.objective {
            Objective::Heat => heat,
            Objective::Trip => trip,
            // The multi objective's cost 0.5 (Ĥ + T̂) is compared in the problem's box
            // units; the evaluation's reward is minus that cost.
            Objective::Multi => optimum.map(|o| pct(-eval.reward, multi_cost(cfg, &o.min_multi))),
            Objective::Vector | Objective::Reward => None,
        };
        Self {
            objective,
            heat,
            trip,
        }
    }
}

impl OptimumSummary {
    pub fn new(o: &ReferenceOptimum) -> Self {
        Self {
            min_heat: o.min_heat.heat,
            trip_at_min_heat: o.min_heat.trip,
            min_trip: o.min_trip.trip,
            heat_at_min_trip: o.min_trip.heat,
            multi_heat: o.min_multi.heat,
            multi_trip: o.min_multi.trip,
        }
    }
}

fn pct(value: f64, best: f64) -> f64 {
    100.0 * (value - best) / best.abs().max(1e-12)
}

fn summarise(
    cfg: &TrainConfig,
    agent: &dyn Agent,
    eval: &Evaluation,
    optimum: Option<&ReferenceOptimum>,
    equation: Option<&lcrl_agents::equation::EquationReport>,
    started: Instant,
) -> Summary {
    let gaps = Gaps::new(cfg, eval, optimum);
    Summary {
        problem: cfg.problem.clone(),
        agent: cfg.agent.name().to_string(),
        objective: objective_name(cfg.objective).to_string(),
        seed: cfg.seed,
        steps: cfg.steps,
        updates: agent.updates(),
        wall_s: started.elapsed().as_secs_f64(),
        converged: eval.converged(),
        final_eval: eval.clone(),
        gap_pct: gaps.objective,
        gap_heat_pct: gaps.heat,
        gap_trip_pct: gaps.trip,
        optimum: optimum.map(OptimumSummary::new),
        equation: equation.map(|r| EquationSummary {
            learned: r.learned_equation.clone(),
            exact: r.exact_equation.clone(),
            intercept_rel_error: r.intercept_rel_error,
            max_coef_rel_error: r.max_coef_rel_error,
            spurious: r.spurious.clone(),
        }),
        nh: None,
        optimum_nh: None,
        machine_steps: None,
        interlock_trips: None,
    }
}

/// `0.5 (Ĥ + T̂)` of a configuration: the multi objective's cost.
fn multi_cost(cfg: &TrainConfig, c: &lcrl_physics::optimum::Configuration) -> f64 {
    match Problem::by_name(&cfg.problem) {
        Ok(p) => 0.5 * (p.normalised_heat(c.heat) + p.normalised_trip(c.trip)),
        Err(_) => f64::NAN,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_agents::config::AgentKind;

    #[test]
    fn memory_need_counts_networks_workspaces_and_the_replay_buffer() {
        let cfg = TrainConfig::defaults("8d", AgentKind::Td3);
        let spec = setup(&cfg).expect("8d").spec;
        let need = memory_need(&cfg, &spec);
        // Actor 8 → 256 → 256 → 8 and two critics 16 → 256 → 256 → 1: 5 copies each.
        let (actor, critic) = (9 * 256 + 257 * 256 + 257 * 8, 17 * 256 + 257 * 256 + 257);
        assert_eq!(need.networks, 4.0 * 5.0 * f64::from(actor + 2 * critic));
        // 15,000 steps of rows s, a, r, s', done, three observables.
        assert_eq!(
            need.replay,
            4.0 * 15_000.0 * f64::from(8 + 8 + 1 + 8 + 1 + 3)
        );
        assert!(need.workspaces > 0.0);
        check_memory(&cfg, &spec, Some(need.total())).expect("fits exactly");
        check_memory(&cfg, &spec, None).expect("unknown: not refused");
        let e = check_memory(&cfg, &spec, Some(need.total() - 1.0))
            .expect_err("one byte short")
            .to_string();
        assert!(
            e.contains("td3.hidden [256, 256]") && e.contains("td3.batch_size 256"),
            "{e}"
        );
    }
}
