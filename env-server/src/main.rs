//! The env-server process: CEBAF and Pendulum simulators behind the lcrl protocol, plus the
//! command-line tools for stepping an environment by hand and inspecting a problem.
//!
//! Exit status: 0 on success, 2 for usage errors and bad input (unknown problem, bad table
//! file, flags that do not apply), 1 for any other failure. Logs go to stderr (`RUST_LOG`,
//! default `warn`); stdout carries only the command's output.

mod inspect;
mod problems;
mod step_tool;

use std::io::{self, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};
use lcrl_physics::Objective;

use crate::problems::{EnvOptions, build_env, is_bad_input};

#[derive(Debug, Parser)]
#[command(name = "env-server", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Step an environment by hand: JSON commands on stdin, one JSON answer per line on stdout.
    #[command(after_long_help = STEP_PROTOCOL)]
    Step(StepArgs),
    /// Print the reference optimum of a CEBAF problem (minimum heat, minimum trip, the multi
    /// optimum and a heat–trip Pareto front) as JSON. It needs the analytic model, which a
    /// real machine does not give: it is the yardstick agent results are measured against.
    Optimum(OptimumArgs),
    /// Print a CEBAF problem's cavity table as CSV with the Jefferson Lab column names, or
    /// validate a table file and print it as read.
    Table(TableArgs),
    /// Serve reset and step of one problem over iceoryx2 to any number of actors, with
    /// machine protection ahead of the simulator; runs until SIGINT/SIGTERM.
    Serve(lcrl_env_server::serve::ServeArgs),
    /// Check a running env-server (ours or a lab's) against the protocol and print a
    /// checklist; exits 1 if a check fails.
    Conformance(lcrl_env_server::conformance::ConformanceArgs),
}

const STEP_PROTOCOL: &str = "\
Commands, one JSON object per line:
  {\"reset\": {}}                 new episode from the environment's generator
  {\"reset\": {\"seed\": 3}}        reseed, then reset (as Gymnasium's reset(seed=3))
  {\"reset\": {\"state\": [..]}}    start from a state: CEBAF normalised gradients, Pendulum [θ, θ̇]
  {\"action\": [..]}              apply an action
Answers: {\"obs\": [..]} to a reset; to an action {\"obs\", \"action\" (as applied, clipped),
\"reward\" (a number; a list for --objective vector), \"next_obs\", \"done\", \"terminated\",
\"truncated\", \"constraint\" (C(o), not included in reward), \"observables\"}.
A bad line gets {\"error\": \"line N: ...\"} and the tool goes on. An action before the first
reset is an error. Action and state arrays accept \"NaN\", \"inf\" and \"-inf\" to test the
environment's refusal of non-finite values. Blank lines are skipped.";

#[derive(Debug, Args)]
struct ProblemArgs {
    /// Problem to load: 8d, 16d, 32d, north-linac (CEBAF) or pendulum.
    #[arg(long, value_name = "NAME")]
    problem: String,
    /// Cavity table CSV to use instead of the shipped one (CEBAF only); it must have the
    /// problem's number of cavities.
    #[arg(long, value_name = "FILE")]
    table: Option<PathBuf>,
}

/// The problem of a subcommand that needs a cavity table (`optimum`, `table`): the help lists
/// only the problems it accepts.
#[derive(Debug, Args)]
struct CebafProblemArgs {
    /// CEBAF problem to load: 8d, 16d, 32d or north-linac.
    #[arg(long, value_name = "NAME")]
    problem: String,
    /// Cavity table CSV to use instead of the shipped one; it must have the problem's
    /// number of cavities.
    #[arg(long, value_name = "FILE")]
    table: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct StepArgs {
    #[command(flatten)]
    problem: ProblemArgs,
    /// Seed of the environment's generator, used by resets without a seed of their own.
    #[arg(long, value_name = "S", default_value_t = 0)]
    seed: u64,
    /// What the reward measures: heat, trip, multi or vector on CEBAF (default heat), reward
    /// on pendulum (its default and only one).
    #[arg(long, value_enum, value_name = "OBJECTIVE")]
    objective: Option<ObjectiveArg>,
    /// Pendulum only: the kinetic-energy bound T_max of the constraint, J (default 2).
    #[arg(long, value_name = "X", value_parser = positive_f64, allow_negative_numbers = true)]
    tmax: Option<f64>,
}

#[derive(Debug, Args)]
struct OptimumArgs {
    #[command(flatten)]
    problem: CebafProblemArgs,
    /// Number of weighted-sum points on the Pareto front (coinciding or dominated ones are
    /// dropped, so the front may hold fewer).
    #[arg(long, value_name = "N", default_value_t = 16,
          value_parser = clap::value_parser!(u32).range(1..=100_000))]
    front: u32,
}

#[derive(Debug, Args)]
struct TableArgs {
    #[command(flatten)]
    problem: CebafProblemArgs,
}

/// `--objective` values; the physics crate's `Objective` stays free of CLI concerns.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum ObjectiveArg {
    /// −Ĥ, the normalised heat load.
    Heat,
    /// −T̂, the normalised trip rate.
    Trip,
    /// −½(Ĥ + T̂).
    Multi,
    /// The list [−Ĥ, −T̂], for multi-objective agents.
    Vector,
    /// The environment's own reward (pendulum).
    Reward,
}

impl From<ObjectiveArg> for Objective {
    fn from(o: ObjectiveArg) -> Self {
        match o {
            ObjectiveArg::Heat => Objective::Heat,
            ObjectiveArg::Trip => Objective::Trip,
            ObjectiveArg::Multi => Objective::Multi,
            ObjectiveArg::Vector => Objective::Vector,
            ObjectiveArg::Reward => Objective::Reward,
        }
    }
}

fn positive_f64(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x > 0.0 => Ok(x),
        Ok(x) => Err(format!("must be positive, got {x}")),
        Err(e) => Err(e.to_string()),
    }
}

fn main() -> ExitCode {
    // Before anything is written: a run's files are its user's alone.
    lcrl_proto::restrict_new_files_to_owner();
    // clap prints its own usage errors and exits with status 2.
    let cli = Cli::parse();
    // The server's start, stop and counter summaries are info; the tools stay quiet.
    init_logging(if matches!(cli.command, Command::Serve(_)) {
        "info"
    } else {
        "warn"
    });
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("env-server: error: {error:#}");
            ExitCode::from(if is_bad_input(&error) { 2 } else { 1 })
        }
    }
}

fn init_logging(default_level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(io::stderr)
        // Colours only on a terminal: logs written to files are plain text.
        .with_ansi(io::IsTerminal::is_terminal(&io::stderr()))
        .init();
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Step(args) => step(args),
        Command::Optimum(args) => {
            let json = inspect::optimum_json(
                &args.problem.problem,
                args.problem.table.as_deref(),
                args.front as usize,
            )?;
            print(&format!("{json}\n"))
        }
        Command::Table(args) => print(&inspect::table_csv(
            &args.problem.problem,
            args.problem.table.as_deref(),
        )?),
        Command::Serve(args) => serve(&args),
        Command::Conformance(args) => conformance(&args),
    }
}

