//! `learner`: trains TD3, LC-TD3 or Sparse-LC-TD3 agents.
//!
//! The binary's side only (flags, exit statuses, progress output): training is
//! `lcrl-training`'s, sweeps and reports are `lcrl-experiments`'s.
//!
//! Exit status (every subcommand; `learner train --help` says the same):
//! - 0: success;
//! - 1: a failure during training (an env-server or iceoryx2 failure, a checkpoint that
//!   could not be written, a damaged state file, …);
//! - 2: bad input (unknown problem, bad config, table or flags, a spec mismatch with the
//!   env-server, a checkpoint that cannot continue this run);
//! - 130: interrupted by SIGINT or SIGTERM (`train`, serial and distributed), after writing
//!   a checkpoint when `--checkpoint-every` is on; stderr says "interrupted at step S" and
//!   whether a checkpoint was written. A second signal exits at once, also with 130.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use lcrl_agents::config::{AgentKind, LibraryFit};
use lcrl_physics::Objective;
use lcrl_physics::registry::Choice;
use lcrl_training::checkpoint::CheckpointError;
use lcrl_training::config::{ConfigError, DEFAULT_AGENT, DEFAULT_PROBLEM, TrainConfig};
use lcrl_training::distributed::DistributedError;
use lcrl_training::metrics::Evaluation;
use lcrl_training::run::{LogProgress, Progress, Summary, TrainError};
use lcrl_training::run_lock::RunLockError;
use lcrl_training::train::{SerialOptions, train_serial_interruptible};

mod distributed_cli;
mod experiments_cli;

#[derive(Debug, Parser)]
#[command(
    name = "learner",
    version,
    about = "lcrl learner: RL with learnable physics constraints"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train an agent and write a run directory (config.toml, metrics.csv, train.csv,
    /// tensorboard/, summary.json, equation.txt for sparse agents, checkpoint.safetensors).
    #[command(after_help = TRAIN_EXIT_STATUS)]
    Train(TrainArgs),
    /// Normalised hypervolume (NH) of heat,trip points in a CSV file; points outside the box
    /// are clipped to it (see --help).
    #[command(long_about = experiments_cli::HV_ABOUT)]
    Hv(experiments_cli::HvArgs),
    /// Run trials over problems × objectives × agents as separate processes, resumably, and
    /// write summary.md / summary.csv; or write a Slurm array script (--slurm).
    Sweep(experiments_cli::SweepArgs),
    /// Rebuild summary.md / summary.csv of a sweep directory from its trial directories.
    Summarize(experiments_cli::SummarizeArgs),
    /// Figures (PNG, SVG) and index.html for a run or sweep directory.
    Report(experiments_cli::ReportArgs),
    /// Score a run's policy again without training, on the model or an env-server; write
    /// evaluation.csv (per configuration) and evaluation.json (see --help).
    #[command(long_about = experiments_cli::EVALUATE_ABOUT)]
    Evaluate(experiments_cli::EvaluateArgs),
}

