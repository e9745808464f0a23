//! `lcrl_gym._core`: lcrl's CEBAF simulators (the `physics` crate, unchanged) for Python.
//!
//! One class, [`Simulators`], holds a batch of environments of one problem and objective and
//! steps them all in one call, so that neither the single Gymnasium environment nor the
//! vectorised one loops in Python. The functions give what a Python user needs to report a
//! result as lcrl does: the problems, the reference optimum and the exact energy equation.
//! The Gymnasium classes themselves are in `python/lcrl_gym`.

use std::path::PathBuf;
use std::time::Instant;

use lcrl_physics::cebaf::objective_names;
use lcrl_physics::optimum::{Configuration, reference_optimum};
use lcrl_physics::registry::{RegistryError, load_linac};
use lcrl_physics::{BandConstraint, CebafEnv, Env, EnvError, Objective, PROBLEMS, Problem};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The objectives a CEBAF problem has (`reward` is Pendulum's).
const OBJECTIVES: [&str; 4] = ["heat", "trip", "multi", "vector"];

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn env_error(e: EnvError) -> PyErr {
    match e {
        // Gymnasium's order: reset before step. A usage error, not a bad value; so is a
        // remote environment's failure (never a simulator's: they run in this process).
        EnvError::NotReset | EnvError::Remote(_) => PyRuntimeError::new_err(e.to_string()),
        _ => value_error(e),
    }
}

fn problem_by_name(name: &str) -> PyResult<&'static Problem> {
    Problem::by_name(name).map_err(value_error)
}

fn objective_by_name(name: &str) -> PyResult<Objective> {
    match name {
        "heat" => Ok(Objective::Heat),
        "trip" => Ok(Objective::Trip),
        "multi" => Ok(Objective::Multi),
        "vector" => Ok(Objective::Vector),
        _ => Err(value_error(format!(
            "unknown objective {name:?}: the CEBAF objectives are {}",
            OBJECTIVES.join(", ")
        ))),
    }
}

fn linac_of(problem: &'static Problem, table: Option<&PathBuf>) -> PyResult<lcrl_physics::Linac> {
    load_linac(problem, table.map(PathBuf::as_path)).map_err(|e: RegistryError| value_error(e))
}

/// A batch of CEBAF environments of one problem, objective and cavity table.
///
/// The reward it returns is TD3's `r + κ C'(E)` on every component, where `C'` is the energy
/// constraint on the band narrowed by `margin` on each side and `κ` is `penalty_weight`
/// (`κ = 0`: the objective reward alone). The objective reward and the true band's `C(E)` come
/// back too, as `env-server step` gives them.
#[pyclass(module = "lcrl_gym._core")]
struct Simulators {
    envs: Vec<CebafEnv>,
    dim: usize,
    reward_dim: usize,
    band: BandConstraint,
    /// The constraint added to the reward; `None` when `penalty_weight` is 0.
    penalty: Option<BandConstraint>,
}

/// What one batch step measured, row-major, one row per environment.
struct Batch {
    next_obs: Vec<f64>,
    reward: Vec<f64>,
    objective_reward: Vec<f64>,
    observables: Vec<f64>,
    constraint: Vec<f64>,
    in_band: Vec<bool>,
    reset_obs: Option<Vec<f64>>,
}

type StepOutput<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Option<Bound<'py, PyArray2<f64>>>,
);

fn matrix<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    cols: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let rows = data.len() / cols.max(1);
    data.into_pyarray(py).reshape([rows, cols])
}

impl Simulators {
    fn run(&mut self, actions: &[f64], autoreset: bool) -> Result<Batch, EnvError> {
        let (n, d, k) = (self.envs.len(), self.dim, self.reward_dim);
        let mut out = Batch {
            next_obs: Vec::with_capacity(n * d),
            reward: Vec::with_capacity(n * k),
            objective_reward: Vec::with_capacity(n * k),
            observables: Vec::with_capacity(n * 3),
            constraint: Vec::with_capacity(n),
            in_band: Vec::with_capacity(n),
            reset_obs: autoreset.then(|| Vec::with_capacity(n * d)),
        };
        for (env, action) in self.envs.iter_mut().zip(actions.chunks_exact(d)) {
            let step = env.step(action)?;
            let energy = step.observables[0];
            let penalty = self.penalty.map(|c| c.value(energy));
            out.reward
                .extend(step.reward.iter().map(|&r| penalty.map_or(r, |c| r + c)));
            out.objective_reward.extend_from_slice(&step.reward);
            out.observables.extend_from_slice(&step.observables);
            out.constraint.push(step.constraint);
            out.in_band.push(self.band.contains(energy));
            out.next_obs.extend_from_slice(&step.next_obs);
            if let Some(reset) = out.reset_obs.as_mut() {
                reset.extend(env.reset(None)?);
            }
        }
        Ok(out)
    }
}

