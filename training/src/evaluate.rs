//! `learner evaluate`: score a finished (or checkpointed) run's deterministic policy again,
//! without training, on the learner's model of the problem or on a running env-server.
//!
//! The run directory gives the configuration (`config.toml`: problem, objective, table,
//! evaluation settings) and the policy (`checkpoint.safetensors`, read through its policy
//! card; a checkpoint written before cards existed is read with the configuration's layout).
//! The scoring is the training loop's own ([`crate::scoring::score`],
//! [`crate::scoring::score_pareto`]), so with the run's evaluation seed and count it gives the
//! numbers of the run's final evaluation. Writes `evaluation.csv` (one row per
//! configuration, preference or episode) and `evaluation.json` (the means, the reference
//! optimum and the gap, in `summary.json`'s terms).

use std::path::{Path, PathBuf};
use std::time::Duration;

use lcrl_actor::remote::RemoteEnv;
use lcrl_nn::{Activation, Mlp, PolicyCard, PolicyFile, PolicyFileError, TensorFile};
use lcrl_physics::optimum::reference_optimum;
use lcrl_physics::registry::{Choice, EnvOptions, build_env, load_linac};
use lcrl_physics::{BandConstraint, Env, EnvSpec, Linac, Problem};
use lcrl_proto::RunId;
use serde::{Deserialize, Serialize};

use crate::config::{TrainConfig, objective_name};
use crate::distributed::{DistributedError, DistributedOptions, EvaluateOn};
use crate::metrics::Evaluation;
use crate::pareto::{ParetoEvaluation, optimum_front};
use crate::run::{Gaps, OptimumSummary, PolicyIo, TrainError, pareto_problem};
use crate::scoring::{EvalRow, score, score_pareto};
use lcrl_agents::preference_dim;

/// The actor id under which `learner evaluate` steps an env-server: a machine of its own,
/// apart from the actors' (numbered from 0) and from a training learner's evaluations
/// ([`crate::distributed::EVALUATION_ACTOR_ID`]), so that scoring a policy while a run
/// trains on the same server disturbs neither.
pub const EVALUATE_ACTOR_ID: u64 = u64::MAX - 2;

/// The files `learner evaluate` writes.
pub const CSV_FILE: &str = "evaluation.csv";
pub const JSON_FILE: &str = "evaluation.json";

#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    /// The user's input: not a run directory, a missing or foreign file, a table that is
    /// not the checkpoint's, a bad flag, an env-server of another problem.
    #[error("{0}")]
    BadInput(String),
    #[error(transparent)]
    Train(#[from] TrainError),
    /// The env-server failed while serving the evaluation.
    #[error("evaluation on env-server {problem} of run {run} failed: {cause}")]
    Served {
        problem: String,
        run: String,
        cause: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl EvaluateError {
    /// Whether this is bad input (the command's exit status 2).
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::BadInput(_))
    }
}

fn bad(e: impl std::fmt::Display) -> EvaluateError {
    EvaluateError::BadInput(e.to_string())
}

/// Where the policy is scored.
#[derive(Debug, Clone)]
pub enum Target {
    /// The learner's model of the problem, built from the run's configuration.
    Model,
    /// A running env-server of run `run`; `timeout` bounds the wait for it and each round
    /// trip.
    EnvServer { run: RunId, timeout: Duration },
}

impl Target {
    fn on(&self) -> EvaluateOn {
        match self {
            Self::Model => EvaluateOn::Model,
            Self::EnvServer { .. } => EvaluateOn::EnvServer,
        }
    }
}

/// What the command line may change of the run's evaluation settings.
#[derive(Debug, Clone, Default)]
pub struct EvaluateOptions {
    /// A cavity table instead of the configuration's; its hash must be the checkpoint's.
    pub table: Option<PathBuf>,
    /// `eval.configurations` (CEBAF) or `eval.episodes` (Pendulum).
    pub configurations: Option<usize>,
    /// `eval.seed`: the first start state's seed.
    pub seed: Option<u64>,
    /// `eval.preferences` (pareto runs).
    pub preferences: Option<usize>,
    /// Directory of the output files (default `RUN_DIR/evaluation`).
    pub out: Option<PathBuf>,
}