#[derive(Debug, Args)]
struct TrainArgs {
    /// Run environment, actor and learner in this one process (no IPC).
    #[arg(long)]
    serial: bool,
    /// Distributed mode: the run id (at most 16 of A-Z a-z 0-9 _ -) shared with the
    /// env-server and the actors.
    #[arg(long, conflicts_with = "serial")]
    run_id: Option<String>,
    /// Distributed mode: publish the policy after every transition; actors wait for it.
    #[arg(long, requires = "run_id")]
    lockstep: bool,
    /// Distributed mode: publish the policy every this many updates [default: 1; a resumed
    /// run keeps its checkpoint's].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    publish_every: Option<u64>,
    /// Distributed mode: where the periodic evaluations (metrics.csv, the summary, the gap
    /// to the reference optimum) are scored [default: model; a resumed run keeps its
    /// checkpoint's choice]. env-server costs machine time: each evaluation (every
    /// eval.every steps and at the end) takes eval.configurations resets and one-step
    /// episodes on CEBAF (32 by default; eval.preferences with --objective pareto), and
    /// eval.episodes episodes of up to 200 steps on pendulum. Refused with --serial.
    #[arg(long, value_enum, value_name = "WHERE")]
    evaluate_on: Option<lcrl_training::distributed::EvaluateOn>,
    /// Distributed mode: end with an error (exit status 1, naming the actors that are gone)
    /// after this many seconds without a live actor [default: wait without limit; the
    /// status line says since when it waits].
    #[arg(long, value_name = "SECONDS", requires = "run_id")]
    actor_wait_s: Option<f64>,
    /// Write a resumable checkpoint (state.bin: weights, optimiser state, replay buffer, RNG
    /// states, counters) every this many updates; 0 turns it off [default: 0; a resumed run
    /// keeps its checkpoint's unless given].
    #[arg(long, value_name = "M")]
    checkpoint_every: Option<u64>,
    /// Continue the run in DIR from its last checkpoint, with the checkpoint's configuration
    /// and options (--checkpoint-every, --publish-every, --lockstep); --steps may extend the
    /// run and --checkpoint-every change, any other setting given must equal the
    /// checkpoint's. A finished run resumed without --steps says so and exits 0.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "out"])]
    resume: Option<PathBuf>,
    /// Problem: 8d, 16d, 32d, north-linac (CEBAF) or pendulum [default: the config file's
    /// problem, or 8d].
    #[arg(long)]
    problem: Option<String>,
    /// Cavity table CSV to use instead of the shipped one (CEBAF problems).
    #[arg(long, value_name = "FILE")]
    table: Option<PathBuf>,
    /// Agent [default: the config file's agent, or sparse-lc-td3].
    #[arg(long, value_enum)]
    agent: Option<AgentKind>,
    /// Objective: heat, trip or multi on CEBAF (default heat), or pareto for a conditional
    /// multi-objective policy scored by hypervolume; reward on pendulum.
    #[arg(long, value_parser = lcrl_training::config::parse_objective)]
    objective: Option<Objective>,
    /// Environment steps (default 15000 on CEBAF, 20000 on pendulum).
    #[arg(long)]
    steps: Option<u64>,
    /// Seed of every random stream of the run.
    #[arg(long)]
    seed: Option<u64>,
    /// TOML file overriding any subset of the defaults (see `config.toml` of any run for
    /// every key, `problem` and `agent` included); command-line flags override the file.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Run directory (default runs/<problem>-<agent>-<objective>-s<seed>-<unix time>).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// β, the constraint's weight in the LC agents' actor objective.
    #[arg(long)]
    beta: Option<f32>,
    /// Training-only narrowing of the energy band on each side, MeV.
    #[arg(long)]
    margin: Option<f64>,
    /// Sparse-LC-TD3 library fit: gradient-descent (the paper's) or stlsq.
    #[arg(long, value_enum)]
    library_fit: Option<LibraryFit>,
    /// Pendulum: kinetic-energy bound T_max of the constraint.
    #[arg(long)]
    tmax: Option<f64>,
    /// Write no TensorBoard event files (RUN_DIR/tensorboard/; config key log.tensorboard);
    /// train.csv is written either way [default: written; a resumed run keeps its
    /// checkpoint's choice unless given].
    #[arg(long)]
    no_tensorboard: bool,
    /// Threads per update (config key td3.threads): 1, or 2 to step the twin critics (and
    /// the LC agents' surrogate) on two cores at once and split the other large products
    /// between them (1.4-1.7x faster with both cores idle, slower with the second busy); the
    /// results are the same bits either way [default: 1; a resumed run keeps its
    /// checkpoint's unless given].
    #[arg(long, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
}

/// `--threads`: 1 or 2, anything else refused naming it (clap exits with status 2).
fn parse_threads(text: &str) -> Result<usize, String> {
    match text.trim().parse::<usize>() {
        Ok(n @ 1..=2) => Ok(n),
        _ => Err(format!("{text:?}: an update runs on 1 or 2 threads")),
    }
}

