//! Scoring a policy: the deterministic evaluation over fixed start states (and, for a
//! conditional policy, its Pareto front), and the scorer a training loop calls every
//! `eval.every` steps.

use std::time::Instant;

use lcrl_agents::Agent;
use lcrl_nn::Mlp;
use lcrl_physics::{BandConstraint, Env, EnvSpec, Problem};

use crate::config::TrainConfig;
use crate::metrics::Evaluation;
use crate::pareto::{ParetoEvaluation, evaluate_front};
use crate::run::{Progress, RunDir, TrainError};

/// What one evaluation configuration (CEBAF) or episode (Pendulum) of the deterministic
/// policy gave: `learner evaluate` writes one row of `evaluation.csv` per row.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRow {
    /// The seed its start state was reset with.
    pub seed: u64,
    /// The start state, as the policy read it (without α).
    pub state: Vec<f32>,
    /// CEBAF: the policy's action, in `[-1, 1]`; empty for an episode of many steps.
    pub action: Vec<f32>,
    /// CEBAF: the configuration's reward; Pendulum: the episode's return.
    pub reward: f64,
    /// CEBAF observables (NaN for Pendulum).
    pub energy: f64,
    pub heat: f64,
    pub trip: f64,
    pub steps: usize,
    /// Steps inside the true constraint band (CEBAF: 1 or 0).
    pub in_band_steps: usize,
}

/// An evaluation's means with its rows, before the surrogate's error is known.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// `surrogate_error` is NaN: scoring needs no agent.
    pub eval: Evaluation,
    pub rows: Vec<EvalRow>,
    /// The states, actions and true constrained observable the surrogate is checked on.
    states: Vec<f32>,
    actions: Vec<f32>,
    observed: Vec<f64>,
}

/// Score the deterministic policy (see [`Evaluation`]).
pub fn evaluate(
    env: &mut dyn Env,
    policy: &Mlp,
    agent: &mut dyn Agent,
    cfg: &TrainConfig,
    band: &BandConstraint,
) -> Result<Evaluation, TrainError> {
    let scored = score(env, policy, cfg, band)?;
    let mut eval = scored.eval;
    eval.surrogate_error =
        surrogate_error(agent, &scored.states, &scored.actions, &scored.observed);
    Ok(eval)
}

/// [`evaluate`] without an agent: the means and every configuration's (or episode's) row.
pub fn score(
    env: &mut dyn Env,
    policy: &Mlp,
    cfg: &TrainConfig,
    band: &BandConstraint,
) -> Result<Scored, TrainError> {
    let spec = env.spec().clone();
    let mut action = vec![0.0f32; spec.action_dim];
    let mut env_action = Vec::new();
    let mut eval = Evaluation {
        heat: f64::NAN,
        trip: f64::NAN,
        energy: f64::NAN,
        surrogate_error: f64::NAN,
        ..Default::default()
    };
    let (mut states, mut actions, mut observed) = (Vec::new(), Vec::new(), Vec::new());
    let mut rows = Vec::new();
    if spec.episode_len == 1 {
        let n = cfg.eval.configurations;
        let (mut reward, mut heat, mut trip, mut energy, mut inside) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for i in 0..n {
            let seed = cfg.eval.seed + i as u64;
            let obs: Vec<f32> = env.reset(Some(seed))?.iter().map(|&x| x as f32).collect();
            policy.act(&obs, &mut action)?;
            lcrl_physics::to_env_units(
                &action,
                &spec.action_low,
                &spec.action_high,
                &mut env_action,
            );
            let step = env.step(&env_action)?;
            let o = step.observables[band.observable];
            let r = step.reward.iter().sum::<f64>();
            let row = EvalRow {
                seed,
                state: obs,
                action: action.clone(),
                reward: r,
                energy: step.observables[0],
                heat: step.observables.get(1).copied().unwrap_or(f64::NAN),
                trip: step.observables.get(2).copied().unwrap_or(f64::NAN),
                steps: 1,
                in_band_steps: usize::from(band.contains(o)),
            };
            reward += r;
            energy += row.energy;
            heat += row.heat;
            trip += row.trip;
            inside += row.in_band_steps;
            states.extend_from_slice(&row.state);
            actions.extend_from_slice(&action);
            observed.push(o);
            rows.push(row);
        }
        let nf = n as f64;
        eval.reward = reward / nf;
        eval.heat = heat / nf;
        eval.trip = trip / nf;
        eval.energy = energy / nf;
        eval.in_band = inside as f64 / nf;
    } else {
        let (mut total, mut inside, mut steps) = (0.0, 0usize, 0usize);
        for i in 0..cfg.eval.episodes {
            let seed = cfg.eval.seed + i as u64;
            let mut obs: Vec<f32> = env.reset(Some(seed))?.iter().map(|&x| x as f32).collect();
            let mut row = EvalRow {
                seed,
                state: obs.clone(),
                action: Vec::new(),
                reward: 0.0,
                energy: f64::NAN,
                heat: f64::NAN,
                trip: f64::NAN,
                steps: 0,
                in_band_steps: 0,
            };
            loop {
                policy.act(&obs, &mut action)?;
                lcrl_physics::to_env_units(
                    &action,
                    &spec.action_low,
                    &spec.action_high,
                    &mut env_action,
                );
                let step = env.step(&env_action)?;
                let o = step.observables[band.observable];
                let r = step.reward.iter().sum::<f64>();
                total += r;
                row.reward += r;
                inside += usize::from(band.contains(o));
                row.in_band_steps += usize::from(band.contains(o));
                steps += 1;
                row.steps += 1;
                if i == 0 {
                    states.extend_from_slice(&obs);
                    actions.extend_from_slice(&action);
                    observed.push(o);
                }
                if step.done() {
                    break;
                }
                obs = step.next_obs.iter().map(|&x| x as f32).collect();
            }
            rows.push(row);
        }
        eval.reward = total / cfg.eval.episodes.max(1) as f64;
        eval.in_band = inside as f64 / steps.max(1) as f64;
    }
    Ok(Scored {
        eval,
        rows,
        states,
        actions,
        observed,
    })
}