#[pymethods]
impl Simulators {
    /// `seeds`: one per environment, the seed of its generator (used by resets without a
    /// seed of their own, as `env-server step --seed`).
    #[new]
    #[pyo3(signature = (problem, objective, seeds, table=None, margin=0.0, penalty_weight=1.0))]
    fn new(
        problem: &str,
        objective: &str,
        seeds: Vec<u64>,
        table: Option<PathBuf>,
        margin: f64,
        penalty_weight: f64,
    ) -> PyResult<Self> {
        let problem = problem_by_name(problem)?;
        let objective = objective_by_name(objective)?;
        if seeds.is_empty() {
            return Err(value_error("seeds: at least one environment is needed"));
        }
        let band = problem.band();
        if !(margin.is_finite() && margin >= 0.0) {
            return Err(value_error(format!(
                "margin must be a finite, non-negative number of MeV, got {margin}"
            )));
        }
        let narrowed = band.tightened(margin);
        if narrowed.lower > narrowed.upper {
            return Err(value_error(format!(
                "margin {margin} leaves no band: the band is [{}, {}] MeV",
                band.lower, band.upper
            )));
        }
        if !(penalty_weight.is_finite() && penalty_weight >= 0.0) {
            return Err(value_error(format!(
                "penalty_weight must be a finite, non-negative number, got {penalty_weight}"
            )));
        }
        let linac = linac_of(problem, table.as_ref())?;
        let envs = seeds
            .iter()
            .map(|&seed| CebafEnv::new(problem, linac.clone(), objective, seed))
            .collect::<Result<Vec<_>, _>>()
            .map_err(env_error)?;
        let penalty = (penalty_weight > 0.0).then_some(BandConstraint {
            weight: band.weight * penalty_weight,
            ..narrowed
        });
        Ok(Self {
            dim: problem.cavities,
            reward_dim: objective_names(objective, problem)
                .map_err(env_error)?
                .len(),
            envs,
            band,
            penalty,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Cavities: the length of an observation and of an action.
    #[getter]
    fn dim(&self) -> usize {
        self.dim
    }

    /// Reward components: 2 for `vector` (heat, trip), 1 otherwise.
    #[getter]
    fn reward_dim(&self) -> usize {
        self.reward_dim
    }

    /// One name per reward component.
    #[getter]
    fn objective_names(&self) -> Vec<String> {
        self.envs[0].spec().objective_names.clone()
    }

    /// The energy band `(E_min, E_max)`, MeV.
    #[getter]
    fn band(&self) -> (f64, f64) {
        (self.band.lower, self.band.upper)
    }

    /// The constraint in the reward, `(E_min + margin, E_max − margin, weight)`; `None` when
    /// `penalty_weight` is 0.
    #[getter]
    fn penalty(&self) -> Option<(f64, f64, f64)> {
        self.penalty.map(|c| (c.lower, c.upper, c.weight))
    }

    /// Hash of the cavity table, as in the env-server's spec.
    #[getter]
    fn table_hash(&self) -> u64 {
        self.envs[0].spec().table_hash
    }

    /// Reset every environment; `seeds[i]` reseeds environment i first (`None`: it goes on
    /// with its generator). Returns the observations, one row each.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<Option<u64>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        if seeds.len() != self.envs.len() {
            return Err(value_error(format!(
                "seeds: expected {} entries (one per environment), got {}",
                self.envs.len(),
                seeds.len()
            )));
        }
        let mut obs = Vec::with_capacity(self.envs.len() * self.dim);
        for (env, seed) in self.envs.iter_mut().zip(seeds) {
            obs.extend(env.reset(seed).map_err(env_error)?);
        }
        matrix(py, obs, self.dim)
    }

    /// Start environment `index`'s episode from `state` (normalised gradients in [−1, 1]).
    fn reset_to<'py>(
        &mut self,
        py: Python<'py>,
        index: usize,
        state: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let count = self.envs.len();
        let env = self
            .envs
            .get_mut(index)
            .ok_or_else(|| value_error(format!("environment {index} of {count} does not exist")))?;
        let obs = env.reset_to(state.as_slice()?).map_err(env_error)?;
        Ok(obs.into_pyarray(py))
    }

