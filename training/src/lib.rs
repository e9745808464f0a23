//! Training: the serial and distributed training loops over the agents of `lcrl-agents`,
//! the run's configuration, its checkpoints and metrics, the transitions' intake and
//! transport statistics, and the evaluations a run makes (Pareto fronts and their
//! hypervolume included: a `pareto` run scores its front at every evaluation).
//!
//! Within lcrl it depends on `lcrl-agents`, `lcrl-physics`, `lcrl-nn`, `lcrl-proto` and
//! `lcrl-actor` (the in-process actor of serial mode, the remote env of evaluations on an
//! env-server). `lcrl-experiments` and the `learner` binary build on it.

pub mod admission;
pub mod atomic_file;
pub mod budget;
pub mod checkpoint;
pub mod config;
pub mod diagnostics;
pub mod distributed;
pub mod evaluate;
pub mod hypervolume;
pub mod intake;
pub mod learner;
pub mod memory;
pub mod metrics;
pub mod pareto;
pub mod pendulum;
pub mod run;
pub mod run_lock;
pub mod scoring;
pub mod train;
pub mod transport;