/// Score a conditional policy at every evaluation preference ([`crate::pareto`]); the
/// [`Evaluation`]'s means are over those preferences' configurations.
pub fn evaluate_pareto(
    env: &mut dyn Env,
    policy: &Mlp,
    agent: &mut dyn Agent,
    cfg: &TrainConfig,
    problem: &Problem,
    band: &BandConstraint,
) -> Result<(Evaluation, ParetoEvaluation), TrainError> {
    let (mut eval, front) = score_pareto(env, policy, cfg, problem, band)?;
    let observed: Vec<f64> = front.points.iter().map(|p| p.energy).collect();
    eval.surrogate_error = surrogate_error(agent, &front.states, &front.actions, &observed);
    Ok((eval, front))
}

/// [`evaluate_pareto`] without an agent (`surrogate_error` NaN).
pub fn score_pareto(
    env: &mut dyn Env,
    policy: &Mlp,
    cfg: &TrainConfig,
    problem: &Problem,
    band: &BandConstraint,
) -> Result<(Evaluation, ParetoEvaluation), TrainError> {
    let front = evaluate_front(
        env,
        policy,
        problem,
        band,
        cfg.eval.seed,
        cfg.eval.preferences,
    )?;
    let n = front.points.len().max(1) as f64;
    let mean =
        |f: fn(&crate::pareto::PolicyPoint) -> f64| front.points.iter().map(f).sum::<f64>() / n;
    let eval = Evaluation {
        reward: mean(|p| p.scalarised_reward),
        heat: mean(|p| p.heat),
        trip: mean(|p| p.trip),
        energy: mean(|p| p.energy),
        in_band: front.in_band_fraction(),
        surrogate_error: f64::NAN,
        nh: Some(front.nh),
        ..Default::default()
    };
    Ok((eval, front))
}

/// Mean of |ô − o| / max(|o|, 1e-6): the surrogate's relative error on given pairs.
fn surrogate_error(
    agent: &mut dyn Agent,
    states: &[f32],
    actions: &[f32],
    observed: &[f64],
) -> f64 {
    match agent.predict_observable(states, actions, observed.len()) {
        Some(pred) if !observed.is_empty() => {
            pred.iter()
                .zip(observed)
                .map(|(&p, &o)| (f64::from(p) - o).abs() / o.abs().max(1e-6))
                .sum::<f64>()
                / observed.len() as f64
        }
        _ => f64::NAN,
    }
}

/// Scores the deterministic policy every `eval.every` steps, for the serial and the
/// distributed learner alike: evaluates it (its front too, for pareto runs), logs the row
/// with the updates/s since the last one, and reports progress.
pub(crate) struct Scorer {
    eval_env: Box<dyn Env>,
    /// The true constraint band (evaluation never uses the training margin).
    true_band: BandConstraint,
    pareto: Option<&'static Problem>,
    window_start: Instant,
    window_updates: u64,
    pub last_eval: Evaluation,
    pub last_front: Option<ParetoEvaluation>,
}

impl Scorer {
    pub(crate) fn new(
        eval_env: Box<dyn Env>,
        spec: &EnvSpec,
        pareto: Option<&'static Problem>,
        last_eval: Evaluation,
    ) -> Self {
        Self {
            eval_env,
            true_band: spec.constraint,
            pareto,
            window_start: Instant::now(),
            window_updates: 0,
            last_eval,
            last_front: None,
        }
    }

    pub(crate) fn count_update(&mut self) {
        self.window_updates += 1;
    }

    /// Score at `step` if an evaluation is due (every `eval.every` steps, and at the end).
    pub(crate) fn maybe_score(
        &mut self,
        step: u64,
        cfg: &TrainConfig,
        agent: &mut dyn Agent,
        run: &mut RunDir,
        progress: &mut dyn Progress,
    ) -> Result<(), TrainError> {
        if !(step.is_multiple_of(cfg.eval.every) || step == cfg.steps) {
            return Ok(());
        }
        let policy = agent.policy().clone();
        let env = self.eval_env.as_mut();
        let mut eval = match self.pareto {
            Some(problem) => {
                let (eval, front) =
                    evaluate_pareto(env, &policy, agent, cfg, problem, &self.true_band)?;
                self.last_front = Some(front);
                eval
            }
            None => evaluate(env, &policy, agent, cfg, &self.true_band)?,
        };
        eval.step = step;
        eval.updates_per_s =
            self.window_updates as f64 / self.window_start.elapsed().as_secs_f64().max(1e-9);
        (self.window_start, self.window_updates) = (Instant::now(), 0);
        run.log(&eval)?;
        progress.on_eval(&eval, cfg.steps);
        self.last_eval = eval;
        Ok(())
    }
}