fn serve(args: &lcrl_env_server::serve::ServeArgs) -> anyhow::Result<()> {
    use lcrl_env_server::serve::ServeError;
    lcrl_env_server::serve::serve(args, None).map_err(|e| match e {
        ServeError::Ipc { .. } | ServeError::AlreadyServed { .. } => anyhow::Error::new(e),
        // Unknown problem, bad table, run id or protection setting: the user's to fix.
        other => anyhow::Error::new(problems::BadInput(other.to_string())),
    })
}

fn conformance(args: &lcrl_env_server::conformance::ConformanceArgs) -> anyhow::Result<()> {
    match lcrl_env_server::conformance::run(args) {
        Ok(true) => Ok(()),
        Ok(false) => Err(anyhow::anyhow!(
            "the env-server does not conform (see the checklist above)"
        )),
        Err(e) => Err(anyhow::anyhow!(e)),
    }
}

fn step(args: StepArgs) -> anyhow::Result<()> {
    let (mut env, objective) = build_env(&EnvOptions {
        problem: &args.problem.problem,
        table: args.problem.table.as_deref(),
        objective: args.objective.map(Objective::from),
        seed: args.seed,
        t_max: args.tmax,
    })?;
    tracing::info!(
        problem = %env.spec().problem,
        objective = objective.name(),
        seed = args.seed,
        "stepping tool ready"
    );
    step_tool::run(
        env.as_mut(),
        objective,
        io::stdin().lock(),
        io::stdout().lock(),
    )
    .context("stepping tool: reading stdin or writing stdout")
}

fn print(text: &str) -> anyhow::Result<()> {
    let mut out = io::stdout().lock();
    out.write_all(text.as_bytes())
        .and_then(|()| out.flush())
        .context("writing stdout")
}