const TRAIN_EXIT_STATUS: &str = "\
Exit status:
  0    training ended and the run directory is complete
  1    a failure during training (env-server, iceoryx2, writing a checkpoint, a damaged
       state file; no live actor for --actor-wait-s)
  2    bad input: unknown problem, bad config, table or flags, a run too large for the
       memory available, an --out that holds a run, a spec mismatch with the env-server,
       a run that already has a learner, a checkpoint that cannot continue this run
       (another configuration, another run's state.bin, a cavity table edited since)
  130  interrupted by SIGINT or SIGTERM (serial and distributed), after writing a
       checkpoint when --checkpoint-every is on (serial mode: at the end of the episode
       in progress); continue with --resume DIR. A second signal exits at once (130).";

/// Exit status of an interrupted training run.
const INTERRUPTED: u8 = 130;

/// Whether `e` is a training run stopped by SIGINT/SIGTERM.
fn interrupted(e: &anyhow::Error) -> bool {
    matches!(
        e.downcast_ref::<DistributedError>(),
        Some(DistributedError::Interrupted { .. })
    ) || matches!(
        e.downcast_ref::<TrainError>(),
        Some(TrainError::Interrupted { .. })
    )
}

/// Why a checkpoint cannot continue this run (another configuration, nothing left to
/// resume, a serial run's, another run's state file, an edited cavity table), when that is
/// the failure: the user's choice of directory or flags, so bad input (exit 2), in serial and
/// distributed mode alike.
pub(crate) fn refused_resume(e: &TrainError) -> Option<String> {
    match e {
        TrainError::State(
            e @ (CheckpointError::ConfigMismatch { .. }
            | CheckpointError::ForeignState { .. }
            | CheckpointError::Restore(_)),
        ) => Some(e.to_string()),
        TrainError::Config(e @ ConfigError::TableChanged { .. }) => Some(e.to_string()),
        e @ TrainError::RunLock(RunLockError::InUse { .. }) => Some(e.to_string()),
        _ => None,
    }
}

/// A run directory another learner holds ([`RunLockError::InUse`]): the user's choice of
/// directory, so bad input, for a new run as for a resume.
pub(crate) fn run_in_use(e: &TrainError) -> Option<String> {
    matches!(e, TrainError::RunLock(RunLockError::InUse { .. })).then(|| e.to_string())
}

/// A finished run's final evaluation: the first line of what `train` prints.
pub(crate) fn outcome(summary: &Summary) -> String {
    let e = &summary.final_eval;
    // Episodic problems (Pendulum) have no linac observables: their score is the return.
    let score = if e.heat.is_nan() && e.trip.is_nan() && e.energy.is_nan() {
        format!("mean return {:.1}", e.reward)
    } else {
        format!(
            "heat {:.3} W, trip {:.4} /h, energy {:.3} MeV",
            e.heat, e.trip, e.energy
        )
    };
    format!(
        "{} {} {}: {score}, in band {:.0}%, converged {}",
        summary.problem,
        summary.agent,
        summary.objective,
        100.0 * e.in_band,
        summary.converged,
    )
}

/// Marks errors that are the user's (exit status 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub(crate) struct BadInput(pub(crate) String);

/// A table path as given, made absolute against the working directory, so that the run's
/// config.toml names the same file from anywhere (a resume may start elsewhere).
fn absolute_table(path: &Path) -> anyhow::Result<PathBuf> {
    std::path::absolute(path)
        .map_err(|e| BadInput(format!("--table {}: {e}", path.display())).into())
}

/// The command line's settings over `cfg`: all but `--steps`, which a new run and a resumed
/// one take differently. A flag not given leaves `cfg` as it is, so on a resume only a flag
/// that was given can differ from the checkpoint's configuration.
fn apply_overrides(args: &TrainArgs, cfg: &mut TrainConfig) -> anyhow::Result<()> {
    if let Some(p) = &args.problem {
        cfg.problem = p.clone();
    }
    if let Some(a) = args.agent {
        cfg.agent = a;
    }
    if let Some(t) = &args.table {
        cfg.table = Some(absolute_table(t)?);
    }
    if let Some(o) = args.objective {
        cfg.objective = o;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    if let Some(b) = args.beta {
        cfg.constraint.beta = b;
    }
    if let Some(m) = args.margin {
        cfg.constraint.margin = m;
    }
    if let Some(f) = args.library_fit {
        cfg.constraint.library_fit = f;
    }
    if let Some(t) = args.tmax {
        cfg.constraint.tmax = t;
    }
    if let Some(every) = args.checkpoint_every {
        cfg.runtime.checkpoint_every = every;
    }
    if let Some(every) = args.publish_every {
        cfg.runtime.publish_every = every;
    }
    if args.lockstep {
        cfg.runtime.lockstep = true;
    }
    if args.no_tensorboard {
        cfg.log.tensorboard = false;
    }
    if let Some(n) = args.threads {
        cfg.td3.threads = n;
    }
    Ok(())
}

/// The configuration to resume `dir` with (serial or distributed): the checkpoint's,
/// `--steps` extending it, and any other setting given on the command line laid over it,
/// so that the resume refuses a setting that differs from the checkpoint's (naming it)
/// instead of ignoring it; and the checkpoint's options where none is given. All checked
/// here, before the run directory is touched. `None`: the run is finished and no `--steps`
/// extends it (said on stdout).
pub(crate) fn resume_config(args: &TrainArgs, dir: &Path) -> anyhow::Result<Option<TrainConfig>> {
    let bad = |e: &dyn std::fmt::Display| BadInput(e.to_string());
    let state = lcrl_training::checkpoint::read_state(dir).map_err(|e| bad(&e))?;
    let mut cfg =
        lcrl_training::checkpoint::state_config(&state, dir, args.steps).map_err(|e| bad(&e))?;
    apply_overrides(args, &mut cfg)?;
    let state_path = dir.join(lcrl_training::checkpoint::STATE_FILE);
    lcrl_training::checkpoint::check_config(&state, &cfg, &state_path).map_err(|e| bad(&e))?;
    cfg.validate().map_err(|e| bad(&e))?;
    cfg.check_table().map_err(|e| bad(&e))?;
    // Finished: the checkpoint is at the end, or the run wrote its summary for this length
    // (Pendulum's last checkpoint is at its last episode end, which may be before it).
    let summarised = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|text| serde_json::from_str::<Summary>(&text).ok())
        .is_some_and(|summary| summary.steps == cfg.steps);
    if state.step >= cfg.steps || summarised {
        if args.steps.is_none() || summarised {
            println!(
                "{}: the run is finished ({} steps); nothing to resume. Pass --steps N with N \
                 above {} to extend it.",
                dir.display(),
                cfg.steps,
                cfg.steps
            );
            return Ok(None);
        }
        return Err(BadInput(format!(
            "{}: the checkpoint is at step {} and --steps {} is not beyond it: nothing to \
             resume (pass more --steps to extend the run)",
            state_path.display(),
            state.step,
            cfg.steps
        ))
        .into());
    }
    drop(state);
    lcrl_training::run::preflight(&cfg).map_err(|e| bad(&e))?;
    Ok(Some(cfg))
}

/// The configuration of a new run: defaults < `--config FILE` < flags, with the problem and
/// the agent chosen the same way (a file's `problem = "16d"` trains 16d unless `--problem`
/// says otherwise), checked before anything is created (exit 2 for bad input).
fn resolve(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| BadInput(format!("cannot read {}: {e}", path.display())))?;
            TrainConfig::from_toml_file_text(
                &text,
                &path.display().to_string(),
                args.problem.as_deref(),
                args.agent,
            )
            .map_err(|e| BadInput(e.to_string()))?
        }
        None => TrainConfig::defaults(
            args.problem.as_deref().unwrap_or(DEFAULT_PROBLEM),
            args.agent.unwrap_or(DEFAULT_AGENT),
        ),
    };
    if let Some(s) = args.steps {
        cfg.steps = s;
    }
    apply_overrides(args, &mut cfg)?;
    // A table named in the config file is resolved against the working directory too.
    if let Some(t) = &cfg.table {
        cfg.table = Some(absolute_table(t)?);
    }
    cfg.validate().map_err(|e| BadInput(e.to_string()))?;
    // Refuse an unknown problem or a bad table now, with exit status 2, not mid-run.
    Choice::by_name(&cfg.problem).map_err(|e| BadInput(e.to_string()))?;
    cfg.table_hash = cfg
        .current_table_hash()
        .map_err(|e| BadInput(e.to_string()))?;
    // A new run, a new identity: also where the config file is another run's config.toml.
    cfg.run_id = Some(lcrl_training::config::new_run_id());
    lcrl_training::run::preflight(&cfg).map_err(|e| BadInput(e.to_string()))?;
    Ok(cfg)
}

