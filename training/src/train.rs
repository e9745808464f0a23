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

use std::path::Path;
use std::time::Instant;

use lcrl_actor::Actor;

use crate::checkpoint;
use crate::config::{TrainConfig, agent_shape, seeds};
use crate::learner::Learner;
use crate::run::{
    Progress, RunDir, RunEnd, Setup, Summary, TrainError, checkpoint_bytes, exploration,
    finish_run, pareto_problem, setup,
};
use crate::scoring::Scorer;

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
            .map_err(actor_error)?;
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

/// The serial actor's error as the run's.
fn actor_error(e: lcrl_actor::ActorError<lcrl_agents::replay::ReplayError>) -> TrainError {
    match e {
        lcrl_actor::ActorError::Env(e) => TrainError::Env(e),
        lcrl_actor::ActorError::Policy(e) => TrainError::Nn(e),
        lcrl_actor::ActorError::Adder(e) => TrainError::Replay(e),
        // Serial mode sets no safety filter.
        lcrl_actor::ActorError::Safety(e) => {
            TrainError::Agent(lcrl_agents::AgentError::Config(e.to_string()))
        }
    }
}
