//! `learner train --run-id ID …`: the learner process of a distributed run.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lcrl_learner::distributed::{DistributedError, DistributedOptions, train_distributed};
use lcrl_learner::train::LogProgress;
use lcrl_proto::{RunId, Termination};

use super::{BadInput, TrainArgs, resolve};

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
    let options = DistributedOptions {
        run: run.clone(),
        lockstep: args.lockstep,
        publish_every: args.publish_every,
        timeout: Duration::from_secs(60),
    };
    let result = train_distributed(&cfg, &out, &mut LogProgress, &options, termination);
    // Every node of this process is dropped by now.
    let _ = run.release();
    let (summary, stats) = match result {
        Ok(r) => r,
        Err(DistributedError::Mismatch(m)) => return Err(BadInput(m).into()),
        Err(e) => {
            return Err(e)
                .with_context(|| format!("training {} on {}", cfg.agent.name(), cfg.problem));
        }
    };
    let e = &summary.final_eval;
    println!(
        "{} {} {}: heat {:.3} W, trip {:.4} /h, energy {:.3} MeV, in band {:.0}%, converged {}; \
         {} transitions from {} actors, {} gaps, {} duplicates",
        summary.problem,
        summary.agent,
        summary.objective,
        e.heat,
        e.trip,
        e.energy,
        100.0 * e.in_band,
        summary.converged,
        stats.inserted,
        stats.received_per_actor.len(),
        stats.gaps,
        stats.duplicates
    );
    println!("results: {}", out.display());
    Ok(())
}
