//! `learner train --run-id ID …`: the learner process of a distributed run.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lcrl_proto::{RunId, Termination};
use lcrl_training::distributed::{DistributedError, DistributedOptions, train_distributed};

use super::{
    BadInput, TrainArgs, check_new_out, outcome, refused_resume, resolve, resume_config, run_in_use,
};

/// Seconds between the learner's status lines.
const STATUS_EVERY: Duration = Duration::from_secs(5);

pub(crate) fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let Some(run_id) = &args.run_id else {
        return Err(BadInput(
            "choose a mode: --serial (one process) or --run-id ID (with an env-server and actors)"
                .into(),
        )
        .into());
    };
    let run = RunId::new(run_id).map_err(|e| BadInput(e.to_string()))?;
    let termination = Termination::install()?;
    let (cfg, out) = match &args.resume {
        Some(dir) => match resume_config(args, dir)? {
            Some(cfg) => (cfg, dir.clone()),
            None => return Ok(()),
        },
        None => {
            let cfg = resolve(args)?;
            let out = args.out.clone().unwrap_or_else(|| {
                PathBuf::from("runs").join(format!(
                    "{}-{}-{}-s{}-{run}",
                    cfg.problem,
                    cfg.agent.name(),
                    cfg.objective.name(),
                    cfg.seed
                ))
            });
            check_new_out(&out)?;
            (cfg, out)
        }
    };
    let actor_wait = args
        .actor_wait_s
        .map(|s| {
            Duration::try_from_secs_f64(s).map_err(|_| {
                BadInput(format!(
                    "--actor-wait-s must be a finite number of seconds ≥ 0, got {s}"
                ))
            })
        })
        .transpose()?;
    let options = DistributedOptions {
        actor_wait,
        lockstep: cfg.runtime.lockstep,
        publish_every: cfg.runtime.publish_every,
        checkpoint_every: cfg.runtime.checkpoint_every,
        resume: args.resume.is_some(),
        status_every: STATUS_EVERY,
        evaluate_on: args.evaluate_on,
        ..DistributedOptions::new(run.clone())
    };
    let result = train_distributed(&cfg, &out, &options, termination);
    // Every node of this process is dropped by now.
    let _ = run.release();
    let (summary, stats) = match result {
        Ok(r) => r,
        Err(DistributedError::Mismatch(m)) => return Err(BadInput(m).into()),
        Err(e @ DistributedError::LearnerPresent { .. }) => {
            return Err(BadInput(e.to_string()).into());
        }
        Err(e) => {
            if let DistributedError::Train(t) = &e
                && let Some(why) =
                    run_in_use(t).or_else(|| options.resume.then(|| refused_resume(t)).flatten())
            {
                return Err(BadInput(why).into());
            }
            return Err(e)
                .with_context(|| format!("training {} on {}", cfg.agent.name(), cfg.problem));
        }
    };
    let lost = match stats.lost_at_restart {
        0 => String::new(),
        n => format!(", {n} lost with a restarted learner"),
    };
    println!(
        "{}; {} transitions from {} actor{}, {} gaps, {} duplicates{lost}",
        outcome(&summary),
        stats.inserted,
        stats.received_per_actor.len(),
        if stats.received_per_actor.len() == 1 {
            ""
        } else {
            "s"
        },
        stats.gaps,
        stats.duplicates
    );
    println!("results: {}", out.display());
    Ok(())
}
