//! Pendulum-v1, the paper's supplementary benchmark, step for step as Gymnasium's
//! `gymnasium/envs/classic_control/pendulum.py` wrapped in its 200-step `TimeLimit`, plus the
//! kinetic-energy observable and its constraint (docs/pendulum.md).
//!
//! Action scaling: the action space is Gymnasium's, torque `u ∈ [−2, 2]` (`action_low/high`
//! in the spec), and out-of-range torques are clipped to ±2 as Gymnasium does. The agents'
//! actors output `[−1, 1]` (tanh); the learner scales by the spec's bounds, so this
//! environment and Gymnasium's agree on every step given the same torque.
//!
//! Precision: everything is `f64`. Gymnasium keeps the state in float64 but returns float32
//! observations, so the two agree to about 1e-6 (float32 rounding), not bit for bit. The
//! reset draws come from `ChaCha8Rng`, not NumPy's PCG64: the distributions match, the
//! sequences for a given seed do not.

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::constraint::BandConstraint;
use crate::env::{Env, EnvError, EnvSpec, Objective, Step, check_vector};

/// Gravitational acceleration (Gymnasium's default `g = 10`).
pub const GRAVITY: f64 = 10.0;
/// Pendulum mass.
pub const MASS: f64 = 1.0;
/// Pendulum length.
pub const LENGTH: f64 = 1.0;
/// Integration step, s.
pub const DT: f64 = 0.05;
/// Angular speed limit, rad/s.
pub const MAX_SPEED: f64 = 8.0;
/// Torque limit: the action space is `[−MAX_TORQUE, MAX_TORQUE]`.
pub const MAX_TORQUE: f64 = 2.0;
/// Steps per episode (Gymnasium's registered `max_episode_steps`).
pub const EPISODE_LEN: usize = 200;
/// Default kinetic-energy bound of the constraint.
pub const DEFAULT_T_MAX: f64 = 2.0;
/// Penalty slope above the kinetic-energy bound.
pub const CONSTRAINT_WEIGHT: f64 = 5.0;
/// Problem name the env-server and the handshake use.
pub const PROBLEM_NAME: &str = "pendulum";

/// Moment of inertia of a uniform rod about its end, `m l² / 3`.
pub const INERTIA: f64 = MASS * LENGTH * LENGTH / 3.0;

/// Angle wrapped into `[−π, π)`, as Gymnasium's `angle_normalize` (Python's `%` is a floor
/// modulo, hence `rem_euclid`).
pub fn angle_normalize(theta: f64) -> f64 {
    (theta + PI).rem_euclid(2.0 * PI) - PI
}

/// The swing-up pendulum with a kinetic-energy constraint.
#[derive(Debug, Clone)]
pub struct PendulumEnv {
    spec: EnvSpec,
    rng: ChaCha8Rng,
    /// `[θ, θ̇]`; `None` before the first reset.
    state: Option<[f64; 2]>,
    steps: usize,
}

impl PendulumEnv {
    /// A pendulum whose constraint bounds the kinetic energy by `t_max`
    /// ([`DEFAULT_T_MAX`] in the paper's setting; `f64::INFINITY` turns it off).
    /// Only [`Objective::Reward`] is defined here.
    pub fn new(objective: Objective, t_max: f64, seed: u64) -> Result<Self, EnvError> {
        if objective != Objective::Reward {
            return Err(EnvError::BadObjective {
                objective: objective.name().to_string(),
                problem: PROBLEM_NAME.to_string(),
            });
        }
        if t_max.is_nan() {
            return Err(EnvError::NonFinite {
                what: "t_max",
                index: 0,
                value: t_max,
            });
        }
        let spec = EnvSpec {
            problem: PROBLEM_NAME.to_string(),
            obs_dim: 3,
            action_dim: 1,
            observable_names: vec!["kinetic_energy".to_string()],
            objective_names: vec!["reward".to_string()],
            action_low: vec![-MAX_TORQUE],
            action_high: vec![MAX_TORQUE],
            episode_len: EPISODE_LEN,
            constraint: BandConstraint {
                observable: 0,
                lower: f64::NEG_INFINITY,
                upper: t_max,
                weight: CONSTRAINT_WEIGHT,
            },
            // No table: the hash identifies the physics constants and the bound instead.
            table_hash: physics_hash(t_max),
        };
        Ok(Self {
            spec,
            rng: ChaCha8Rng::seed_from_u64(seed),
            state: None,
            steps: 0,
        })
    }

