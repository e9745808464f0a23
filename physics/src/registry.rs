//! From a problem name to an environment: every process (env-server, the learner's serial
//! mode, tools) builds its environments here, so they agree on what a name, a table file and
//! an objective mean.

use std::path::Path;

use crate::Linac;
use crate::cebaf::CebafEnv;
use crate::env::{Env, EnvError, Objective};
use crate::pendulum::{self, PendulumEnv};
use crate::problem::{PROBLEMS, Problem};
use crate::table::{TableError, read_table};

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("unknown problem {name:?}; known problems: {known}")]
    UnknownProblem { name: String, known: String },
    #[error(transparent)]
    Table(#[from] TableError),
    #[error("{path}: has {got} cavities, problem {problem} has {expected}")]
    TableSize {
        path: String,
        problem: String,
        expected: usize,
        got: usize,
    },
    #[error("{0}")]
    NotApplicable(String),
    #[error(transparent)]
    Env(#[from] EnvError),
}

/// Every problem name, CEBAF problems first.
pub fn known_problems() -> Vec<&'static str> {
    PROBLEMS
        .iter()
        .map(|p| p.name)
        .chain([pendulum::PROBLEM_NAME])
        .collect()
}

/// A problem named by a user.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Choice {
    Cebaf(&'static Problem),
    Pendulum,
}

impl Choice {
    pub fn by_name(name: &str) -> Result<Self, RegistryError> {
        if name == pendulum::PROBLEM_NAME {
            return Ok(Choice::Pendulum);
        }
        Problem::by_name(name)
            .map(Choice::Cebaf)
            .map_err(|_| RegistryError::UnknownProblem {
                name: name.to_string(),
                known: known_problems().join(", "),
            })
    }

    /// The objective used when none is given: heat on CEBAF (the paper's main task), the
    /// environment's own reward on Pendulum.
    pub fn default_objective(self) -> Objective {
        match self {
            Choice::Cebaf(_) => Objective::Heat,
            Choice::Pendulum => Objective::Reward,
        }
    }
}

/// The problem's cavity table: `table` if given (refused unless it has the problem's cavity
/// count), the shipped one otherwise.
pub fn load_linac(problem: &Problem, table: Option<&Path>) -> Result<Linac, RegistryError> {
    let Some(path) = table else {
        return Ok(problem.shipped_table()?);
    };
    let linac = read_table(path)?;
    if linac.len() != problem.cavities {
        return Err(RegistryError::TableSize {
            path: path.display().to_string(),
            problem: problem.name.to_string(),
            expected: problem.cavities,
            got: linac.len(),
        });
    }
    Ok(linac)
}

/// How to build an environment.
#[derive(Debug, Clone, Default)]
pub struct EnvOptions<'a> {
    pub problem: &'a str,
    pub table: Option<&'a Path>,
    /// `None`: the problem's default ([`Choice::default_objective`]).
    pub objective: Option<Objective>,
    pub seed: u64,
    /// Pendulum's kinetic-energy bound; `None`: [`pendulum::DEFAULT_T_MAX`].
    pub t_max: Option<f64>,
}

/// Build the environment, refusing options that do not apply to the problem rather than
/// silently ignoring them. Returns the objective actually used.
pub fn build_env(options: &EnvOptions<'_>) -> Result<(Box<dyn Env>, Objective), RegistryError> {
    let choice = Choice::by_name(options.problem)?;
    let objective = options.objective.unwrap_or(choice.default_objective());
    let env: Box<dyn Env> = match choice {
        Choice::Cebaf(problem) => {
            if options.t_max.is_some() {
                return Err(RegistryError::NotApplicable(
                    "--tmax applies to pendulum only".into(),
                ));
            }
            let linac = load_linac(problem, options.table)?;
            Box::new(CebafEnv::new(problem, linac, objective, options.seed)?)
        }
        Choice::Pendulum => {
            if let Some(path) = options.table {
                return Err(RegistryError::NotApplicable(format!(
                    "pendulum has no cavity table (got --table {})",
                    path.display()
                )));
            }
            let t_max = options.t_max.unwrap_or(pendulum::DEFAULT_T_MAX);
            Box::new(PendulumEnv::new(objective, t_max, options.seed)?)
        }
    };
    Ok((env, objective))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_resolve_and_bad_options_are_refused() {
        for name in known_problems() {
            let (env, objective) = build_env(&EnvOptions {
                problem: name,
                ..Default::default()
            })
            .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(env.spec().problem, name);
            assert_eq!(
                objective,
                Choice::by_name(name).expect("known").default_objective()
            );
        }
        let err = build_env(&EnvOptions {
            problem: "9d",
            ..Default::default()
        })
        .err()
        .expect("unknown problem");
        assert!(
            err.to_string()
                .contains("8d, 16d, 32d, north-linac, pendulum"),
            "{err}"
        );
        let tmax = EnvOptions {
            problem: "8d",
            t_max: Some(1.0),
            ..Default::default()
        };
        assert!(matches!(
            build_env(&tmax),
            Err(RegistryError::NotApplicable(_))
        ));
        let table = EnvOptions {
            problem: "pendulum",
            table: Some(Path::new("x.csv")),
            ..Default::default()
        };
        assert!(matches!(
            build_env(&table),
            Err(RegistryError::NotApplicable(_))
        ));
    }
}