/// `evaluation.json`: the evaluation's means in `summary.json`'s terms, and what was
/// scored where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationSummary {
    pub problem: String,
    pub agent: String,
    pub objective: String,
    /// The run's (training) seed.
    pub seed: u64,
    /// The checkpoint's step, when its metadata says.
    pub step: Option<u64>,
    /// `model` or `env-server`.
    pub evaluated_on: String,
    /// The env-server's run id (`env-server` only).
    pub run_id: Option<String>,
    /// `card` when the layout came from the checkpoint's policy card, `config` when the
    /// checkpoint has none and the run's configuration gave it.
    pub policy_from: String,
    /// Seed of the first start state (`eval.seed`); row k is reset with `eval_seed + k`.
    pub eval_seed: u64,
    /// Rows of `evaluation.csv`: configurations (CEBAF), preferences (pareto runs) or
    /// episodes (Pendulum).
    pub configurations: usize,
    /// Mean reward (pareto: of `α · r`; Pendulum: mean return).
    pub reward: f64,
    /// Means over the configurations (CEBAF only).
    pub heat: Option<f64>,
    pub trip: Option<f64>,
    pub energy: Option<f64>,
    /// Fraction of configurations (Pendulum: steps) inside the true constraint band.
    pub in_band: f64,
    pub converged: bool,
    /// Gaps to the reference optimum in % (single-objective CEBAF runs).
    pub gap_pct: Option<f64>,
    pub gap_heat_pct: Option<f64>,
    pub gap_trip_pct: Option<f64>,
    pub optimum: Option<OptimumSummary>,
    /// Pareto runs: NH of the policy's in-band front and of the reference optimiser's.
    pub nh: Option<f64>,
    pub optimum_nh: Option<f64>,
}

/// A finished evaluation: the summary and where its files are.
#[derive(Debug, Clone)]
pub struct Evaluated {
    pub summary: EvaluationSummary,
    pub out: PathBuf,
    /// Each row of `evaluation.csv` in brief, for a table on stdout.
    pub rows: Vec<RowView>,
}

/// One row's headline numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct RowView {
    pub seed: u64,
    /// The preference `α_heat` (pareto runs).
    pub alpha_heat: Option<f64>,
    pub reward: f64,
    pub energy: f64,
    pub heat: f64,
    pub trip: f64,
    pub in_band: f64,
}

/// The run's configuration with the command line's changes, checked.
fn run_config(dir: &Path, options: &EvaluateOptions) -> Result<TrainConfig, EvaluateError> {
    if !dir.is_dir() {
        let what = if dir.exists() {
            "not a directory"
        } else {
            "no such directory"
        };
        return Err(bad(format!(
            "{}: {what} (expected a run directory holding config.toml and \
             checkpoint.safetensors)",
            dir.display()
        )));
    }
    let path = dir.join("config.toml");
    if !path.is_file() {
        return Err(bad(format!(
            "{}: not a run directory: no config.toml",
            dir.display()
        )));
    }
    let text = std::fs::read_to_string(&path)
        .map_err(|e| bad(format!("cannot read {}: {e}", path.display())))?;
    let mut cfg = TrainConfig::from_toml_file_text(&text, &path.display().to_string(), None, None)
        .map_err(bad)?;
    let checkpoint = dir.join(crate::checkpoint::WEIGHTS_FILE);
    if !checkpoint.is_file() {
        return Err(bad(format!(
            "{}: no checkpoint.safetensors (the run has not written its policy yet: it ends \
             with one, and --checkpoint-every writes one on the way)",
            dir.display()
        )));
    }
    match &options.table {
        Some(table) => {
            let table = std::path::absolute(table)
                .map_err(|e| bad(format!("--table {}: {e}", table.display())))?;
            // Checked against the checkpoint's own hash instead (`check_checkpoint`).
            cfg.table = Some(table);
            cfg.table_hash = None;
        }
        None => cfg.check_table().map_err(bad)?,
    }
    if let Some(n) = options.configurations {
        if n == 0 {
            return Err(bad("--configurations must be at least 1"));
        }
        cfg.eval.configurations = n;
        cfg.eval.episodes = n;
    }
    if let Some(s) = options.seed {
        cfg.eval.seed = s;
    }
    if let Some(k) = options.preferences {
        if k == 0 {
            return Err(bad("--preferences must be at least 1"));
        }
        cfg.eval.preferences = k;
    }
    cfg.validate().map_err(bad)?;
    Ok(cfg)
}

