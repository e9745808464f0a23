//! Distributed training: the learner process of a run. Actors (separate processes) step
//! env-servers and publish transitions over iceoryx2; this process inserts them into the
//! replay buffer, trains with the rate limiter (`updates_per_step` updates per inserted
//! transition after the warm-up, as in serial mode) and broadcasts the policy.
//!
//! The same run directory as serial mode is written (the end of a run is shared code,
//! [`crate::train`]'s); scoring uses a local simulator of the same problem, which the
//! learner builds from the registry: evaluation needs the model, the env-server is only for
//! the actors. `transport.json` beside it records what arrived from each actor (counts,
//! sequence gaps, duplicates).
//!
//! Lockstep (`lockstep = true`): the policy is published after every inserted transition,
//! and each actor waits for the weights accounting for its last transition. With one actor
//! (id 0) the run reproduces the serial run with the same seed bit for bit: the actor
//! takes the serial actor's random stream and reseeds its env-server machine with the
//! serial env's seed (both sent in the policy header), and the learner inserts, samples
//! and updates in the serial order.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use lcrl_actor::Transition;
use lcrl_actor::remote::describe_layout;
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections;
use lcrl_proto::iceoryx2::prelude::PortFactory as _;
use lcrl_proto::runtime::{self, PolicyHeader, RuntimeError, RuntimeServiceNames};
use lcrl_proto::{ClientError, EnvClient, RunId, Termination};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agents;
use crate::config::TrainConfig;
use crate::replay::Batch;
use crate::train::{
    Evaluation, Progress, RunEnd, Setup, Summary, TrainError, agent_shape, finish_run, seeds, setup,
};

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
    #[error("interrupted")]
    Interrupted,
}

impl From<crate::replay::ReplayError> for DistributedError {
    fn from(e: crate::replay::ReplayError) -> Self {
        Self::Train(e.into())
    }
}

impl From<agents::AgentError> for DistributedError {
    fn from(e: agents::AgentError) -> Self {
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
}

/// What arrived from the actors (`transport.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransportStats {
    /// Transitions inserted into the replay buffer, per actor id.
    pub received_per_actor: BTreeMap<u64, u64>,
    pub inserted: u64,
    /// Sequence numbers skipped (transitions lost between actor and learner).
    pub gaps: u64,
    /// Sequence numbers seen again (transitions delivered twice); not inserted.
    pub duplicates: u64,
    /// Transitions refused as malformed or of the wrong shape; not inserted.
    pub refused: u64,
    /// Transitions that arrived after the run's last step; not inserted.
    pub after_end: u64,
    pub policies_published: u64,
}

/// Check the env-server's spec against the learner's local model of the problem.
fn handshake(
    options: &DistributedOptions,
    cfg: &TrainConfig,
    local: &lcrl_physics::EnvSpec,
) -> Result<(), DistributedError> {
    // An actor id no actor uses: the server keeps no machine until a request arrives.
    let client = EnvClient::connect(&options.run, &cfg.problem, u64::MAX, options.timeout)?;
    let remote = client.spec();
    let mut diff = String::new();
    let mut field = |name: &str, server: String, learner: String| {
        if server != learner {
            diff.push_str(&format!(
                "\n  {name}: env-server has {server}, learner has {learner}"
            ));
        }
    };
    field("problem", remote.problem.clone(), local.problem.clone());
    field(
        "objective",
        remote.objective.clone(),
        cfg.objective.name().to_string(),
    );
    field(
        "obs_dim",
        remote.obs_dim.to_string(),
        local.obs_dim.to_string(),
    );
    field(
        "action_dim",
        remote.action_dim.to_string(),
        local.action_dim.to_string(),
    );
    field(
        "objectives",
        remote.objective_names.join(","),
        local.objective_names.join(","),
    );
    field(
        "observables",
        remote.observable_names.join(","),
        local.observable_names.join(","),
    );
    field(
        "table hash",
        format!("{:#018x}", remote.table_hash),
        format!("{:#018x}", local.table_hash),
    );
    if diff.is_empty() {
        Ok(())
    } else {
        Err(DistributedError::Mismatch(format!(
            "spec mismatch between env-server {} and learner {}:{diff}",
            remote.problem, cfg.problem
        )))
    }
}

