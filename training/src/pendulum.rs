//! Pendulum-v1's exact kinetic-energy equation in the variables of the learner's library, for
//! the comparison in `equation.txt`.
//!
//! The library sees the observation `(s0, s1, s2) = (cos θ, sin θ, θ̇)` and the actor's action
//! `a0 ∈ [−1, 1]`, which the learner maps to the torque `u = low + (a0 + 1)/2 · (high − low)`
//! (`lcrl_physics::to_env_units`; `u = 2 a0` for Pendulum's `[−2, 2]`). The environment steps
//! `θ̇' = clip(θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt, −8, 8)` and observes the kinetic energy
//! `KE' = ½ I θ̇'²`, so off the clip
//!
//! `KE' = ½ I (s2 + k_s s1 + k_u u)²`, `k_s = 3g/(2l) dt`, `k_u = 3/(m l²) dt`,
//!
//! a quadratic form in `(1, s1, s2, a0)`. With g = 10, m = l = 1, I = 1/3, dt = 0.05 and
//! `u = 2 a0`: `k_s = 0.75`, `k_u u = 0.3 a0` and
//!
//! `KE' = 0.09375 s1² + 0.25 s1·s2 + 0.075 s1·a0 + 0.16667 s2² + 0.1 s2·a0 + 0.015 a0²`.
//!
//! Where the speed is clipped (`|θ̇ + Δθ̇| > 8`, i.e. `KE' > 32/3 J` before the clip) the
//! polynomial overestimates the energy; the constrained runs (`T_max = 2 J`) stay far below.

use lcrl_physics::pendulum::{DT, GRAVITY, INERTIA, LENGTH, MASS};

use lcrl_agents::equation::ExactModel;
use lcrl_agents::library::{CONSTANT_NAME, action_variable_name, state_variable_name};

/// Observation index of `sin θ`.
const SIN: usize = 1;
/// Observation index of `θ̇`.
const SPEED: usize = 2;

/// The exact `KE'` for torque bounds `[low, high]` (the environment's action space), its
/// terms named and ordered as the library names them. Zero coefficients are left out: with
/// symmetric bounds there is no constant and no linear term.
pub fn exact_kinetic_energy(low: f64, high: f64) -> ExactModel {
    let k_s = 3.0 * GRAVITY / (2.0 * LENGTH) * DT;
    let k_u = 3.0 / (MASS * LENGTH * LENGTH) * DT;
    // θ̇' = Σ c_x x over x = (1, s1, s2, a0), in the library's variable order (states first).
    let torque_mid = (low + high) / 2.0;
    let torque_half = (high - low) / 2.0;
    let speed: [(Option<String>, f64); 4] = [
        (None, k_u * torque_mid),
        (Some(state_variable_name(SIN)), k_s),
        (Some(state_variable_name(SPEED)), 1.0),
        (Some(action_variable_name(0)), k_u * torque_half),
    ];
    // ½ I (Σ c_x x)² = Σ_x ½ I c_x² x² + Σ_{x<y} I c_x c_y x·y, in the library's order:
    // by degree, then lexicographically.
    let mut terms = Vec::new();
    let mut push = |name: String, c: f64| {
        if c != 0.0 {
            terms.push((name, c));
        }
    };
    push(
        CONSTANT_NAME.to_string(),
        0.5 * INERTIA * speed[0].1 * speed[0].1,
    );
    for (x, cx) in &speed[1..] {
        if let Some(x) = x {
            push(x.clone(), INERTIA * speed[0].1 * cx);
        }
    }
    for (i, (x, cx)) in speed.iter().enumerate().skip(1) {
        for (y, cy) in &speed[i..] {
            let (Some(x), Some(y)) = (x, y) else { continue };
            if x == y {
                push(format!("{x}^2"), 0.5 * INERTIA * cx * cy);
            } else {
                push(format!("{x}*{y}"), INERTIA * cx * cy);
            }
        }
    }
    ExactModel {
        lhs: "KE'".to_string(),
        terms,
    }
}

#[cfg(test)]
mod tests {
    use lcrl_physics::pendulum::{MAX_SPEED, MAX_TORQUE};
    use lcrl_physics::{Env, Objective, PendulumEnv};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use lcrl_agents::library::{LibraryConfig, PolynomialLibrary};

    #[test]
    fn coefficients_are_the_hand_derived_ones() {
        let model = exact_kinetic_energy(-MAX_TORQUE, MAX_TORQUE);
        assert_eq!(model.lhs, "KE'");
        // ½·(1/3)·0.75², (1/3)·0.75, (1/3)·0.75·0.3, ½·(1/3), (1/3)·0.3, ½·(1/3)·0.3².
        let expected = [
            ("s1^2", 0.09375),
            ("s1*s2", 0.25),
            ("s1*a0", 0.075),
            ("s2^2", 1.0 / 6.0),
            ("s2*a0", 0.1),
            ("a0^2", 0.015),
        ];
        assert_eq!(model.terms.len(), expected.len(), "{model:?}");
        for ((name, c), (want_name, want)) in model.terms.iter().zip(expected) {
            assert_eq!(name, want_name);
            assert!((c - want).abs() < 1e-12, "{name}: {c} vs {want}");
        }
        // Off-centre bounds add the constant and linear terms of the shifted torque.
        let shifted = exact_kinetic_energy(-1.0, 3.0);
        let names: Vec<&str> = shifted.terms.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "1", "s1", "s2", "a0", "s1^2", "s1*s2", "s1*a0", "s2^2", "s2*a0", "a0^2"
            ]
        );
    }

    #[test]
    fn library_with_the_exact_weights_predicts_the_environments_kinetic_energy() {
        let lib = PolynomialLibrary::new(LibraryConfig::pendulum(), 3, 1).unwrap();
        let model = exact_kinetic_energy(-MAX_TORQUE, MAX_TORQUE);
        let w = lib.weights_for_terms(&model.terms).unwrap();
        let mut env = PendulumEnv::new(Objective::Reward, f64::INFINITY, 0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut clipped, mut free) = (0, 0);
        for _ in 0..2000 {
            let theta = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let theta_dot = rng.random_range(-MAX_SPEED..MAX_SPEED);
            let a = rng.random_range(-1.0f32..1.0);
            let obs = env.reset_to(&[theta, theta_dot]).unwrap();
            // The learner's mapping of the action to the torque.
            let u = -MAX_TORQUE + (f64::from(a) + 1.0) / 2.0 * (2.0 * MAX_TORQUE);
            let step = env.step(&[u]).unwrap();
            let ke = step.observables[0];
            let state: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
            let mut pred = [0.0f32];
            lib.predict(&w, &state, &[a], 1, &mut pred).unwrap();
            let unclipped = theta_dot + (15.0 * theta.sin() + 3.0 * u) * DT;
            if unclipped.abs() <= MAX_SPEED {
                free += 1;
                assert!(
                    (f64::from(pred[0]) - ke).abs() < 1e-5 * (1.0 + ke),
                    "θ {theta}, θ̇ {theta_dot}, a {a}: {} vs {ke}",
                    pred[0]
                );
            } else {
                // The clip caps the speed: the polynomial overestimates.
                clipped += 1;
                assert!(f64::from(pred[0]) > ke, "{} vs {ke}", pred[0]);
            }
        }
        assert!(clipped > 0 && free > 1000, "{clipped} clipped, {free} free");
    }
}