    /// Step every environment with its row of `actions` (shape `(num_envs, dim)`, clipped to
    /// [−1, 1]). Returns `(next_obs, reward, objective_reward, observables [E, H, T],
    /// constraint C(E), in_band, reset_obs)`; with `autoreset` every environment is reset
    /// after its step (each step ends a CEBAF episode) and `reset_obs` holds the new
    /// observations, otherwise it is `None`. Nothing is stepped unless every row is valid.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f64>,
        autoreset: bool,
    ) -> PyResult<StepOutput<'py>> {
        let (n, d) = (self.envs.len(), self.dim);
        let shape = actions.shape();
        if shape != [n, d] {
            return Err(value_error(format!(
                "actions: expected shape ({n}, {d}), got {shape:?}"
            )));
        }
        let actions = actions.as_slice()?;
        if let Some((index, value)) = actions.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(value_error(format!(
                "actions[{}][{}] is not finite ({value})",
                index / d,
                index % d
            )));
        }
        if self.envs.iter().any(|env| env.observation().is_none()) {
            return Err(env_error(EnvError::NotReset));
        }
        let batch = py
            .detach(|| self.run(actions, autoreset))
            .map_err(env_error)?;
        Ok((
            matrix(py, batch.next_obs, d)?,
            matrix(py, batch.reward, self.reward_dim)?,
            matrix(py, batch.objective_reward, self.reward_dim)?,
            matrix(py, batch.observables, 3)?,
            batch.constraint.into_pyarray(py),
            batch.in_band.into_pyarray(py),
            batch.reset_obs.map(|r| matrix(py, r, d)).transpose()?,
        ))
    }
}

/// The CEBAF problems: `(name, cavities, energy target MeV, band half-width MeV)`.
#[pyfunction]
fn problems() -> Vec<(&'static str, usize, f64, f64)> {
    PROBLEMS
        .iter()
        .map(|p| (p.name, p.cavities, p.energy_target, p.energy_half_width))
        .collect()
}

/// The CEBAF objectives.
#[pyfunction]
fn objectives() -> Vec<&'static str> {
    OBJECTIVES.to_vec()
}

/// The exact energy equation in normalised actions, `E = intercept + Σ c_i a_i`:
/// `(intercept, [c_i])`.
#[pyfunction]
#[pyo3(signature = (problem, table=None))]
fn energy_equation(problem: &str, table: Option<PathBuf>) -> PyResult<(f64, Vec<f64>)> {
    let problem = problem_by_name(problem)?;
    Ok(linac_of(problem, table.as_ref())?.energy_equation())
}

type ConfigurationTuple = (f64, f64, f64, Vec<f64>, Vec<f64>);

fn configuration(c: &Configuration) -> ConfigurationTuple {
    (
        c.heat,
        c.trip,
        c.energy,
        c.gradients.clone(),
        c.actions.clone(),
    )
}

/// The reference optimum, as `env-server optimum` computes it: `(band, min_heat, min_trip,
/// min_multi, front)`, each configuration `(heat, trip, energy, gradients, actions)` and the
/// front `[(heat, trip)]` sorted by heat.
#[pyfunction]
#[pyo3(signature = (problem, table=None, front=16))]
#[allow(clippy::type_complexity)]
fn optimum(
    py: Python<'_>,
    problem: &str,
    table: Option<PathBuf>,
    front: usize,
) -> PyResult<(
    (f64, f64),
    ConfigurationTuple,
    ConfigurationTuple,
    ConfigurationTuple,
    Vec<(f64, f64)>,
)> {
    let problem = problem_by_name(problem)?;
    let linac = linac_of(problem, table.as_ref())?;
    let o = py
        .detach(|| reference_optimum(problem, &linac, front))
        .map_err(value_error)?;
    let band = problem.band();
    Ok((
        (band.lower, band.upper),
        configuration(&o.min_heat),
        configuration(&o.min_trip),
        configuration(&o.min_multi),
        o.front.iter().map(|c| (c.heat, c.trip)).collect(),
    ))
}

/// Seconds that `steps` resets and steps of one environment take in-process, with uniform
/// random actions drawn beforehand: the Rust side of `python -m lcrl_gym.bench`.
#[pyfunction]
#[pyo3(signature = (problem, objective, steps, seed=0))]
fn time_rust_steps(
    py: Python<'_>,
    problem: &str,
    objective: &str,
    steps: usize,
    seed: u64,
) -> PyResult<f64> {
    let problem = problem_by_name(problem)?;
    let objective = objective_by_name(objective)?;
    let linac = linac_of(problem, None)?;
    let mut env = CebafEnv::new(problem, linac, objective, seed).map_err(env_error)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let actions: Vec<f64> = (0..steps * problem.cavities)
        .map(|_| rng.random_range(-1.0..=1.0))
        .collect();
    py.detach(|| {
        let start = Instant::now();
        for action in actions.chunks_exact(problem.cavities) {
            env.reset(None).map_err(env_error)?;
            let step = env.step(action).map_err(env_error)?;
            std::hint::black_box(step);
        }
        Ok(start.elapsed().as_secs_f64())
    })
}

#[pymodule]
#[pyo3(name = "_core")]
fn lcrl_gym_core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Simulators>()?;
    m.add_function(wrap_pyfunction!(problems, m)?)?;
    m.add_function(wrap_pyfunction!(objectives, m)?)?;
    m.add_function(wrap_pyfunction!(energy_equation, m)?)?;
    m.add_function(wrap_pyfunction!(optimum, m)?)?;
    m.add_function(wrap_pyfunction!(time_rust_steps, m)?)?;
    Ok(())
}
