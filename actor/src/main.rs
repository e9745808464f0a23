//! The actor process (distributed mode): joins a run, waits for the learner's policy, steps
//! its env-server with exploration noise and publishes every transition to the learner.
//!
//! Supervision (signals, the policy subscription, a status line) runs on a tokio runtime
//! on the main thread; the step loop on a thread of its own ([`lcrl_actor::process`]).
//!
//! When its env-server is lost (killed, not answering within `--timeout-s`), the actor
//! publishes nothing for the interrupted step, keeps its policy current and waits for a
//! server to publish the spec again (by default without limit, see `--env-wait-s`); a
//! restarted server with the same spec gets a fresh episode and the transitions' sequence
//! numbers simply continue.
//!
//! Each start of the process is an incarnation of its own, carried in every transition: an
//! actor restarted under the same `--actor-id` (after kill -9, say) counts its sequence
//! numbers from 1 again, and the learner counts a restart, not duplicates. A signal that
//! interrupts a blocked transition send (SIGSTOP/SIGCONT, Ctrl-Z and `fg`) only delays it:
//! the transition is kept and sent again.
//!
//! Before its first transition the actor registers with the learner (its id, incarnation
//! and pid) for the token its transitions carry; an id a live actor of the run holds is
//! refused. A request the env-server refuses (machine protection, a watchdog restore)
//! costs the episode: the actor resets and carries on, up to `--max-consecutive-refusals`
//! refusals in a row.
//!
//! Exit status:
//! - 0: the learner published its final policy (also while the env-server was gone), or
//!   SIGINT/SIGTERM arrived;
//! - 1: no learner policy or no env-server within `--timeout-s` at start, no learner
//!   answering the registration, the env-server lost and not back within `--env-wait-s`
//!   (at once with `--env-wait-s 0`), `--max-consecutive-refusals` requests in a row
//!   refused by the env-server (one refusal only resets the episode), or another failure
//!   (iceoryx2);
//! - 2: a mismatch (policy layout, env spec, also of a restarted env-server; protocol
//!   version), an actor id a live actor of the run holds already (the learner refuses its
//!   registration), or bad input.
//!
//! With `--policy RUN_DIR` the actor runs that run's trained policy instead, deterministic
//! and without a learner ([`lcrl_actor::frozen`]): exit status 0 when its episodes (or a
//! signal) ended it with every request applied, 3 when it ended but the env-server refused
//! some (each shown and logged with the server's reason), 1 and 2 as above (2 also for a
//! checkpoint whose problem, table, sizes or card do not fit).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use lcrl_actor::frozen::{self, FrozenOptions};
use lcrl_actor::process::{self, ActorOptions};
use lcrl_actor::remote::RemoteError;
use lcrl_proto::{RunId, Termination};

/// lcrl actor: steps an env-server with a copy of the policy and publishes transitions.
#[derive(Debug, Parser)]
#[command(name = "actor", version, about)]
struct Cli {
    /// Run id of the learner and env-server to join.
    #[arg(long)]
    run_id: String,
    /// Problem served by the env-server to step (8d, 16d, 32d, north-linac, pendulum).
    #[arg(long)]
    problem: String,
    /// This actor's id, unique within the run. Actor 0 draws the serial mode's random
    /// numbers; others derive theirs from the learner's seeds and their id.
    #[arg(long, default_value_t = 0)]
    actor_id: u64,
    /// Override the base seed of this actor's exploration and env streams (by default the
    /// learner's, sent with its policy).
    #[arg(long)]
    seed: Option<u64>,
    /// After each transition, wait for weights that account for it (one actor reproduces
    /// serial training bit for bit).
    #[arg(long)]
    lockstep: bool,
    /// Seconds to wait for the learner's first policy, for the env-server at start, and for
    /// each env-server round trip (a server silent for longer counts as lost).
    #[arg(long, default_value_t = 60.0, value_name = "SECONDS")]
    timeout_s: f64,
    /// When the env-server is lost mid-run (killed, or silent for --timeout-s), wait this
    /// many seconds for it to restart before exiting with status 1. While waiting the actor
    /// keeps taking new weights and still exits 0 at the end of training or on
    /// SIGINT/SIGTERM; a restarted server with the same spec gets a fresh episode. Default:
    /// wait indefinitely. 0: exit at once. The same patience holds for a machine that
    /// answers MachineFault (a stuck cavity, a lost IOC): the actor pauses, resets and tries
    /// again, and such answers do not count toward --max-consecutive-refusals.
    #[arg(long, value_name = "SECONDS")]
    env_wait_s: Option<f64>,
    /// Give up (exit status 1) after this many requests in a row refused by the env-server
    /// (its machine protection, a watchdog restore); after each one before, the actor resets
    /// and carries on.
    #[arg(long, default_value_t = 10, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    max_consecutive_refusals: u32,
    /// Seconds between status lines (steps/s, policy version, env-server state); 0: none.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    status_every_s: f64,
    /// Run the trained policy of RUN_DIR (its checkpoint.safetensors) deterministically,
    /// without a learner: no exploration noise, no transitions published. Its problem and
    /// cavity table must be the env-server's. A refused request ends its episode and is not
    /// sent again. --seed seeds the resets (default 0).
    #[arg(long, value_name = "RUN_DIR")]
    policy: Option<PathBuf>,
    /// Send targets as the policy and its exploration drew them. By default, on an
    /// env-server with an energy interlock, a training actor first projects each target
    /// onto the band the agent's own model of the energy predicts (LC-TD3, Sparse-LC-TD3,
    /// once the learner has fitted it; TD3 has no model), so that a move the model expects
    /// out of band is not tried (docs/protected-machine.md).
    #[arg(long, conflicts_with = "policy")]
    no_safety_filter: bool,
    /// On an env-server with a step limit, where each target is reached through a ramp of
    /// smaller moves, hand over only the target's transition. By default every setting the
    /// ramp applied and measured is a transition of its own: each counts against --steps,
    /// so a run costs one machine step per transition instead of one ramp, and on 32d it
    /// reaches the same heat in a quarter of the machine steps (docs/protected-machine.md).
    #[arg(long, conflicts_with = "policy")]
    no_ramp_transitions: bool,
    /// With --policy: episodes to run (a CEBAF episode is one setting, a Pendulum one 200
    /// steps) before exiting 0.
    #[arg(long, default_value_t = 1, value_name = "N", requires = "policy",
          value_parser = clap::value_parser!(u64).range(1..))]
    episodes: u64,
    /// With --policy, for a Pareto (conditional) policy: the preference weights
    /// α = (U, 1 − U) over its two objectives. Required by such a policy, refused by others.
    #[arg(long, value_name = "U", requires = "policy")]
    preference: Option<f64>,
    /// With --policy: the CSV log of every request (episode, step, applied or refused, each
    /// output's setting in the policy card's units, the observables and rewards the server
    /// returned, the server's reason for a refusal). Default: RUN_DIR/deploy/<UTC time>.csv.
    #[arg(long, value_name = "FILE", requires = "policy")]
    log: Option<PathBuf>,
}

