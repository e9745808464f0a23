//! `env-server optimum` and `env-server table`: what the analytic model says of a problem,
//! printed for people and scripts.

use std::path::Path;

use lcrl_physics::optimum::{Configuration, reference_optimum};
use lcrl_physics::table::write_table;
use serde::Serialize;

use crate::problems::{BadInput, Choice, choose, load_linac};

/// The reference optimum as one line of JSON: `problem`, `band` `[E_min, E_max]`,
/// `min_heat`, `min_trip`, `min_multi` (each `{heat, trip, energy, gradients, actions}`) and
/// `front` `[[heat, trip], ..]` sorted by heat.
pub fn optimum_json(
    problem: &str,
    table: Option<&Path>,
    front_points: usize,
) -> anyhow::Result<String> {
    let problem = cebaf_only(problem, "reference optimum")?;
    let linac = load_linac(problem, table)?;
    let optimum = reference_optimum(problem, &linac, front_points).map_err(|e| {
        // With the user's own table a failure is that table's doing.
        let e = anyhow::Error::new(e);
        match table {
            Some(path) => e.context(BadInput(format!("{}: no feasible optimum", path.display()))),
            None => e.context(format!("optimising the shipped table of {}", problem.name)),
        }
    })?;
    let band = problem.band();
    let report = OptimumReport {
        problem: problem.name,
        band: [band.lower, band.upper],
        min_heat: (&optimum.min_heat).into(),
        min_trip: (&optimum.min_trip).into(),
        min_multi: (&optimum.min_multi).into(),
        front: optimum.front.iter().map(|c| [c.heat, c.trip]).collect(),
    };
    Ok(serde_json::to_string(&report)?)
}

#[derive(Serialize)]
struct OptimumReport {
    problem: &'static str,
    band: [f64; 2],
    min_heat: ConfigurationReport,
    min_trip: ConfigurationReport,
    min_multi: ConfigurationReport,
    front: Vec<[f64; 2]>,
}

#[derive(Serialize)]
struct ConfigurationReport {
    heat: f64,
    trip: f64,
    energy: f64,
    gradients: Vec<f64>,
    actions: Vec<f64>,
}

impl From<&Configuration> for ConfigurationReport {
    fn from(c: &Configuration) -> Self {
        Self {
            heat: c.heat,
            trip: c.trip,
            energy: c.energy,
            gradients: c.gradients.clone(),
            actions: c.actions.clone(),
        }
    }
}

/// The problem's cavity table (or the user's `table`, once it has been validated) as CSV with
/// the spec's column names.
pub fn table_csv(problem: &str, table: Option<&Path>) -> anyhow::Result<String> {
    let problem = cebaf_only(problem, "cavity table")?;
    let linac = load_linac(problem, table)?;
    Ok(write_table(&linac))
}

fn cebaf_only(name: &str, what: &str) -> anyhow::Result<&'static lcrl_physics::problem::Problem> {
    match choose(name)? {
        Choice::Cebaf(problem) => Ok(problem),
        Choice::Pendulum => Err(anyhow::Error::new(BadInput(format!(
            "pendulum has no {what}: it is not a CEBAF problem"
        )))),
    }
}
