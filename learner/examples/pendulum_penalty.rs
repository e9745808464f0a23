//! Replays a Pendulum run's final policy on its evaluation episodes against a kinetic-energy
//! bound, and prints what the constraint as written would charge it:
//!
//!     cargo run --release -p lcrl-learner --example pendulum_penalty -- RUN_DIR [T_MAX]
//!
//! (T_MAX defaults to 2 J.) The return is the environment's reward, as the run's evaluation
//! reports it; the penalty is the sum of `C = −5 (KE' − T_max)` over the steps above the
//! bound, what TD3 would add to that reward. `docs/pendulum.md` quotes its output.

use std::path::PathBuf;

use anyhow::{Context, bail};
use lcrl_experiments::report::checkpoint::Checkpoint;
use lcrl_nn::Activation;
use lcrl_physics::{Env, Objective, PendulumEnv};
use lcrl_training::config::TrainConfig;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(dir) = args.next().map(PathBuf::from) else {
        bail!("usage: pendulum_penalty RUN_DIR [T_MAX]");
    };
    let t_max: f64 = match args.next() {
        Some(t) => t.parse().with_context(|| format!("T_MAX {t:?}"))?,
        None => 2.0,
    };
    let config_path = dir.join("config.toml");
    let text = std::fs::read_to_string(&config_path)
        .with_context(|| format!("reading {}", config_path.display()))?;
    let cfg: TrainConfig =
        toml::from_str(&text).with_context(|| format!("parsing {}", config_path.display()))?;
    if cfg.problem != lcrl_physics::pendulum::PROBLEM_NAME {
        bail!("{} is a {} run, not pendulum", dir.display(), cfg.problem);
    }
    let checkpoint = Checkpoint::read(&dir.join("checkpoint.safetensors"))?;
    let actor = checkpoint.mlp("actor", Activation::Tanh)?;
    let mut env = PendulumEnv::new(Objective::Reward, t_max, 0)?;
    let spec = env.spec().clone();
    let (mut ret, mut penalty, mut inside, mut steps, mut peak, mut upright) =
        (0.0, 0.0, 0usize, 0usize, 0.0f64, 0usize);
    let (mut action, mut torque) = ([0.0f32], Vec::new());
    for i in 0..cfg.eval.episodes {
        // The evaluation's start states.
        let mut obs = env.reset(Some(cfg.eval.seed + i as u64))?;
        loop {
            let o: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
            actor.act(&o, &mut action)?;
            lcrl_physics::to_env_units(&action, &spec.action_low, &spec.action_high, &mut torque);
            let step = env.step(&torque)?;
            ret += step.reward[0];
            penalty += step.constraint;
            let ke = step.observables[0];
            peak = peak.max(ke);
            inside += usize::from(ke <= t_max);
            steps += 1;
            obs = step.next_obs;
            if step.truncated || step.terminated {
                // cos θ > 0.95: within 18° of upright.
                upright += usize::from(obs[0] > 0.95);
                break;
            }
        }
    }
    let n = cfg.eval.episodes.max(1) as f64;
    println!(
        "{}: return {:.1}, penalty {:.1} per episode (T_max {t_max}), KE' ≤ T_max on {:.1} % \
         of steps, peak KE' {:.2} J, upright at the end of {upright}/{} episodes",
        dir.display(),
        ret / n,
        penalty / n,
        100.0 * inside as f64 / steps.max(1) as f64,
        peak,
        cfg.eval.episodes
    );
    Ok(())
}