/// A duration from a command-line number of seconds, refusing negative or non-finite ones.
fn seconds(flag: &str, value: f64) -> Result<Duration, String> {
    Duration::try_from_secs_f64(value)
        .map_err(|_| format!("{flag} must be a finite number of seconds ≥ 0, got {value}"))
}

fn options(cli: &Cli) -> Result<ActorOptions, String> {
    let run = RunId::new(&cli.run_id).map_err(|e| e.to_string())?;
    let status_every = seconds("--status-every-s", cli.status_every_s)?;
    Ok(ActorOptions {
        run,
        problem: cli.problem.clone(),
        actor_id: cli.actor_id,
        incarnation: lcrl_proto::runtime::incarnation(),
        seed: cli.seed,
        lockstep: cli.lockstep,
        timeout: seconds("--timeout-s", cli.timeout_s)?,
        env_wait: cli
            .env_wait_s
            .map(|s| seconds("--env-wait-s", s))
            .transpose()?,
        status_every: (!status_every.is_zero()).then_some(status_every),
        max_refusals: cli.max_consecutive_refusals,
        safety_filter: !cli.no_safety_filter,
        ramp_transitions: !cli.no_ramp_transitions,
    })
}

fn frozen_options(cli: &Cli, policy: &std::path::Path) -> Result<FrozenOptions, String> {
    if cli.lockstep {
        return Err("--lockstep waits for a learner; --policy runs without one".into());
    }
    Ok(FrozenOptions {
        run: RunId::new(&cli.run_id).map_err(|e| e.to_string())?,
        problem: cli.problem.clone(),
        policy: policy.to_path_buf(),
        actor_id: cli.actor_id,
        episodes: cli.episodes,
        preference: cli.preference,
        log: cli.log.clone(),
        seed: cli.seed.unwrap_or(0),
        timeout: seconds("--timeout-s", cli.timeout_s)?,
        env_wait: cli
            .env_wait_s
            .map(|s| seconds("--env-wait-s", s))
            .transpose()?,
        max_refusals: cli.max_consecutive_refusals,
    })
}

/// `actor --policy`: the frozen policy against the env-server, no learner.
fn main_frozen(cli: &Cli, policy: &std::path::Path, termination: Termination) -> ExitCode {
    let options = match frozen_options(cli, policy) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("actor: {e}");
            return ExitCode::from(2);
        }
    };
    let result = frozen::run(&options, termination);
    let _ = options.run.release();
    match result {
        Ok(summary) if summary.refused > 0 => ExitCode::from(3),
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("actor: {e}");
            if e.is_mismatch() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

fn main() -> ExitCode {
    // Before anything is written: a run's files are its user's alone.
    lcrl_proto::restrict_new_files_to_owner();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        // Colours only on a terminal: a run directory's logs are plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let cli = Cli::parse();
    let termination = match Termination::install() {
        Ok(t) => t,
        Err(e) => {
            eprintln!("actor: {e}");
            return ExitCode::from(1);
        }
    };
    if let Some(policy) = &cli.policy {
        return main_frozen(&cli, policy, termination);
    }
    let options = match options(&cli) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("actor: {e}");
            return ExitCode::from(2);
        }
    };
    // Every node and port of the actor lives inside `run`: gone before the release.
    let result = process::run(&options, termination);
    let _ = options.run.release();
    match result {
        Ok(steps) => {
            tracing::info!(actor = cli.actor_id, steps, "actor done");
            ExitCode::SUCCESS
        }
        Err(RemoteError::Interrupted) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("actor {}: {e}", cli.actor_id);
            if e.is_mismatch() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}
