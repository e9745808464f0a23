//! The CEBAF linac environment (docs/physics.md, "Actions, observations, episodes"): an action
//! sets every cavity's gradient at once, the step returns heat, trip and energy, and the
//! episode ends.
//!
//! - Observation: the normalised gradients now set, in [−1, 1]^n.
//! - `reset` draws them uniformly from the unit n-ball ("circle" sampling); `reset_to` sets
//!   them.
//! - `step(a)` clips `a` to [−1, 1]^n, sets `G_i = (a_i + 1)/2 (max_i − min_i) + min_i`, and
//!   returns observables `[E, H, T]`, the objective reward, `C(E)`, `terminated = true` and
//!   `next_obs` = the clipped action (the normalised gradients now set). Stepping again
//!   without a reset starts the next one-step episode from those gradients, as on the real
//!   machine; only the very first step needs a reset.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::cavity::Linac;
use crate::constraint::BandConstraint;
use crate::env::{Env, EnvError, EnvSpec, Objective, Step, check_vector};
use crate::problem::Problem;
use crate::table::table_hash;

/// Names of the observables, in the order of `Step::observables`.
pub const OBSERVABLE_NAMES: [&str; 3] = ["energy", "heat", "trip"];

/// Energy, heat and trip of one configuration, and the gradients it sets.
#[derive(Debug, Clone, PartialEq)]
pub struct Measurement {
    /// Energy gain E, MeV.
    pub energy: f64,
    /// RF heat load H, W.
    pub heat: f64,
    /// Trip rate T, per hour.
    pub trip: f64,
    /// Gradients G, MV/m.
    pub gradients: Vec<f64>,
}

/// One reward component per name: `vector` has two (heat, trip), the others one.
pub fn objective_names(objective: Objective, problem: &Problem) -> Result<Vec<String>, EnvError> {
    let names: &[&str] = match objective {
        Objective::Heat => &["heat"],
        Objective::Trip => &["trip"],
        Objective::Multi => &["multi"],
        Objective::Vector => &["heat", "trip"],
        Objective::Reward => {
            return Err(EnvError::BadObjective {
                objective: objective.name().to_string(),
                problem: problem.name.to_string(),
            });
        }
    };
    Ok(names.iter().map(|s| s.to_string()).collect())
}

pub struct CebafEnv {
    problem: &'static Problem,
    linac: Linac,
    objective: Objective,
    band: BandConstraint,
    spec: EnvSpec,
    rng: ChaCha8Rng,
    /// Normalised gradients now set; `None` until the first reset.
    state: Option<Vec<f64>>,
}

impl CebafEnv {
    /// An environment for `problem` on `linac` (the shipped table, or a user's real one with
    /// the problem's cavity count). `Objective::Reward` is refused: CEBAF has no own reward.
    pub fn new(
        problem: &'static Problem,
        linac: Linac,
        objective: Objective,
        seed: u64,
    ) -> Result<Self, EnvError> {
        if linac.len() != problem.cavities {
            return Err(EnvError::TableSize {
                problem: problem.name.to_string(),
                expected: problem.cavities,
                got: linac.len(),
            });
        }
        let n = linac.len();
        let band = problem.band();
        let spec = EnvSpec {
            problem: problem.name.to_string(),
            obs_dim: n,
            action_dim: n,
            observable_names: OBSERVABLE_NAMES.iter().map(|s| s.to_string()).collect(),
            objective_names: objective_names(objective, problem)?,
            action_low: vec![-1.0; n],
            action_high: vec![1.0; n],
            episode_len: 1,
            constraint: band,
            table_hash: table_hash(&linac),
        };
        Ok(Self {
            problem,
            linac,
            objective,
            band,
            spec,
            rng: ChaCha8Rng::seed_from_u64(seed),
            state: None,
        })
    }