/// The model of the run's problem: its evaluation environment, and for CEBAF its linac.
struct Model {
    env: Box<dyn Env>,
    spec: EnvSpec,
    cebaf: Option<(&'static Problem, Linac)>,
    io: PolicyIo,
}

fn model(cfg: &TrainConfig, table_flag: bool) -> Result<Model, EvaluateError> {
    // A table given on the command line is named as such in errors.
    let table_error = |e: &dyn std::fmt::Display| match (table_flag, &cfg.table) {
        (true, Some(t)) => bad(format!("--table {}: {e}", t.display())),
        _ => bad(e),
    };
    let choice = Choice::by_name(&cfg.problem).map_err(bad)?;
    let (env, _) = build_env(&EnvOptions {
        problem: &cfg.problem,
        table: cfg.table.as_deref(),
        objective: Some(cfg.objective),
        seed: cfg.eval.seed,
        t_max: matches!(choice, Choice::Pendulum).then_some(cfg.constraint.tmax),
    })
    .map_err(|e| table_error(&e))?;
    let spec = env.spec().clone();
    let cebaf = match choice {
        Choice::Cebaf(problem) => Some((
            problem,
            load_linac(problem, cfg.table.as_deref()).map_err(|e| table_error(&e))?,
        )),
        Choice::Pendulum => None,
    };
    let io = PolicyIo::new(
        &spec,
        cebaf.as_ref().map(|(_, linac)| linac),
        &spec.objective_names[..preference_dim(spec.objective_names.len())],
    );
    Ok(Model {
        env,
        spec,
        cebaf,
        io,
    })
}

/// The policy to score, with the card that names its inputs and outputs and scales them.
struct Policy {
    policy: Mlp,
    card: PolicyCard,
    from_card: bool,
    step: Option<u64>,
}

/// Reads the checkpoint and checks it is this run's: its problem, and its table's hash
/// against the table the model was built from.
fn read_policy(
    path: &Path,
    cfg: &TrainConfig,
    m: &Model,
    table_flag: bool,
) -> Result<Policy, EvaluateError> {
    let file = TensorFile::read(path).map_err(bad)?;
    let meta = |key: &str| file.metadata.get(key).map(String::as_str);
    // Another run's checkpoint copied in (or a config.toml edited since).
    for (key, ours) in [
        ("problem", cfg.problem.as_str()),
        ("agent", cfg.agent.name()),
        ("objective", objective_name(cfg.objective)),
    ] {
        if let Some(theirs) = meta(key)
            && theirs != ours
        {
            return Err(bad(format!(
                "{}: a policy of {key} {theirs}, but the run's config.toml says {ours}",
                path.display()
            )));
        }
    }
    let ours = format!("{:016x}", m.spec.table_hash);
    if let Some(theirs) = meta("table_hash")
        && theirs != ours
    {
        let table = match &cfg.table {
            Some(t) if table_flag => format!("--table {}", t.display()),
            Some(t) => format!("the run's table {}", t.display()),
            None => format!("the shipped {} table", cfg.problem),
        };
        return Err(bad(format!(
            "{table}: its hash {ours} differs from the checkpoint's table hash {theirs}: the \
             policy was trained on another cavity table (give that one with --table)"
        )));
    }
    let (policy, card, from_card) = match PolicyFile::from_tensors(&file) {
        Ok(pf) => (pf.policy, pf.card, true),
        Err(PolicyFileError::NoCard { .. }) => {
            let policy = file.mlp("actor", Activation::Tanh).map_err(bad)?;
            let io = &m.io;
            let card = PolicyCard::new(
                "actor",
                &policy,
                io.inputs.clone(),
                io.outputs.clone(),
                io.low.clone(),
                io.high.clone(),
                io.units,
            )
            .map_err(|e| {
                bad(format!(
                    "{}: the policy's shape is not the run's problem's: {e}",
                    path.display()
                ))
            })?;
            (policy, card, false)
        }
        Err(e) => return Err(bad(e)),
    };
    let layout = policy.layout();
    let inputs = m.spec.obs_dim + preference_dim(m.spec.objective_names.len());
    if layout.input_dim() != inputs || layout.output_dim() != m.spec.action_dim {
        return Err(bad(format!(
            "{}: the policy reads {} values and writes {}; {} {} needs {inputs} and {}",
            path.display(),
            layout.input_dim(),
            layout.output_dim(),
            cfg.problem,
            objective_name(cfg.objective),
            m.spec.action_dim
        )));
    }
    let step = meta("step").and_then(|s| s.parse().ok());
    Ok(Policy {
        policy,
        card,
        from_card,
        step,
    })
}

/// The evaluation's rows, whichever kind of run.
enum Rows {
    Plain(Vec<EvalRow>),
    Pareto(ParetoEvaluation),
}

/// Scores the policy on `env` (the model's, or an env-server's machine).
fn score_on(
    env: &mut dyn Env,
    policy: &Mlp,
    cfg: &TrainConfig,
    band: BandConstraint,
    pareto: Option<&'static Problem>,
) -> Result<(Evaluation, Rows), TrainError> {
    match pareto {
        Some(problem) => {
            let (eval, front) = score_pareto(env, policy, cfg, problem, &band)?;
            Ok((eval, Rows::Pareto(front)))
        }
        None => {
            let scored = score(env, policy, cfg, &band)?;
            Ok((scored.eval, Rows::Plain(scored.rows)))
        }
    }
}

/// Scores on a running env-server, on a machine of [`EVALUATE_ACTOR_ID`], after the
/// learner's handshake: a server of another problem, objective or table is refused.
fn score_served(
    run: &RunId,
    timeout: Duration,
    policy: &Mlp,
    cfg: &TrainConfig,
    m: &Model,
    pareto: Option<&'static Problem>,
) -> Result<(Evaluation, Rows), EvaluateError> {
    let result = score_served_inner(run, timeout, policy, cfg, m, pareto);
    RemoteEnv::disconnect();
    // Every node of this process is gone by now: leave no file of the run behind where
    // this process was its last.
    let _ = run.release();
    result
}

fn score_served_inner(
    run: &RunId,
    timeout: Duration,
    policy: &Mlp,
    cfg: &TrainConfig,
    m: &Model,
    pareto: Option<&'static Problem>,
) -> Result<(Evaluation, Rows), EvaluateError> {
    let failed = |cause: String| EvaluateError::Served {
        problem: cfg.problem.clone(),
        run: run.to_string(),
        cause,
    };
    let options = DistributedOptions {
        timeout,
        ..DistributedOptions::new(run.clone())
    };
    // `learner evaluate` leaves SIGINT/SIGTERM to their default: they end it at once.
    match crate::distributed::handshake(&options, cfg, &m.spec, None) {
        Ok(()) => {}
        Err(DistributedError::Mismatch(why)) => return Err(bad(why)),
        Err(e) => return Err(failed(e.to_string())),
    }
    let mut remote =
        RemoteEnv::connect(run, &cfg.problem, EVALUATE_ACTOR_ID, timeout, cfg.eval.seed)
            .map_err(|e| failed(e.to_string()))?;
    // A failed reset or step carries the connection's own error: the server's failure.
    score_on(&mut remote, policy, cfg, m.spec.constraint, pareto).map_err(|e| {
        match crate::distributed::client_cause(e) {
            Ok(cause) => failed(cause.to_string()),
            Err(e) => EvaluateError::Train(e),
        }
    })
}

/// A CSV writer's error, as this module's.
fn csv_err(path: &Path) -> impl Fn(csv::Error) -> EvaluateError + '_ {
    move |e| EvaluateError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    }
}

