//! The simulated machines the env-server serves: one CEBAF problem (with the shipped or a
//! given cavity table) or Pendulum. The server builds one environment per actor from here,
//! and asks here what a "setting" and a restorable state are, which the watchdog and the
//! change limit need and the `Env` trait does not say.

use std::path::Path;

use lcrl_physics::pendulum::{self, PendulumEnv};
use lcrl_physics::problem::Problem;
use lcrl_physics::registry::{self, Choice, RegistryError};
use lcrl_physics::{CebafEnv, Env, EnvError, EnvSpec, Linac, Objective};

#[derive(Debug, thiserror::Error)]
pub enum SimulatorError {
    #[error(transparent)]
    Registry(#[from] RegistryError),
    #[error(transparent)]
    Env(#[from] EnvError),
}

#[derive(Debug, Clone)]
enum Kind {
    Cebaf {
        problem: &'static Problem,
        linac: Linac,
    },
    Pendulum,
}

/// A recipe for one problem's environments.
#[derive(Debug, Clone)]
pub struct Simulator {
    kind: Kind,
    objective: Objective,
    spec: EnvSpec,
}

impl Simulator {
    /// `objective: None` takes the problem's default: heat on CEBAF, the reward on Pendulum.
    pub fn new(
        problem: &str,
        table: Option<&Path>,
        objective: Option<Objective>,
    ) -> Result<Self, SimulatorError> {
        // Names and tables mean what they mean everywhere else (lcrl_physics::registry).
        let (kind, objective) = match Choice::by_name(problem)? {
            Choice::Pendulum => {
                if let Some(path) = table {
                    return Err(RegistryError::NotApplicable(format!(
                        "pendulum has no cavity table (got --table {})",
                        path.display()
                    ))
                    .into());
                }
                (Kind::Pendulum, objective.unwrap_or(Objective::Reward))
            }
            Choice::Cebaf(problem) => {
                let linac = registry::load_linac(problem, table)?;
                (
                    Kind::Cebaf { problem, linac },
                    objective.unwrap_or(Objective::Heat),
                )
            }
        };
        // Build one environment now: refuses a bad objective or table size before serving.
        let spec = build(&kind, objective, 0)?.spec().clone();
        Ok(Self {
            kind,
            objective,
            spec,
        })
    }

    /// CEBAF: the lowest and highest energy any setting gives, `E₀ ∓ Σ|cᵢ|` (the energy is
    /// linear in the normalised gradients, each in [−1, 1]); `None` for Pendulum.
    pub fn energy_range(&self) -> Option<(f64, f64)> {
        match &self.kind {
            Kind::Cebaf { linac, .. } => {
                let (intercept, coefs) = linac.energy_equation();
                let spread: f64 = coefs.iter().map(|c| c.abs()).sum();
                Some((intercept - spread, intercept + spread))
            }
            Kind::Pendulum => None,
        }
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    pub fn objective(&self) -> Objective {
        self.objective
    }

    /// Length of a `reset_to` state.
    pub fn state_dim(&self) -> usize {
        match self.kind {
            Kind::Cebaf { .. } => self.spec.obs_dim,
            Kind::Pendulum => 2,
        }
    }

    /// A fresh environment seeded with `seed`.
    pub fn make_env(&self, seed: u64) -> Result<Box<dyn Env>, EnvError> {
        build(&self.kind, self.objective, seed)
    }

    /// The `reset_to` state that puts the machine where observation `obs` says it is
    /// (CEBAF: the normalised gradients themselves; Pendulum: `[atan2(sin θ, cos θ), θ̇]`,
    /// the same angle up to a whole turn, which the dynamics cannot tell apart).
    pub fn state_of(&self, obs: &[f64]) -> Vec<f64> {
        match self.kind {
            Kind::Cebaf { .. } => obs.to_vec(),
            Kind::Pendulum => vec![obs[1].atan2(obs[0]), obs[2]],
        }
    }

    /// The machine's setting, in action units, right after a reset to `obs`: the reference
    /// of the change limit. CEBAF's actions set gradients, which the observation is; a
    /// pendulum applies no torque before its first step, so it has none.
    pub fn setting_after_reset(&self, obs: &[f64]) -> Option<Vec<f64>> {
        match self.kind {
            Kind::Cebaf { .. } => Some(obs.to_vec()),
            Kind::Pendulum => None,
        }
    }

    /// The setting a `reset_to(state)` would leave, known before it is applied, so the
    /// change and rate limits can refuse it (CEBAF: the gradients are the state).
    pub fn setting_of_state(&self, state: &[f64]) -> Option<Vec<f64>> {
        match self.kind {
            Kind::Cebaf { .. } => Some(state.to_vec()),
            Kind::Pendulum => None,
        }
    }

    /// Whether a reset leaves the machine at a setting (CEBAF) or at none (Pendulum).
    pub fn has_settings(&self) -> bool {
        matches!(self.kind, Kind::Cebaf { .. })
    }

    /// What the machine measures standing at `state`, without a step: the observables and
    /// the constraint's value there (CEBAF: energy, heat and trip at those gradients). A
    /// pendulum's observables belong to a step, so it has none. `None` also for a state of
    /// the wrong length.
    pub fn measure_state(&self, state: &[f64]) -> Option<(Vec<f64>, f64)> {
        match &self.kind {
            Kind::Cebaf { problem, linac } if state.len() == linac.len() => {
                let g = linac.gradients_from_actions(state);
                let energy = linac.energy(&g);
                Some((
                    vec![energy, linac.heat(&g), linac.trip_rate(&g)],
                    problem.band().value(energy),
                ))
            }
            _ => None,
        }
    }

    /// Where a protected machine stands before any client moves it: a setting in operation,
    /// the energy at the middle of its band. Drawn from `seed` (a start of the unit ball
    /// like every reset's), then shifted along the all-ones direction until the energy is
    /// centred; every actor id gets the same one. `None` for Pendulum, which has no setting,
    /// and for a table that cannot reach the band at all.
    pub fn operating_state(&self, seed: u64) -> Option<Vec<f64>> {
        let Kind::Cebaf { problem, linac } = &self.kind else {
            return None;
        };
        let start = build(&self.kind, self.objective, seed)
            .ok()?
            .reset(None)
            .ok()?;
        let band = problem.band();
        let target = 0.5 * (band.lower + band.upper);
        let shifted =
            |t: f64| -> Vec<f64> { start.iter().map(|a| (a + t).clamp(-1.0, 1.0)).collect() };
        let energy = |t: f64| linac.energy(&linac.gradients_from_actions(&shifted(t)));
        // Every component saturates at t = ±2, and the energy rises with every gradient:
        // bisection on t finds the centre whenever the band is reachable.
        let (mut lo, mut hi) = (-2.0, 2.0);
        if !(energy(lo) <= target && target <= energy(hi)) {
            return None;
        }
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if energy(mid) < target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let state = shifted(0.5 * (lo + hi));
        band.contains(energy(0.5 * (lo + hi))).then_some(state)
    }
}

fn build(kind: &Kind, objective: Objective, seed: u64) -> Result<Box<dyn Env>, EnvError> {
    Ok(match kind {
        Kind::Cebaf { problem, linac } => {
            Box::new(CebafEnv::new(problem, linac.clone(), objective, seed)?)
        }
        Kind::Pendulum => Box::new(PendulumEnv::new(objective, pendulum::DEFAULT_T_MAX, seed)?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_operating_state_is_in_band_seeded_and_measured_as_a_step_would() {
        for name in ["8d", "16d", "32d", "north-linac"] {
            let s = Simulator::new(name, None, None).unwrap();
            let state = s.operating_state(7).unwrap();
            assert_eq!(
                state,
                s.operating_state(7).unwrap(),
                "{name}: not reproducible"
            );
            assert_ne!(state, s.operating_state(8).unwrap(), "{name}: not seeded");
            let (observables, constraint) = s.measure_state(&state).unwrap();
            let band = s.spec().constraint;
            assert!(
                band.contains(observables[0]),
                "{name}: {observables:?} out of {band:?}"
            );
            assert_eq!(constraint, 0.0);
            // A step to the same setting measures the same numbers.
            let mut env = s.make_env(0).unwrap();
            env.reset_to(&state).unwrap();
            let step = env.step(&state).unwrap();
            assert_eq!(step.observables, observables, "{name}");
        }
        assert!(
            Simulator::new("pendulum", None, None)
                .unwrap()
                .operating_state(0)
                .is_none()
        );
    }

    #[test]
    fn every_known_problem_builds_with_its_default_objective() {
        for name in registry::known_problems() {
            let s = Simulator::new(name, None, None).unwrap();
            assert_eq!(s.spec().problem, name);
            let mut env = s.make_env(3).unwrap();
            let obs = env.reset(None).unwrap();
            assert_eq!(obs.len(), s.spec().obs_dim);
            // The restorable state of an observation puts the machine back at that observation.
            let back = env.reset_to(&s.state_of(&obs)).unwrap();
            for (a, b) in back.iter().zip(&obs) {
                assert!((a - b).abs() < 1e-12, "{name}: {back:?} vs {obs:?}");
            }
            assert_eq!(s.state_of(&obs).len(), s.state_dim());
        }
    }

    #[test]
    fn bad_choices_are_refused_with_a_reason() {
        let e = Simulator::new("9d", None, None).unwrap_err().to_string();
        assert!(e.contains("9d") && e.contains("north-linac"), "{e}");
        assert!(Simulator::new("pendulum", Some(Path::new("x.csv")), None).is_err());
        assert!(Simulator::new("8d", None, Some(Objective::Reward)).is_err());
        assert!(Simulator::new("pendulum", None, Some(Objective::Heat)).is_err());
        assert!(matches!(
            Simulator::new("8d", Some(Path::new("/nonexistent/table.csv")), None),
            Err(SimulatorError::Registry(RegistryError::Table(_)))
        ));
    }
}
