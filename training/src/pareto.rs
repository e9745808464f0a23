//! Evaluation of the conditional multi-objective policies `π(s | α)` (the paper's section
//! "Multi-objective CEBAF optimization" and, in its Supplementary Information, "Quantifying
//! Pareto front coverage for multi-objective RL"): the deterministic policy at evenly spaced
//! preferences `α = (u, 1 − u)`, `u = 0, 1/(n−1), …, 1`, each from its own start state of a
//! fixed seeded set; the configurations inside the true energy band; their Pareto front in
//! (heat, trip), both minimised; and its normalised hypervolume NH with the problem's
//! reference and ideal points ([`crate::hypervolume`]). The reference optimiser's front and
//! its NH are what a policy's front is measured against.

use std::fmt::Write as _;

use lcrl_nn::Mlp;
use lcrl_physics::optimum::{Configuration, OptimumError, reference_optimum};
use lcrl_physics::{BandConstraint, Env, EnvError, Linac, Problem};

use crate::hypervolume::{normalised_hypervolume, pareto_front};

/// The paper's number of evaluation preferences.
pub const DEFAULT_PREFERENCES: usize = 500;

#[derive(Debug, thiserror::Error)]
pub enum ParetoError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Nn(#[from] lcrl_nn::NnError),
    #[error(transparent)]
    Optimum(#[from] OptimumError),
    #[error("{0}")]
    Shape(String),
}

/// One evaluation preference's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyPoint {
    /// The preference `α = (u, 1 − u)` on (heat, trip).
    pub u: f64,
    pub heat: f64,
    pub trip: f64,
    pub energy: f64,
    /// Inside the true (not the training-narrowed) energy band.
    pub in_band: bool,
    /// `α · r`, the scalarised reward the policy was asked to maximise (without penalty).
    pub scalarised_reward: f64,
}

/// The policy's points at every evaluation preference and their in-band Pareto front.
#[derive(Debug, Clone, PartialEq)]
pub struct ParetoEvaluation {
    /// One point per preference, in increasing `u`.
    pub points: Vec<PolicyPoint>,
    /// The start states (`points.len() × state_dim`, without α) and the policy's actions
    /// there (`points.len() × action_dim`, normalised units), for surrogate diagnostics.
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    /// Pareto front of the in-band points, `(heat, trip)` sorted by heat.
    pub front: Vec<[f64; 2]>,
    /// Normalised hypervolume of `front` (0 when no point is in band).
    pub nh: f64,
}

impl ParetoEvaluation {
    pub fn in_band_fraction(&self) -> f64 {
        let inside = self.points.iter().filter(|p| p.in_band).count();
        inside as f64 / self.points.len().max(1) as f64
    }

    /// Whether an in-band point lies on the front.
    pub fn on_front(&self, p: &PolicyPoint) -> bool {
        p.in_band && self.front.contains(&[p.heat, p.trip])
    }

    /// `front.csv`: `heat,trip,u,on_front` for every in-band point, in increasing `u`;
    /// `on_front` is 1 for the points of the Pareto front, else 0.
    pub fn front_csv(&self) -> String {
        let mut out = String::from("heat,trip,u,on_front\n");
        for p in self.points.iter().filter(|p| p.in_band) {
            // Shortest round-trip decimal, so the file reproduces NH exactly.
            let _ = writeln!(
                out,
                "{},{},{},{}",
                p.heat,
                p.trip,
                p.u,
                u8::from(self.on_front(p))
            );
        }
        out
    }
}

/// The evaluation preferences `u_k = k / (n − 1)`, `k = 0..n` (0 and 1 included).
pub fn preference_grid(n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![0.5],
        _ => (0..n).map(|k| k as f64 / (n - 1) as f64).collect(),
    }
}

/// Index of a named observable.
fn observable_index(env: &dyn Env, name: &str) -> Result<usize, ParetoError> {
    env.spec()
        .observable_names
        .iter()
        .position(|n| n == name)
        .ok_or_else(|| {
            ParetoError::Shape(format!(
                "the environment has no {name:?} observable (it has {:?})",
                env.spec().observable_names
            ))
        })
}