    pub fn problem(&self) -> &'static Problem {
        self.problem
    }

    pub fn linac(&self) -> &Linac {
        &self.linac
    }

    pub fn objective(&self) -> Objective {
        self.objective
    }

    /// The normalised gradients now set; `None` before the first reset.
    pub fn observation(&self) -> Option<&[f64]> {
        self.state.as_deref()
    }

    /// Energy, heat and trip of the configuration `action` would set (clipped to [−1, 1]),
    /// without changing the environment. Wrong length or non-finite components are errors.
    pub fn measure(&self, action: &[f64]) -> Result<Measurement, EnvError> {
        check_vector("action", action, self.linac.len())?;
        let gradients = self.linac.gradients_from_actions(action);
        Ok(Measurement {
            energy: self.linac.energy(&gradients),
            heat: self.linac.heat(&gradients),
            trip: self.linac.trip_rate(&gradients),
            gradients,
        })
    }

    /// A point uniform in the unit n-ball: the first n components of a uniform point on the
    /// (n+1)-sphere in n+2 dimensions (a normalised Gaussian vector).
    fn circle_sample(&mut self) -> Vec<f64> {
        let n = self.linac.len();
        loop {
            let z: Vec<f64> = (0..n + 2)
                .map(|_| self.rng.sample(StandardNormal))
                .collect();
            let norm = z.iter().map(|x| x * x).sum::<f64>().sqrt();
            // An all-zero draw has probability zero; draw again rather than divide by it.
            if norm > 0.0 {
                return z[..n].iter().map(|x| x / norm).collect();
            }
        }
    }
}

