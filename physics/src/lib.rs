//! Physics of the lcrl environments: the CEBAF linac model (cavity tables, heat, trip and
//! energy), the Pendulum-v1 benchmark, the energy constraint, and the reference optimiser
//! that every agent result is measured against.
//!
//! It depends on no other lcrl crate, and must not: the env-server, the actor and the
//! learner all build on it.
//!
//! Everything here is `f64` and free of I/O except the table loader; the env-server process
//! wraps it behind the protocol, and the learner's serial mode steps it directly.

pub mod cavity;
pub mod cebaf;
pub mod constraint;
pub mod env;
pub mod optimum;
pub mod pendulum;
pub mod problem;
pub mod registry;
pub mod table;
pub mod tablegen;

pub use cavity::{Cavity, CavityType, Linac};
pub use cebaf::{CebafEnv, Measurement};
pub use constraint::BandConstraint;
pub use env::{Env, EnvError, EnvSpec, Objective, Step, from_env_units, to_env_units};
pub use pendulum::PendulumEnv;
pub use problem::{PROBLEMS, Problem, UnknownProblem};
pub use table::{TableError, parse_table, read_table, table_hash, write_table};