/// The deterministic policy `π(s | α)` at `preferences` evenly spaced `α = (u, 1 − u)`; the
/// start state of preference k is `env.reset(Some(seed + k))`, so every evaluation (and every
/// trial with the same `seed`) sees the same states. `band` is the true energy band.
pub fn evaluate_front(
    env: &mut dyn Env,
    policy: &Mlp,
    problem: &Problem,
    band: &BandConstraint,
    seed: u64,
    preferences: usize,
) -> Result<ParetoEvaluation, ParetoError> {
    let spec = env.spec().clone();
    if spec.objective_names.len() != 2 {
        return Err(ParetoError::Shape(format!(
            "a Pareto evaluation needs the two-component (heat, trip) reward, the environment \
             gives {:?}",
            spec.objective_names
        )));
    }
    let (sd, ad) = (spec.obs_dim, spec.action_dim);
    let (input, output) = (policy.layout().input_dim(), policy.layout().output_dim());
    if input != sd + 2 || output != ad {
        return Err(ParetoError::Shape(format!(
            "a conditional policy for {sd} states and 2 preference weights reads {} values and \
             writes {ad}; this one reads {input} and writes {output}",
            sd + 2
        )));
    }
    let (heat_k, trip_k) = (
        observable_index(env, "heat")?,
        observable_index(env, "trip")?,
    );
    let energy_k = band.observable;
    let grid = preference_grid(preferences);
    let mut eval = ParetoEvaluation {
        points: Vec::with_capacity(grid.len()),
        states: Vec::with_capacity(grid.len() * sd),
        actions: Vec::with_capacity(grid.len() * ad),
        front: Vec::new(),
        nh: 0.0,
    };
    let (mut conditioned, mut action, mut env_action) =
        (Vec::with_capacity(sd + 2), vec![0.0f32; ad], Vec::new());
    for (k, &u) in grid.iter().enumerate() {
        let alpha = [u as f32, (1.0 - u) as f32];
        let obs = env.reset(Some(seed.wrapping_add(k as u64)))?;
        conditioned.clear();
        conditioned.extend(obs.iter().map(|&x| x as f32));
        eval.states.extend_from_slice(&conditioned);
        conditioned.extend_from_slice(&alpha);
        policy.act(&conditioned, &mut action)?;
        lcrl_physics::to_env_units(
            &action,
            &spec.action_low,
            &spec.action_high,
            &mut env_action,
        );
        let step = env.step(&env_action)?;
        let o = |i: usize| {
            step.observables.get(i).copied().ok_or_else(|| {
                ParetoError::Shape(format!(
                    "a step returned {} observables, observable {i} was expected",
                    step.observables.len()
                ))
            })
        };
        let energy = o(energy_k)?;
        eval.points.push(PolicyPoint {
            u,
            heat: o(heat_k)?,
            trip: o(trip_k)?,
            energy,
            in_band: band.contains(energy),
            scalarised_reward: step
                .reward
                .iter()
                .zip(alpha)
                .map(|(&r, w)| f64::from(w) * r)
                .sum(),
        });
        eval.actions.extend_from_slice(&action);
    }
    let inside: Vec<[f64; 2]> = eval
        .points
        .iter()
        .filter(|p| p.in_band)
        .map(|p| [p.heat, p.trip])
        .collect();
    eval.front = pareto_front(&inside);
    eval.nh = normalised_hypervolume(&eval.front, problem.hv_ref, problem.hv_ideal);
    Ok(eval)
}

/// The reference optimiser's front (from `points` weighted sums) and its NH.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimumFront {
    pub configurations: Vec<Configuration>,
    pub nh: f64,
}

impl OptimumFront {
    /// `optimum_front.csv`: `heat,trip,energy` per front configuration, sorted by heat.
    pub fn csv(&self) -> String {
        crate::metrics::csv_text(
            &["heat", "trip", "energy"],
            self.configurations
                .iter()
                .map(|c| [c.heat, c.trip, c.energy].map(|x| x.to_string())),
        )
    }
}

/// The reference optimiser's Pareto front of `problem` on `linac` and its NH.
pub fn optimum_front(
    problem: &Problem,
    linac: &Linac,
    points: usize,
) -> Result<OptimumFront, ParetoError> {
    let configurations = reference_optimum(problem, linac, points)?.front;
    let nh = front_nh(
        &configurations
            .iter()
            .map(|c| [c.heat, c.trip])
            .collect::<Vec<_>>(),
        problem,
    );
    Ok(OptimumFront { configurations, nh })
}