impl Env for CebafEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let obs = self.circle_sample();
        self.state = Some(obs.clone());
        Ok(obs)
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
        check_vector("state", state, self.linac.len())?;
        if let Some((index, &value)) = state.iter().enumerate().find(|(_, x)| x.abs() > 1.0) {
            return Err(EnvError::OutOfRange {
                what: "state",
                index,
                value,
                low: -1.0,
                high: 1.0,
            });
        }
        self.state = Some(state.to_vec());
        Ok(state.to_vec())
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if self.state.is_none() {
            return Err(EnvError::NotReset);
        }
        let m = self.measure(action)?;
        let reward = self
            .problem
            .objective_reward(self.objective, m.heat, m.trip)?;
        let next_obs: Vec<f64> = action.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
        self.state = Some(next_obs.clone());
        Ok(Step {
            next_obs,
            reward,
            constraint: self.band.value(m.energy),
            terminated: true,
            truncated: false,
            observables: vec![m.energy, m.heat, m.trip],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cavity::CavityType;
    use crate::table::parse_table;

    /// Cavity A: C20 (min 3), l = 0.5 m, R = 1000 Ω/m, constant Q = 1e10, trips with
    /// B = 2, F = 10, max 8. Cavity B: C100 (min 5), l = 0.7 m, R = 1250 Ω/m,
    /// Q(G) = 8e9 − 1e7 G², never trips, hardware max 21 but operational max 19.
    const TWO: &str = "cavity_id,type,length,shunt_impedance,Q0,c2,c1,c0,trip_slope,trip_offset,max_gset,ops_gset_max\n\
        A,C20,0.5,1000,1e10,,,,2,10,8,\n\
        B,C100,0.7,1250,8e9,-1e7,0,8e9,,,21,19\n";

    /// A 2-cavity problem to run the environment on (energy band 15 ± 1 MeV, box
    /// heat [40, 60] W, trip [0, 1e-4] /h).
    static TWO_PROBLEM: Problem = Problem {
        name: "two",
        cavities: 2,
        energy_target: 15.0,
        energy_half_width: 1.0,
        hv_ref: [60.0, 1e-4],
        hv_ideal: [40.0, 0.0],
    };

    fn two_env(objective: Objective) -> CebafEnv {
        let linac = parse_table(TWO, "two.csv").unwrap();
        CebafEnv::new(&TWO_PROBLEM, linac, objective, 7).unwrap()
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1.0)
    }

    #[test]
    fn gradient_map_at_minus_one_zero_one() {
        let env = two_env(Objective::Heat);
        let g = |a: [f64; 2]| env.measure(&a).unwrap().gradients;
        // A spans [3, 8], B spans [5, 19] (the operational maximum, not 21).
        assert_eq!(g([-1.0, -1.0]), vec![3.0, 5.0]);
        assert_eq!(g([0.0, 0.0]), vec![5.5, 12.0]);
        assert_eq!(g([1.0, 1.0]), vec![8.0, 19.0]);
        // Clipped outside [-1, 1].
        assert_eq!(g([-3.0, 7.0]), vec![3.0, 19.0]);
        let back = env.linac().actions_from_gradients(&[5.5, 12.0]);
        assert_eq!(back, vec![0.0, 0.0]);
    }

    #[test]
    fn heat_trip_and_energy_by_hand() {
        let env = two_env(Objective::Heat);
        // a = (0, 1): G_A = 5.5 MV/m, G_B = 19 MV/m.
        let m = env.measure(&[0.0, 1.0]).unwrap();
        // E = 5.5·0.5 + 19·0.7 = 2.75 + 13.3.
        assert!(close(m.energy, 16.05, 1e-12), "{}", m.energy);
        // H_A = 5.5²·0.5·1e12 / (1000·1e10) = 15.125e12 / 1e13 = 1.5125 W (constant Q).
        // Q_B(19) = 8e9 − 1e7·361 = 4.39e9; H_B = 361·0.7·1e12 / (1250·4.39e9)
        //         = 252.7e12 / 5.4875e12 = 46.05011389521640 W.
        assert!(
            close(m.heat, 1.5125 + 46.050_113_895_216_4, 1e-12),
            "{}",
            m.heat
        );
        // T_A = 3600·exp(−10.268 + 2·(5.5 − 10)) = 3600·exp(−19.268); B never trips.
        let t_a = 3600.0 * (-19.268f64).exp();
        assert!(close(m.trip, t_a, 1e-12), "{}", m.trip);
        // At the top of A: T_A = 3600·exp(−10.268 + 2·(8 − 10)) = 3600·exp(−14.268).
        let top = env.measure(&[1.0, -1.0]).unwrap();
        assert!(close(top.trip, 3600.0 * (-14.268f64).exp(), 1e-12));
        // B at its minimum, 5 MV/m: Q = 8e9 − 2.5e8 = 7.75e9, H_B = 25·0.7e12 / (1250·7.75e9).
        let h_a = 64.0 * 0.5e12 / 1e13;
        assert!(close(top.heat, h_a + 17.5e12 / 9.6875e12, 1e-12));
    }

    #[test]
    fn a_step_agrees_with_the_formulas() {
        let a = [0.3, -0.6];
        // G_A = 1.3/2·5 + 3 = 6.25; G_B = 0.4/2·14 + 5 = 7.8.
        let (ga, gb) = (6.25, 7.8);
        let e = 0.5 * ga + 0.7 * gb;
        let h = ga * ga * 0.5e12 / (1000.0 * 1e10)
            + gb * gb * 0.7e12 / (1250.0 * (8e9 - 1e7 * gb * gb));
        let t = 3600.0 * (-10.268 + 2.0 * (ga - 10.0f64)).exp();
        let (hn, tn) = ((h - 40.0) / 20.0, t / 1e-4);
        // E = 8.585 is below the band [14, 16]: C = −5 (14 − E).
        let c = -5.0 * (14.0 - e);

        for (objective, want) in [
            (Objective::Heat, vec![-hn]),
            (Objective::Trip, vec![-tn]),
            (Objective::Multi, vec![-0.5 * (hn + tn)]),
            (Objective::Vector, vec![-hn, -tn]),
        ] {
            let mut env = two_env(objective);
            assert!(matches!(env.step(&a), Err(EnvError::NotReset)));
            env.reset(Some(1)).unwrap();
            let s = env.step(&a).unwrap();
            assert_eq!(s.reward.len(), want.len());
            for (r, w) in s.reward.iter().zip(&want) {
                assert!(close(*r, *w, 1e-12), "{objective:?}: {r} vs {w}");
            }
            assert!(close(s.constraint, c, 1e-12));
            assert_eq!(s.observables.len(), 3);
            assert!(close(s.observables[0], e, 1e-12));
            assert!(close(s.observables[1], h, 1e-12));
            assert!(close(s.observables[2], t, 1e-12));
            assert!(s.terminated && !s.truncated && s.done());
            assert_eq!(s.next_obs, a.to_vec());
            assert_eq!(env.spec().objective_names.len(), want.len());
        }

        // Inside the band the constraint is zero; clipped actions give clipped next_obs.
        let mut env = two_env(Objective::Heat);
        env.reset(None).unwrap();
        let s = env.step(&[2.0, 0.25]).unwrap();
        // G = (8, 13.75): E = 4 + 9.625 = 13.625, below 14: C = −5·0.375.
        assert!(close(s.constraint, -1.875, 1e-12));
        assert_eq!(s.next_obs, vec![1.0, 0.25]);
        assert_eq!(env.observation(), Some(&[1.0, 0.25][..]));
        let s = env.step(&[1.0, 0.4]).unwrap();
        // G = (8, 14.8): E = 4 + 10.36 = 14.36, inside.
        assert_eq!(s.constraint, 0.0);
    }

    #[test]
    fn bad_actions_and_states_are_refused() {
        let mut env = two_env(Objective::Multi);
        env.reset(Some(0)).unwrap();
        assert!(matches!(
            env.step(&[0.0]),
            Err(EnvError::WrongLength {
                expected: 2,
                got: 1,
                ..
            })
        ));
        assert!(matches!(
            env.step(&[0.0, f64::NAN]),
            Err(EnvError::NonFinite { index: 1, .. })
        ));
        assert!(matches!(
            env.measure(&[f64::INFINITY, 0.0]),
            Err(EnvError::NonFinite { index: 0, .. })
        ));
        assert!(matches!(
            env.reset_to(&[0.0, 1.5]),
            Err(EnvError::OutOfRange { index: 1, .. })
        ));
        assert!(matches!(
            env.reset_to(&[f64::NAN, 0.0]),
            Err(EnvError::NonFinite { index: 0, .. })
        ));
        assert_eq!(env.reset_to(&[-1.0, 0.5]).unwrap(), vec![-1.0, 0.5]);
        assert_eq!(env.observation(), Some(&[-1.0, 0.5][..]));

        let linac = parse_table(TWO, "two.csv").unwrap();
        let p8 = Problem::by_name("8d").unwrap();
        assert!(matches!(
            CebafEnv::new(p8, linac.clone(), Objective::Heat, 0),
            Err(EnvError::TableSize {
                expected: 8,
                got: 2,
                ..
            })
        ));
        assert!(matches!(
            CebafEnv::new(&TWO_PROBLEM, linac, Objective::Reward, 0),
            Err(EnvError::BadObjective { .. })
        ));
    }

    #[test]
    fn circle_resets_are_uniform_in_the_unit_ball_and_reproducible() {
        let p = Problem::by_name("8d").unwrap();
        let mut env = CebafEnv::new(p, p.shipped_table().unwrap(), Objective::Heat, 0).unwrap();
        let first = env.reset(Some(3)).unwrap();
        let second = env.reset(None).unwrap();
        assert_ne!(first, second);
        assert_eq!(env.reset(Some(3)).unwrap(), first);
        assert_eq!(env.reset(None).unwrap(), second);
        assert_ne!(env.reset(Some(4)).unwrap(), first);
        // Two environments built with the same seed draw the same sequence.
        let mut other = CebafEnv::new(p, p.shipped_table().unwrap(), Objective::Trip, 9).unwrap();
        let mut again = CebafEnv::new(p, p.shipped_table().unwrap(), Objective::Trip, 9).unwrap();
        assert_eq!(other.reset(None).unwrap(), again.reset(None).unwrap());

        // Uniform in the 8-ball: P(r ≤ x) = x⁸, so r⁸ is U[0, 1] (mean 1/2, sd 1/√12).
        let samples = 4000;
        let mut mean = 0.0;
        let mut per_axis = [0.0; 8];
        for _ in 0..samples {
            let x = env.reset(None).unwrap();
            assert_eq!(x.len(), 8);
            let r = x.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!(r < 1.0);
            mean += r.powi(8) / samples as f64;
            for (s, v) in per_axis.iter_mut().zip(&x) {
                *s += v / samples as f64;
            }
        }
        let sd_of_mean = (1.0f64 / 12.0).sqrt() / (samples as f64).sqrt();
        assert!((mean - 0.5).abs() < 4.0 * sd_of_mean, "{mean}");
        // Centred on every axis (each component has variance 1/(n+2) = 0.1).
        for s in per_axis {
            assert!(
                s.abs() < 4.0 * (0.1f64 / samples as f64).sqrt(),
                "{per_axis:?}"
            );
        }
    }

    #[test]
    fn spec_names_the_observables_objectives_and_table() {
        let env = two_env(Objective::Vector);
        let spec = env.spec();
        assert_eq!(spec.problem, "two");
        assert_eq!((spec.obs_dim, spec.action_dim, spec.episode_len), (2, 2, 1));
        assert_eq!(spec.observable_names, ["energy", "heat", "trip"]);
        assert_eq!(spec.objective_names, ["heat", "trip"]);
        assert_eq!(
            (spec.action_low.clone(), spec.action_high.clone()),
            (vec![-1.0; 2], vec![1.0; 2])
        );
        assert_eq!(spec.constraint, TWO_PROBLEM.band());
        assert_eq!(spec.table_hash, table_hash(env.linac()));
        assert_eq!(two_env(Objective::Multi).spec().objective_names, ["multi"]);
        assert_eq!(env.linac().cavities[1].kind, CavityType::C100);
    }
}
