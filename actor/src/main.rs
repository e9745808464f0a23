//! The actor process (distributed mode): joins a run, waits for the learner's policy, steps
//! its env-server with exploration noise and publishes every transition to the learner.
//!
//! Exit status: 0 when the learner publishes its final policy or on SIGINT/SIGTERM, 2 for a
//! mismatch (policy layout, env spec) or bad input, 1 for other failures.

use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use lcrl_actor::remote::{
    PublishAdder, RemoteEnv, RemoteError, check_hash, latest_policy, wait_for_policy,
};
use lcrl_actor::{Actor, ActorError};
use lcrl_proto::runtime::{self, RuntimeServiceNames, per_actor_seed};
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
    /// Seconds to wait for the learner's first policy and for the env-server.
    #[arg(long, default_value_t = 60.0)]
    timeout_s: f64,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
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
    let run = match RunId::new(&cli.run_id) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("actor: {e}");
            return ExitCode::from(2);
        }
    };
    let result = run_actor(&cli, &run, termination);
    RemoteEnv::disconnect();
    let _ = run.release();
    match result {
        Ok(steps) => {
            tracing::info!(actor = cli.actor_id, steps, "actor done");
            ExitCode::SUCCESS
        }
        Err(RemoteError::Interrupted) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("actor {}: {e}", cli.actor_id);
            if matches!(e, RemoteError::Mismatch(_)) {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

/// Returns the steps taken.
fn run_actor(cli: &Cli, run: &RunId, termination: Termination) -> Result<u64, RemoteError> {
    let timeout = Duration::from_secs_f64(cli.timeout_s.max(0.0));
    let names = RuntimeServiceNames::new(run);
    let node = runtime::run_node(run)?;
    let policy_service = runtime::policy_service(&node, &names)?;
    let policy_sub = runtime::policy_subscriber(&policy_service)?;
    let policy_ready = runtime::listener(&node, &names.policy_ready)?;

    let first = wait_for_policy(
        &policy_sub,
        &policy_ready,
        termination,
        Some(Instant::now() + timeout),
        |_| true,
    )?
    .ok_or_else(|| RemoteError::NoLearner {
        run: run.to_string(),
        waited: timeout,
    })?;
    if first.is_final() {
        return Ok(0);
    }
    let policy = first.policy()?;
    let layout = policy.layout().clone();
    let alpha_dim = if first.header.preferences > 1 {
        first.header.preferences as usize
    } else {
        0
    };
    let (actor_base, env_base) = match cli.seed {
        Some(s) => (s, s),
        None => (first.header.actor_seed, first.header.env_seed),
    };
    let mut env = RemoteEnv::connect(
        run,
        &cli.problem,
        cli.actor_id,
        timeout,
        per_actor_seed(env_base, cli.actor_id),
    )?;
    {
        use lcrl_physics::Env;
        let spec = env.spec();
        if spec.obs_dim + alpha_dim != layout.input_dim() || spec.action_dim != layout.output_dim()
        {
            return Err(RemoteError::Mismatch(format!(
                "env-server {} has obs_dim {} (+{alpha_dim} preference weights) and action_dim {}, \
                 the learner's policy ({layout}) takes {} inputs and gives {} outputs",
                spec.problem,
                spec.obs_dim,
                spec.action_dim,
                layout.input_dim(),
                layout.output_dim()
            )));
        }
    }
    let mut actor = Actor::new(
        policy,
        first.exploration(),
        per_actor_seed(actor_base, cli.actor_id),
    )
    .with_preferences(first.header.preferences as usize);
    let transitions = runtime::transition_service(&node, &names)?;
    let publisher = runtime::transition_publisher(&transitions)?;
    let notifier = runtime::notifier(&node, &names.transitions_ready)?;
    let mut adder = PublishAdder::new(publisher, notifier, cli.actor_id);
    let mut current = first.header;
    tracing::info!(
        "actor {} joined run {run} at policy version {} (lockstep: {})",
        cli.actor_id,
        current.version,
        cli.lockstep
    );

    loop {
        if termination.requested() {
            return Ok(actor.steps());
        }
        match actor.step(&mut env, &mut adder) {
            Ok(_) => {}
            Err(ActorError::Adder(e)) => return Err(e),
            Err(ActorError::Env(e)) => {
                return Err(match env.take_failure() {
                    Some(c) => c.into(),
                    None => RemoteError::Mismatch(format!("environment: {e}")),
                });
            }
            Err(ActorError::Policy(e)) => return Err(RemoteError::Mismatch(format!("{e}"))),
        }
        // No learner took the transition: wait for one (or for the end of training).
        let mut held = None;
        while adder.has_pending() {
            if termination.requested() {
                return Ok(actor.steps());
            }
            if let Some(update) = latest_policy(&policy_sub)? {
                if update.is_final() {
                    return Ok(actor.steps());
                }
                held = Some(update);
            }
            std::thread::sleep(Duration::from_millis(20));
            adder.retry_pending()?;
        }
        let sent = adder.sent;
        let update = match latest_policy(&policy_sub)?.or(held) {
            Some(u) if !cli.lockstep || u.header.transitions >= sent || u.is_final() => Some(u),
            _ if cli.lockstep => {
                wait_for_policy(&policy_sub, &policy_ready, termination, None, |u| {
                    u.header.transitions >= sent
                })?
            }
            _ => None,
        };
        if let Some(update) = update {
            if update.is_final() {
                return Ok(actor.steps());
            }
            check_hash(&layout, &update.header)?;
            if update.header.version != current.version {
                actor
                    .load_policy(&update.params)
                    .map_err(|e| RemoteError::Mismatch(format!("policy weights: {e}")))?;
            }
            current = update.header;
        }
    }
}