/// `evaluation.csv`: one row per configuration (CEBAF: the start state as the policy reads
/// it, the setting in physical units per output, the observables), per preference (pareto:
/// the policy's inputs include α) or per episode (Pendulum: its start state and return).
/// Numbers are written in their shortest round-trip form.
fn write_csv(
    path: &Path,
    card: &PolicyCard,
    rows: &Rows,
    eval_seed: u64,
) -> Result<(), EvaluateError> {
    let err = csv_err(path);
    let mut w = csv::Writer::from_path(path).map_err(&err)?;
    let mut header: Vec<String> = vec!["index".into(), "seed".into()];
    header.extend(card.inputs.iter().cloned());
    let mut physical = Vec::new();
    match rows {
        Rows::Plain(rows) if rows.iter().any(|r| r.action.is_empty()) => {
            header.extend(["return", "steps", "in_band_fraction"].map(String::from));
            w.write_record(&header).map_err(&err)?;
            for (i, r) in rows.iter().enumerate() {
                let mut rec = vec![i.to_string(), r.seed.to_string()];
                rec.extend(r.state.iter().map(f32::to_string));
                rec.push(r.reward.to_string());
                rec.push(r.steps.to_string());
                rec.push((r.in_band_steps as f64 / r.steps.max(1) as f64).to_string());
                w.write_record(&rec).map_err(&err)?;
            }
        }
        Rows::Plain(rows) => {
            header.extend(card.outputs.iter().cloned());
            header.extend(["reward", "energy", "heat", "trip", "in_band"].map(String::from));
            w.write_record(&header).map_err(&err)?;
            for (i, r) in rows.iter().enumerate() {
                card.to_physical(&r.action, &mut physical);
                let mut rec = vec![i.to_string(), r.seed.to_string()];
                rec.extend(r.state.iter().map(f32::to_string));
                rec.extend(physical.iter().map(f64::to_string));
                rec.extend([r.reward, r.energy, r.heat, r.trip].map(|x| x.to_string()));
                rec.push(r.in_band_steps.to_string());
                w.write_record(&rec).map_err(&err)?;
            }
        }
        Rows::Pareto(front) => {
            header.extend(card.outputs.iter().cloned());
            header.extend(
                ["reward", "energy", "heat", "trip", "in_band", "on_front"].map(String::from),
            );
            w.write_record(&header).map_err(&err)?;
            let sd = front.states.len() / front.points.len().max(1);
            let ad = front.actions.len() / front.points.len().max(1);
            for (k, p) in front.points.iter().enumerate() {
                // The preference as the policy read it (evaluate_front's f32 α).
                let alpha = [p.u as f32, (1.0 - p.u) as f32];
                card.to_physical(&front.actions[k * ad..(k + 1) * ad], &mut physical);
                let seed = eval_seed.wrapping_add(k as u64);
                let mut rec = vec![k.to_string(), seed.to_string()];
                rec.extend(
                    front.states[k * sd..(k + 1) * sd]
                        .iter()
                        .map(f32::to_string),
                );
                rec.extend(alpha.iter().map(f32::to_string));
                rec.extend(physical.iter().map(f64::to_string));
                rec.extend([p.scalarised_reward, p.energy, p.heat, p.trip].map(|x| x.to_string()));
                rec.push(u8::from(p.in_band).to_string());
                rec.push(u8::from(front.on_front(p)).to_string());
                w.write_record(&rec).map_err(&err)?;
            }
        }
    }
    w.flush().map_err(|source| EvaluateError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Scores the policy of run directory `dir` on `target` and writes `evaluation.csv` and
/// `evaluation.json` (see the module docs).
pub fn evaluate_run(
    dir: &Path,
    target: &Target,
    options: &EvaluateOptions,
) -> Result<Evaluated, EvaluateError> {
    let cfg = run_config(dir, options)?;
    let table_flag = options.table.is_some();
    let mut m = model(&cfg, table_flag)?;
    let policy = read_policy(
        &dir.join(crate::checkpoint::WEIGHTS_FILE),
        &cfg,
        &m,
        table_flag,
    )?;
    let pareto = pareto_problem(&cfg, &m.cebaf).map_err(bad)?;
    // The true band: evaluations never use the training margin.
    let band = m.spec.constraint;
    let (eval, rows) = match target {
        Target::Model => score_on(m.env.as_mut(), &policy.policy, &cfg, band, pareto)?,
        Target::EnvServer { run, timeout } => {
            score_served(run, *timeout, &policy.policy, &cfg, &m, pareto)?
        }
    };
    // The yardsticks come from the model, wherever the policy was scored.
    let optimum = match &m.cebaf {
        Some((problem, linac)) => {
            Some(reference_optimum(problem, linac, 0).map_err(TrainError::from)?)
        }
        None => None,
    };
    let optimum_nh = match (&m.cebaf, pareto) {
        (Some((problem, linac)), Some(_)) => Some(
            optimum_front(problem, linac, cfg.eval.optimum_front_points)
                .map_err(TrainError::from)?
                .nh,
        ),
        _ => None,
    };
    let gaps = Gaps::new(&cfg, &eval, optimum.as_ref());
    let finite = |x: f64| x.is_finite().then_some(x);
    let (views, count) = match &rows {
        Rows::Plain(rows) => (
            rows.iter()
                .map(|r| RowView {
                    seed: r.seed,
                    alpha_heat: None,
                    reward: r.reward,
                    energy: r.energy,
                    heat: r.heat,
                    trip: r.trip,
                    in_band: r.in_band_steps as f64 / r.steps.max(1) as f64,
                })
                .collect::<Vec<_>>(),
            rows.len(),
        ),
        Rows::Pareto(front) => (
            front
                .points
                .iter()
                .enumerate()
                .map(|(k, p)| RowView {
                    seed: cfg.eval.seed.wrapping_add(k as u64),
                    alpha_heat: Some(p.u),
                    reward: p.scalarised_reward,
                    energy: p.energy,
                    heat: p.heat,
                    trip: p.trip,
                    in_band: f64::from(u8::from(p.in_band)),
                })
                .collect(),
            front.points.len(),
        ),
    };
    let run_id = match target {
        Target::Model => None,
        Target::EnvServer { run, .. } => Some(run.to_string()),
    };
    let summary = EvaluationSummary {
        problem: cfg.problem.clone(),
        agent: cfg.agent.name().to_string(),
        objective: objective_name(cfg.objective).to_string(),
        seed: cfg.seed,
        step: policy.step,
        evaluated_on: target.on().name().to_string(),
        run_id,
        policy_from: if policy.from_card { "card" } else { "config" }.to_string(),
        eval_seed: cfg.eval.seed,
        configurations: count,
        reward: eval.reward,
        heat: finite(eval.heat),
        trip: finite(eval.trip),
        energy: finite(eval.energy),
        in_band: eval.in_band,
        converged: eval.converged(),
        gap_pct: gaps.objective,
        gap_heat_pct: gaps.heat,
        gap_trip_pct: gaps.trip,
        optimum: optimum.as_ref().map(OptimumSummary::new),
        nh: eval.nh,
        optimum_nh,
    };
    let out = options
        .out
        .clone()
        .unwrap_or_else(|| dir.join("evaluation"));
    std::fs::create_dir_all(&out).map_err(|source| EvaluateError::Io {
        path: out.clone(),
        source,
    })?;
    write_csv(&out.join(CSV_FILE), &policy.card, &rows, cfg.eval.seed)?;
    let json_path = out.join(JSON_FILE);
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| EvaluateError::Io {
        path: json_path.clone(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&json_path, json).map_err(|source| EvaluateError::Io {
        path: json_path.clone(),
        source,
    })?;
    Ok(Evaluated {
        summary,
        out,
        rows: views,
    })
}