/// Refuses, as bad input, an `--out` that already holds a run.
pub(crate) fn check_new_out(out: &Path) -> anyhow::Result<()> {
    lcrl_training::run::RunDir::check_new(out).map_err(|e| BadInput(e.to_string()).into())
}

/// A progress bar on a terminal.
struct BarProgress(indicatif::ProgressBar);

impl Progress for BarProgress {
    fn on_eval(&mut self, e: &Evaluation, _total: u64) {
        self.0.set_position(e.step);
        self.0.set_message(format!(
            "heat {:.3} trip {:.4} E {:.3} in-band {:.0}% {:.0} upd/s",
            e.heat,
            e.trip,
            e.energy,
            100.0 * e.in_band,
            e.updates_per_s
        ));
    }
    fn finish(&mut self) {
        self.0.finish();
    }
}

/// `runs/<problem>-<agent>-<objective>-s<seed>-<unix time>` unless `--out` names one.
fn default_out(args: &TrainArgs, cfg: &TrainConfig) -> PathBuf {
    args.out.clone().unwrap_or_else(|| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from("runs").join(format!(
            "{}-{}-{}-s{}-{t}",
            cfg.problem,
            cfg.agent.name(),
            lcrl_training::config::objective_name(cfg.objective),
            cfg.seed
        ))
    })
}