/// Train as the learner process of `options.run`. Writes the run directory (and
/// `transport.json`) and returns the summary and the transport counts.
pub fn train_distributed(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn Progress,
    options: &DistributedOptions,
    termination: Termination,
) -> Result<(Summary, TransportStats), DistributedError> {
    cfg.validate().map_err(TrainError::from)?;
    let Setup {
        eval_env,
        spec,
        cebaf,
        ..
    } = setup(cfg)?;
    handshake(options, cfg, &spec)?;
    let shape = agent_shape(&spec, cfg);
    let pareto = crate::train::pareto_problem(cfg, &cebaf)?;
    let mut agent = agents::build(cfg, &shape)?;
    let mut replay = crate::train::replay_buffer(&spec, &shape, cfg);
    let mut sample_rng = ChaCha8Rng::seed_from_u64(seeds::stream(cfg.seed, seeds::REPLAY));
    let (mut rows, mut batch) = (Vec::new(), Batch::default());
    let mut run = crate::train::RunDir::create(out, cfg)?;

    let names = RuntimeServiceNames::new(&options.run);
    let node = runtime::run_node(&options.run)?;
    let transitions = runtime::transition_service(&node, &names)?;
    let transition_sub = runtime::transition_subscriber(&transitions)?;
    let transitions_ready = runtime::listener(&node, &names.transitions_ready)?;
    let policy_service = runtime::policy_service(&node, &names)?;
    let policy_pub = runtime::policy_publisher(&policy_service, agent.policy().params().len())?;
    let policy_ready = runtime::notifier(&node, &names.policy_ready)?;

    let mut header = PolicyHeader {
        actor_seed: seeds::stream(cfg.seed, seeds::ACTOR),
        env_seed: seeds::stream(cfg.seed, seeds::ENV),
        warmup: cfg.td3.warmup,
        decay_every: cfg.td3.exploration_decay_every,
        sigma: cfg.td3.exploration_noise,
        decay: cfg.td3.exploration_decay,
        preferences: shape.reward_dim as u32,
        ..Default::default()
    };
    describe_layout(agent.policy().layout(), &mut header)?;
    let mut stats = TransportStats::default();
    let publish = |header: &mut PolicyHeader,
                   stats: &mut TransportStats,
                   params: &[f32],
                   version: u64,
                   inserted: u64|
     -> Result<(), DistributedError> {
        header.version = version;
        header.transitions = inserted;
        runtime::publish_policy(&policy_pub, header, params)?;
        stats.policies_published += 1;
        // A missed wake-up only delays an actor to its next wait slice.
        let _ = policy_ready.notify();
        Ok(())
    };
    publish(&mut header, &mut stats, agent.policy().params(), 0, 0)?;
    tracing::info!(run = %options.run, lockstep = options.lockstep, "learner waiting for actors");

    let publish_every = options.publish_every.max(1);
    let mut last_sequence: BTreeMap<u64, u64> = BTreeMap::new();
    let started = Instant::now();
    let mut scorer = crate::train::Scorer::new(eval_env, &spec, pareto, Evaluation::default());
    let mut since_publish = 0u64;
    let mut last_refresh = Instant::now();
    let mut inserted = 0u64;
    while inserted < cfg.steps {
        if termination.requested() {
            return Err(DistributedError::Interrupted);
        }
        // Late joiners get the history sample only when the publisher looks for them.
        if last_refresh.elapsed() >= Duration::from_millis(20) {
            let _ = policy_pub.update_connections();
            last_refresh = Instant::now();
        }
        let sample = match transition_sub.receive() {
            Ok(Some(sample)) => sample,
            Ok(None) => {
                transitions_ready
                    .timed_wait(|_| {}, Duration::from_millis(10))
                    .map_err(|e| RuntimeError::Ipc {
                        during: "waiting for transitions".into(),
                        reason: format!("{e:?}"),
                    })?;
                continue;
            }
            Err(e) => {
                return Err(RuntimeError::Ipc {
                    during: "receiving transitions".into(),
                    reason: format!("{e:?}"),
                }
                .into());
            }
        };
        let msg = sample.payload();
        let last = last_sequence.entry(msg.actor_id).or_insert(0);
        if msg.sequence <= *last {
            stats.duplicates += 1;
            tracing::warn!(
                actor = msg.actor_id,
                sequence = msg.sequence,
                last = *last,
                "duplicate transition"
            );
            continue;
        }
        if msg.sequence > *last + 1 {
            stats.gaps += msg.sequence - *last - 1;
            tracing::warn!(
                actor = msg.actor_id,
                from = *last + 1,
                to = msg.sequence - 1,
                "transitions missing"
            );
        }
        *last = msg.sequence;
        let pushed = msg.view().map_err(DistributedError::from).and_then(|v| {
            replay
                .push(&Transition {
                    obs: v.obs,
                    action: v.action,
                    reward: v.reward,
                    next_obs: v.next_obs,
                    done: v.done,
                    observables: v.observables,
                    alpha: v.alpha,
                })
                .map_err(DistributedError::from)
        });
        if let Err(e) = pushed {
            stats.refused += 1;
            tracing::warn!(actor = msg.actor_id, "transition refused: {e}");
            continue;
        }
        *stats.received_per_actor.entry(msg.actor_id).or_insert(0) += 1;
        drop(sample);
        inserted += 1;
        stats.inserted = inserted;

        let step = inserted;
        if step >= cfg.td3.warmup {
            for _ in 0..cfg.td3.updates_per_step {
                replay.sample_into(cfg.td3.batch_size, &mut sample_rng, &mut rows, &mut batch)?;
                agent.update(&batch, &replay)?;
                scorer.count_update();
                since_publish += 1;
            }
        }
        // The last step's weights go out with the final flag below.
        if inserted < cfg.steps && (options.lockstep || since_publish >= publish_every) {
            publish(
                &mut header,
                &mut stats,
                agent.policy().params(),
                agent.updates(),
                inserted,
            )?;
            since_publish = 0;
        }
        scorer.maybe_score(step, cfg, agent.as_mut(), &mut run, progress)?;
    }
    progress.finish();

    // The final policy tells actors to stop; dropping the subscriber releases any actor
    // blocked in a retrying send.
    header.final_flag = 1;
    publish(
        &mut header,
        &mut stats,
        agent.policy().params(),
        agent.updates(),
        inserted,
    )?;
    while let Ok(Some(sample)) = transition_sub.receive() {
        stats.after_end += 1;
        drop(sample);
    }
    drop(transition_sub);
    let deadline = Instant::now() + Duration::from_secs(5);
    while policy_service.dynamic_config().number_of_subscribers() > 0 && Instant::now() < deadline {
        let _ = policy_pub.update_connections();
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::info!(
        inserted = stats.inserted,
        gaps = stats.gaps,
        duplicates = stats.duplicates,
        refused = stats.refused,
        after_end = stats.after_end,
        per_actor = ?stats.received_per_actor,
        "transport"
    );

    let summary = finish_run(RunEnd {
        cfg,
        run: &run,
        agent: agent.as_ref(),
        cebaf: cebaf.as_ref(),
        pareto,
        last_front: scorer.last_front,
        last_eval: &scorer.last_eval,
        started,
        wall_before: 0.0,
    })?;
    let json =
        serde_json::to_vec_pretty(&stats).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    run.write("transport.json", &json)?;
    Ok((summary, stats))
}
