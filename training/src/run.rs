//! What every run shares, serial or distributed: its setup (environment, reference
//! optimum, policy I/O), its directory (metrics, logs, checkpoints), the progress line, and
//! the end of a run (final files and `summary.json`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use lcrl_actor::Exploration;
use lcrl_agents::equation::ExactModel;
use lcrl_agents::replay::ReplayError;
use lcrl_agents::surrogate::LibrarySurrogate;
use lcrl_agents::{Agent, preference_dim};
use lcrl_physics::optimum::{ReferenceOptimum, reference_optimum};
use lcrl_physics::pendulum;
use lcrl_physics::registry::{Choice, EnvOptions, build_env, load_linac};
use lcrl_physics::{Env, EnvSpec, Linac, Objective, Problem};
use serde::{Deserialize, Serialize};

use crate::config::{TrainConfig, objective_name, seeds};
use crate::memory::{available_memory, check_memory};
use crate::metrics::{Evaluation, FileError, keep_rows_up_to};
use crate::pareto::{OptimumFront, ParetoEvaluation, optimum_front};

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

/// The checks a run passes before it starts (those of [`TrainConfig::validate`] and of
/// [`setup`]: the problem, its table, the margin, the memory), for a command line to refuse
/// bad input before it creates or reopens anything.
pub fn preflight(cfg: &TrainConfig) -> Result<(), TrainError> {
    cfg.validate()?;
    setup(cfg).map(drop)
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
    if let Some(terms) = agent.library_surrogate().map(LibrarySurrogate::term_names) {
        let json =
            serde_json::to_string(&terms).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        meta.push(("library.terms".to_string(), json));
    }
    lcrl_nn::policy_file::write_tensors(&agent.tensors(), meta)
        .map_err(|e| TrainError::Checkpoint(e.to_string()))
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
    let library = agent.library_surrogate();
    let equation = library
        .zip(exact.as_ref())
        .and_then(|(library, exact)| library.equation(exact).ok());
    match (
        &equation,
        library.map(|l| l.learned_equation("KE'", lcrl_agents::equation::DEFAULT_TAU)),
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