fn train(args: &TrainArgs) -> anyhow::Result<()> {
    if !args.serial {
        return distributed_cli::train(args);
    }
    if args.evaluate_on == Some(lcrl_training::distributed::EvaluateOn::EnvServer) {
        return Err(BadInput(
            "--evaluate-on env-server needs a distributed run (--run-id ID): a serial run has \
             no env-server to evaluate on"
                .into(),
        )
        .into());
    }
    if args.publish_every.is_some() {
        return Err(BadInput(
            "--publish-every needs a distributed run (--run-id ID): a serial run's actor takes \
             every update"
                .into(),
        )
        .into());
    }
    let (cfg, out) = match &args.resume {
        Some(dir) => match resume_config(args, dir)? {
            Some(cfg) => (cfg, dir.clone()),
            None => return Ok(()),
        },
        None => {
            let cfg = resolve(args)?;
            let out = default_out(args, &cfg);
            check_new_out(&out)?;
            (cfg, out)
        }
    };
    let options = SerialOptions {
        checkpoint_every: cfg.runtime.checkpoint_every,
        resume: args.resume.is_some(),
    };
    let mut progress: Box<dyn Progress> = if std::io::stderr().is_terminal() {
        let bar = indicatif::ProgressBar::new(cfg.steps);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        Box::new(BarProgress(bar))
    } else {
        Box::new(LogProgress)
    };
    let termination = lcrl_proto::Termination::install()?;
    let summary =
        match train_serial_interruptible(&cfg, &out, progress.as_mut(), &options, termination) {
            Ok(summary) => summary,
            Err(e) => {
                if let Some(why) =
                    run_in_use(&e).or_else(|| options.resume.then(|| refused_resume(&e)).flatten())
                {
                    return Err(BadInput(why).into());
                }
                return Err(e)
                    .with_context(|| format!("training {} on {}", cfg.agent.name(), cfg.problem));
            }
        };
    println!(
        "{}, gap {}",
        outcome(&summary),
        summary
            .gap_pct
            .map_or("n/a".to_string(), |g| format!("{g:.2}%"))
    );
    println!("results: {}", out.display());
    Ok(())
}

/// `e` and its causes, `: `-separated, each cause left out when the text so far already
/// says it (an error whose message includes its source would otherwise print it twice).
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let cause = cause.to_string();
        if text.is_empty() {
            text = cause;
        } else if !text.contains(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}

fn main() -> ExitCode {
    // Before anything is written (run directory, checkpoints, metrics, transport.json):
    // a run's files are its user's alone.
    lcrl_proto::restrict_new_files_to_owner();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        // Colours only on a terminal: a run directory's train.log is plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Train(args) => train(args),
        Command::Hv(args) => experiments_cli::hv(args),
        Command::Sweep(args) => experiments_cli::sweep(args),
        Command::Summarize(args) => experiments_cli::summarize(args),
        Command::Report(args) => experiments_cli::report(args),
        Command::Evaluate(args) => experiments_cli::evaluate(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("learner: {}", error_chain(&e));
            if e.downcast_ref::<BadInput>().is_some() {
                ExitCode::from(2)
            } else if interrupted(&e) {
                ExitCode::from(INTERRUPTED)
            } else {
                ExitCode::from(1)
            }
        }
    }
}