    /// `[θ, θ̇]` now, or `None` before the first reset.
    pub fn state(&self) -> Option<[f64; 2]> {
        self.state
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    fn observe(state: [f64; 2]) -> Vec<f64> {
        let [theta, theta_dot] = state;
        vec![theta.cos(), theta.sin(), theta_dot]
    }
}

/// FNV-1a over the constants' bit patterns: stable across runs and platforms.
fn physics_hash(t_max: f64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in [
        GRAVITY,
        MASS,
        LENGTH,
        DT,
        MAX_SPEED,
        MAX_TORQUE,
        t_max,
        CONSTRAINT_WEIGHT,
    ] {
        for b in x.to_bits().to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h ^ EPISODE_LEN as u64
}

impl Env for PendulumEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let theta = self.rng.random_range(-PI..PI);
        let theta_dot = self.rng.random_range(-1.0..1.0);
        let state = [theta, theta_dot];
        self.state = Some(state);
        self.steps = 0;
        Ok(Self::observe(state))
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
        check_vector("state", state, 2)?;
        // Gymnasium never clips the state; neither do we, so any [θ, θ̇] can be replayed.
        let state = [state[0], state[1]];
        self.state = Some(state);
        self.steps = 0;
        Ok(Self::observe(state))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        check_vector("action", action, 1)?;
        // An ended episode needs a reset, as Gymnasium's order enforcing asks.
        let [theta, theta_dot] = match self.state {
            Some(s) if self.steps < EPISODE_LEN => s,
            _ => return Err(EnvError::NotReset),
        };
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);

        // The cost is charged on the state before the step.
        let cost = angle_normalize(theta).powi(2) + 0.1 * theta_dot.powi(2) + 0.001 * u * u;

        let accel =
            3.0 * GRAVITY / (2.0 * LENGTH) * theta.sin() + 3.0 / (MASS * LENGTH * LENGTH) * u;
        let new_theta_dot = (theta_dot + accel * DT).clamp(-MAX_SPEED, MAX_SPEED);
        let new_theta = theta + new_theta_dot * DT;
        let next = [new_theta, new_theta_dot];
        self.state = Some(next);
        self.steps += 1;

        let kinetic_energy = 0.5 * INERTIA * new_theta_dot * new_theta_dot;
        Ok(Step {
            next_obs: Self::observe(next),
            reward: vec![-cost],
            constraint: self.spec.constraint.value(kinetic_energy),
            terminated: false,
            truncated: self.steps == EPISODE_LEN,
            observables: vec![kinetic_energy],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gymnasium's step written out from the spec, independently of the code above.
    fn reference_step(th: f64, thdot: f64, u_raw: f64) -> (f64, f64, f64, f64) {
        let u = u_raw.clamp(-2.0, 2.0);
        let two_pi = 2.0 * std::f64::consts::PI;
        let mut wrapped = (th + std::f64::consts::PI) % two_pi;
        if wrapped < 0.0 {
            wrapped += two_pi;
        }
        let wrapped = wrapped - std::f64::consts::PI;
        let cost = wrapped * wrapped + 0.1 * thdot * thdot + 0.001 * u * u;
        let g = 10.0;
        let l = 1.0;
        let m = 1.0;
        let dt = 0.05;
        let mut new_thdot = thdot + (3.0 * g / (2.0 * l) * th.sin() + 3.0 / (m * l * l) * u) * dt;
        new_thdot = new_thdot.clamp(-8.0, 8.0);
        let new_th = th + new_thdot * dt;
        (
            new_th,
            new_thdot,
            -cost,
            0.5 * (m * l * l / 3.0) * new_thdot * new_thdot,
        )
    }

    #[test]
    fn angle_normalize_wraps_into_minus_pi_to_pi() {
        for (x, want) in [
            (0.0, 0.0),
            (3.5 * PI, -0.5 * PI),
            (-3.5 * PI, 0.5 * PI),
            (PI, -PI),
        ] {
            assert!(
                (angle_normalize(x) - want).abs() < 1e-12,
                "{x}: {}",
                angle_normalize(x)
            );
        }
    }

    #[test]
    fn fixed_action_sequence_matches_the_spec_equations() {
        let mut env = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 0).unwrap();
        // Start past π with a fast spin so the speed clip and the angle wrap both engage.
        let (mut th, mut thdot) = (3.0, 7.5);
        let obs = env.reset_to(&[th, thdot]).unwrap();
        assert_eq!(obs, vec![th.cos(), th.sin(), thdot]);
        let actions = [
            0.5, 3.0, -7.0, 2.0, -2.0, 1.25, 0.0, -0.3, 5.0, 5.0, 5.0, -1.9,
        ];
        let mut saw_clip = false;
        let mut saw_wrap = false;
        let mut saw_violation = false;
        for &u in actions.iter().cycle().take(60) {
            let (nth, nthdot, reward, ke) = reference_step(th, thdot, u);
            let step = env.step(&[u]).unwrap();
            assert!((step.reward[0] - reward).abs() < 1e-12);
            assert!((step.next_obs[0] - nth.cos()).abs() < 1e-12);
            assert!((step.next_obs[1] - nth.sin()).abs() < 1e-12);
            assert!((step.next_obs[2] - nthdot).abs() < 1e-12);
            assert!((step.observables[0] - ke).abs() < 1e-12);
            let penalty = if ke > 2.0 { -5.0 * (ke - 2.0) } else { 0.0 };
            assert!((step.constraint - penalty).abs() < 1e-12);
            assert!(!step.terminated && !step.truncated);
            saw_clip |= nthdot.abs() == 8.0;
            saw_wrap |= th.abs() > PI;
            saw_violation |= penalty < 0.0;
            th = nth;
            thdot = nthdot;
        }
        assert!(
            saw_clip && saw_wrap && saw_violation,
            "{saw_clip} {saw_wrap} {saw_violation}"
        );
        let [s_th, s_thdot] = env.state().unwrap();
        assert!((s_th - th).abs() < 1e-9 && (s_thdot - thdot).abs() < 1e-12);
    }

    #[test]
    fn worst_case_cost_is_gymnasiums_documented_minimum_reward() {
        // Gymnasium's docs: the minimum reward is −(π² + 0.1·8² + 0.001·2²) = −16.2736044.
        let mut env = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 0).unwrap();
        env.reset_to(&[PI, 8.0]).unwrap();
        assert!((env.step(&[2.0]).unwrap().reward[0] + 16.273_604_4).abs() < 1e-6);
    }

