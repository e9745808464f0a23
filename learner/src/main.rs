//! `learner`: trains TD3, LC-TD3 or Sparse-LC-TD3 agents.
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
use lcrl_learner::checkpoint::CheckpointError;
use lcrl_learner::config::{AgentKind, LibraryFit, TrainConfig};
use lcrl_learner::distributed::DistributedError;
use lcrl_learner::train::{
    Evaluation, LogProgress, Progress, SerialOptions, Summary, TrainError,
    train_serial_interruptible,
};
use lcrl_physics::Objective;
use lcrl_physics::registry::{Choice, load_linac};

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
    /// Train an agent and write a run directory (config.toml, metrics.csv, summary.json,
    /// equation.txt for sparse agents, checkpoint.safetensors).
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
    /// Distributed mode: publish the policy every this many updates.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    publish_every: u64,
    /// Distributed mode: where the periodic evaluations (metrics.csv, the summary, the gap
    /// to the reference optimum) are scored [default: model; a resumed run keeps its
    /// checkpoint's choice]. env-server costs machine time: each evaluation (every
    /// eval.every steps and at the end) takes eval.configurations resets and one-step
    /// episodes on CEBAF (32 by default; eval.preferences with --objective pareto), and
    /// eval.episodes episodes of up to 200 steps on pendulum. Refused with --serial.
    #[arg(long, value_enum, value_name = "WHERE")]
    evaluate_on: Option<lcrl_learner::distributed::EvaluateOn>,
    /// Distributed mode: end with an error (exit status 1, naming the actors that are gone)
    /// after this many seconds without a live actor [default: wait without limit; the
    /// status line says since when it waits].
    #[arg(long, value_name = "SECONDS", requires = "run_id")]
    actor_wait_s: Option<f64>,
    /// Write a resumable checkpoint (state.bin: weights, optimiser state, replay buffer, RNG
    /// states, counters) every this many updates; 0 turns it off.
    #[arg(long, default_value_t = 0, value_name = "M")]
    checkpoint_every: u64,
    /// Continue the run in DIR from its last checkpoint (its config.toml is used; --steps may
    /// extend the run, other settings may not change).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "out"])]
    resume: Option<PathBuf>,
    /// Problem: 8d, 16d, 32d, north-linac (CEBAF) or pendulum.
    #[arg(long, default_value = "8d")]
    problem: String,
    /// Cavity table CSV to use instead of the shipped one (CEBAF problems).
    #[arg(long, value_name = "FILE")]
    table: Option<PathBuf>,
    /// Agent: td3, lc-td3 or sparse-lc-td3.
    #[arg(long, value_enum, default_value = "sparse-lc-td3")]
    agent: AgentKind,
    /// Objective: heat, trip or multi on CEBAF (default heat), or pareto for a conditional
    /// multi-objective policy scored by hypervolume; reward on pendulum.
    #[arg(long, value_parser = lcrl_learner::config::parse_objective)]
    objective: Option<Objective>,
    /// Environment steps (default 15000 on CEBAF, 20000 on pendulum).
    #[arg(long)]
    steps: Option<u64>,
    /// Seed of every random stream of the run.
    #[arg(long)]
    seed: Option<u64>,
    /// TOML file overriding any subset of the defaults (see `config.toml` of any run for
    /// every key); command-line flags override the file.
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
}

const TRAIN_EXIT_STATUS: &str = "\
Exit status:
  0    training ended and the run directory is complete
  1    a failure during training (env-server, iceoryx2, writing a checkpoint, a damaged
       state file; no live actor for --actor-wait-s)
  2    bad input: unknown problem, bad config, table or flags, a spec mismatch with the
       env-server, a checkpoint that cannot continue this run, a run that already has a
       learner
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
/// resume, a serial run's), when that is the failure: the user's choice of directory or
/// flags, so bad input (exit 2), in serial and distributed mode alike.
pub(crate) fn refused_resume(e: &TrainError) -> Option<String> {
    match e {
        TrainError::State(
            e @ (CheckpointError::ConfigMismatch { .. } | CheckpointError::Restore(_)),
        ) => Some(e.to_string()),
        _ => None,
    }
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

/// The command line's settings over `cfg`: all but the problem, the agent and `--steps`,
/// which a new run and a resumed one take differently.
fn apply_overrides(args: &TrainArgs, cfg: &mut TrainConfig) {
    if let Some(t) = &args.table {
        cfg.table = Some(t.clone());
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
}

/// The configuration to resume `dir` with (serial or distributed): the checkpoint's,
/// `--steps` extending it, and any other setting given on the command line laid over it,
/// so that the resume refuses a setting that differs from the checkpoint's (naming it)
/// instead of ignoring it. (`--problem` and `--agent` have defaults, so a given one cannot
/// be told from the default; the env-server's handshake catches another problem.)
pub(crate) fn resume_config(args: &TrainArgs, dir: &Path) -> anyhow::Result<TrainConfig> {
    let mut cfg = lcrl_learner::checkpoint::resume_config(dir, args.steps)
        .map_err(|e| BadInput(e.to_string()))?;
    apply_overrides(args, &mut cfg);
    cfg.validate().map_err(|e| BadInput(e.to_string()))?;
    Ok(cfg)
}

fn resolve(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| BadInput(format!("cannot read {}: {e}", path.display())))?;
            TrainConfig::from_toml_over_defaults(
                &text,
                &path.display().to_string(),
                &args.problem,
                args.agent,
            )
            .map_err(|e| BadInput(e.to_string()))?
        }
        None => TrainConfig::defaults(&args.problem, args.agent),
    };
    cfg.problem = args.problem.clone();
    cfg.agent = args.agent;
    if let Some(s) = args.steps {
        cfg.steps = s;
    }
    apply_overrides(args, &mut cfg);
    cfg.validate().map_err(|e| BadInput(e.to_string()))?;
    // Refuse an unknown problem or a bad table now, with exit status 2, not mid-run.
    if let Choice::Cebaf(problem) =
        Choice::by_name(&cfg.problem).map_err(|e| BadInput(e.to_string()))?
    {
        load_linac(problem, cfg.table.as_deref()).map_err(|e| BadInput(e.to_string()))?;
    }
    Ok(cfg)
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
            lcrl_learner::config::objective_name(cfg.objective),
            cfg.seed
        ))
    })
}

fn train(args: &TrainArgs) -> anyhow::Result<()> {
    if !args.serial {
        return distributed_cli::train(args);
    }
    if args.evaluate_on == Some(lcrl_learner::distributed::EvaluateOn::EnvServer) {
        return Err(BadInput(
            "--evaluate-on env-server needs a distributed run (--run-id ID): a serial run has \
             no env-server to evaluate on"
                .into(),
        )
        .into());
    }
    let (cfg, out) = match &args.resume {
        Some(dir) => (resume_config(args, dir)?, dir.clone()),
        None => {
            let cfg = resolve(args)?;
            let out = default_out(args, &cfg);
            (cfg, out)
        }
    };
    let options = SerialOptions {
        checkpoint_every: args.checkpoint_every,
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
                if options.resume
                    && let Some(why) = refused_resume(&e)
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

fn main() -> ExitCode {
    // Before anything is written (run directory, checkpoints, metrics, transport.json):
    // a run's files are its user's alone.
    lcrl_proto::restrict_new_files_to_owner();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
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
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("learner: {e:#}");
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