/// NH of (heat, trip) points in `problem`'s hypervolume box.
pub fn front_nh(points: &[[f64; 2]], problem: &Problem) -> f64 {
    normalised_hypervolume(points, problem.hv_ref, problem.hv_ideal)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hypervolume::hypervolume_2d;
    use lcrl_nn::{Activation, Layout};
    use lcrl_physics::Objective;
    use lcrl_physics::registry::{EnvOptions, build_env};

    fn eight_d() -> (&'static Problem, Linac) {
        let p = Problem::by_name("8d").expect("8d");
        (p, p.shipped_table().expect("shipped table"))
    }

    #[test]
    fn grid_is_evenly_spaced_with_both_ends() {
        let g = preference_grid(500);
        assert_eq!(g.len(), 500);
        assert_eq!((g[0], g[499]), (0.0, 1.0));
        for w in g.windows(2) {
            assert!((w[1] - w[0] - 1.0 / 499.0).abs() < 1e-12);
        }
        assert!(preference_grid(0).is_empty());
    }

    /// The optimiser's front on 8d: its two ends are the problem's single-objective optima
    /// (docs/tables.md: 20.90 W at 0.036 /h, 0.0165 /h at 22.28 W), it is non-dominated, and its
    /// NH is bounded above by the box corner the ends leave uncovered and below by the
    /// staircase of its two ends alone.
    #[test]
    fn optimum_front_nh_on_8d_is_sensible() {
        let (p, linac) = eight_d();
        let front = optimum_front(p, &linac, 500).expect("front");
        let pts: Vec<[f64; 2]> = front
            .configurations
            .iter()
            .map(|c| [c.heat, c.trip])
            .collect();
        assert!(pts.len() > 50, "{} points", pts.len());
        assert_eq!(pareto_front(&pts), pts, "sorted and non-dominated");
        let (first, last) = (pts[0], pts[pts.len() - 1]);
        assert!((first[0] - 20.90).abs() < 0.05 && (first[1] - 0.036).abs() < 0.002);
        assert!((last[1] - 0.0165).abs() < 0.0005 && (last[0] - 22.28).abs() < 0.05);
        let area = (p.hv_ref[0] - p.hv_ideal[0]) * (p.hv_ref[1] - p.hv_ideal[1]);
        let ends = 100.0 * hypervolume_2d(&[first, last], p.hv_ref) / area;
        let corner = 100.0 * (p.hv_ref[0] - first[0]) * (p.hv_ref[1] - last[1]) / area;
        assert!(
            front.nh > ends && front.nh < corner,
            "NH {} outside ({ends}, {corner})",
            front.nh
        );
        assert!(front.nh > 50.0 && front.nh < 100.0, "NH {}", front.nh);
        eprintln!(
            "optimiser front on 8d: {} points, NH {:.3}",
            pts.len(),
            front.nh
        );
        let csv = front.csv();
        assert_eq!(csv.lines().count(), pts.len() + 1);
    }

    /// A policy that ignores α and its state and always sets one configuration gives one
    /// point, the model's heat and trip there; its NH is that point's rectangle in the box.
    #[test]
    fn constant_policy_gives_one_point() {
        let (p, linac) = eight_d();
        let (mut env, _) = build_env(&EnvOptions {
            problem: "8d",
            table: None,
            objective: Some(Objective::Vector),
            seed: 1,
            t_max: None,
        })
        .expect("8d env");
        let spec = env.spec().clone();
        let n = spec.obs_dim;
        // The balanced optimum sits on the lower energy edge; raising every action by 0.01
        // moves it about 0.08 MeV into the band, clear of f32 round-off.
        let opt = reference_optimum(p, &linac, 1).expect("optimum").min_multi;
        let target: Vec<f32> = opt.actions.iter().map(|&a| (a + 0.01) as f32).collect();
        // All weights zero, output biases atanh(a): π(s | α) = a for every input.
        let layout = Layout::mlp(n + 2, &[4], n, Activation::Tanh).expect("layout");
        let mut policy = Mlp::new(layout, 0);
        let params = policy.params_mut();
        params.iter_mut().for_each(|x| *x = 0.0);
        // The last tensor is the output layer's bias.
        let len = params.len();
        for (i, &a) in target.iter().enumerate() {
            params[len - n + i] = a.atanh();
        }
        let mut achieved = vec![0.0f32; n];
        policy.act(&vec![0.3; n + 2], &mut achieved).expect("act");
        let model = Configuration::evaluate(
            &linac,
            linac.gradients_from_actions(
                &achieved.iter().map(|&a| f64::from(a)).collect::<Vec<_>>(),
            ),
        );
        let eval =
            evaluate_front(env.as_mut(), &policy, p, &spec.constraint, 7, 11).expect("evaluation");
        assert_eq!(eval.points.len(), 11);
        let first = eval.points[0];
        assert!(
            eval.points
                .iter()
                .all(|q| q.heat == first.heat && q.in_band)
        );
        assert!((first.heat - model.heat).abs() < 1e-9 * model.heat);
        assert!((first.trip - model.trip).abs() < 1e-9 * model.trip);
        assert!((first.energy - model.energy).abs() < 1e-9 * model.energy);
        assert_eq!(eval.front, vec![[first.heat, first.trip]]);
        let expected = front_nh(&[[first.heat, first.trip]], p);
        assert_eq!(eval.nh, expected);
        assert!(eval.nh > 0.0);
        // Every in-band point is listed and flagged as on the front.
        let csv = eval.front_csv();
        assert_eq!(csv.lines().count(), 12);
        assert!(csv.lines().skip(1).all(|l| l.ends_with(",1")));
        // A single-objective policy (no α inputs) is refused.
        let plain = Mlp::new(
            Layout::mlp(n, &[4], n, Activation::Tanh).expect("layout"),
            0,
        );
        assert!(evaluate_front(env.as_mut(), &plain, p, &spec.constraint, 7, 11).is_err());
    }
}
