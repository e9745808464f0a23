//! From command-line names to environments, for every subcommand. The meaning of a problem
//! name, a `--table` file and an objective is defined once, in `lcrl_physics::registry`;
//! this module only marks its errors as the user's, so they exit with status 2.

use std::fmt;
use std::path::Path;

use lcrl_physics::problem::Problem;
use lcrl_physics::registry;
use lcrl_physics::{Env, Linac, Objective};

pub use lcrl_physics::registry::EnvOptions;

/// Marks an error as the user's (unknown problem, bad table file, bad flag combination):
/// the process exits with status 2 for these, 1 for everything else.
#[derive(Debug)]
pub struct BadInput(pub String);

impl fmt::Display for BadInput {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

/// Whether an error chain is the user's fault (see [`BadInput`]).
pub fn is_bad_input(error: &anyhow::Error) -> bool {
    error.downcast_ref::<BadInput>().is_some()
}

fn bad_input(error: registry::RegistryError) -> anyhow::Error {
    anyhow::Error::new(BadInput(error.to_string()))
}

/// A problem named on the command line.
pub type Choice = registry::Choice;

/// [`registry::Choice::by_name`], with an unknown name as bad input.
pub fn choose(name: &str) -> anyhow::Result<Choice> {
    registry::Choice::by_name(name).map_err(bad_input)
}

/// [`registry::load_linac`], with a bad table as bad input.
pub fn load_linac(problem: &Problem, table: Option<&Path>) -> anyhow::Result<Linac> {
    registry::load_linac(problem, table).map_err(bad_input)
}

/// [`registry::build_env`], with bad options as bad input.
pub fn build_env(options: &EnvOptions<'_>) -> anyhow::Result<(Box<dyn Env>, Objective)> {
    registry::build_env(options).map_err(bad_input)
}