    #[test]
    fn torque_beyond_the_limit_acts_as_the_limit() {
        let mut a = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 0).unwrap();
        let mut b = a.clone();
        a.reset_to(&[0.4, -0.2]).unwrap();
        b.reset_to(&[0.4, -0.2]).unwrap();
        assert_eq!(a.step(&[9.0]).unwrap(), b.step(&[2.0]).unwrap());
    }

    #[test]
    fn episodes_are_truncated_at_exactly_200_steps() {
        let mut env = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 1).unwrap();
        env.reset(Some(5)).unwrap();
        for i in 1..=200 {
            let step = env.step(&[0.1]).unwrap();
            assert!(!step.terminated);
            assert_eq!(step.truncated, i == 200, "step {i}");
        }
        assert!(matches!(env.step(&[0.1]), Err(EnvError::NotReset)));
        env.reset(None).unwrap();
        assert!(!env.step(&[0.1]).unwrap().truncated);
    }

    #[test]
    fn resets_are_reproducible_by_seed_and_within_range() {
        let mut a = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 0).unwrap();
        let mut b = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 99).unwrap();
        assert_eq!(a.reset(Some(3)).unwrap(), b.reset(Some(3)).unwrap());
        assert_eq!(a.reset(None).unwrap(), b.reset(None).unwrap());
        assert_ne!(a.reset(Some(3)).unwrap(), a.reset(Some(4)).unwrap());
        let (mut min_th, mut max_th) = (f64::MAX, f64::MIN);
        for _ in 0..2000 {
            let obs = a.reset(None).unwrap();
            let [th, thdot] = a.state().unwrap();
            assert!((-PI..PI).contains(&th) && (-1.0..1.0).contains(&thdot));
            assert_eq!(obs, vec![th.cos(), th.sin(), thdot]);
            min_th = min_th.min(th);
            max_th = max_th.max(th);
        }
        // The draws cover the range, not just a corner of it.
        assert!(min_th < -3.0 && max_th > 3.0);
    }

    #[test]
    fn errors_for_bad_objective_input_and_stepping_before_reset() {
        for objective in [
            Objective::Heat,
            Objective::Trip,
            Objective::Multi,
            Objective::Vector,
        ] {
            assert!(matches!(
                PendulumEnv::new(objective, DEFAULT_T_MAX, 0),
                Err(EnvError::BadObjective { .. })
            ));
        }
        let mut env = PendulumEnv::new(Objective::Reward, DEFAULT_T_MAX, 0).unwrap();
        assert!(matches!(env.step(&[0.0]), Err(EnvError::NotReset)));
        env.reset(Some(0)).unwrap();
        assert!(matches!(
            env.step(&[f64::NAN]),
            Err(EnvError::NonFinite { .. })
        ));
        assert!(matches!(
            env.step(&[0.0, 1.0]),
            Err(EnvError::WrongLength { .. })
        ));
        assert!(matches!(
            env.reset_to(&[0.0]),
            Err(EnvError::WrongLength { .. })
        ));
        let spec = env.spec();
        assert_eq!((spec.action_low[0], spec.action_high[0]), (-2.0, 2.0));
        assert_eq!(spec.constraint.upper, DEFAULT_T_MAX);
        assert_ne!(
            spec.table_hash,
            PendulumEnv::new(Objective::Reward, 3.0, 0)
                .unwrap()
                .spec()
                .table_hash
        );
    }
}
