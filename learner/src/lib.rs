//! The learner: the serial and distributed training loops over the agents of
//! `lcrl-agents`, with their checkpoints, evaluation (Pareto fronts and their hypervolume
//! included), and the experiment tools (sweep, summarize, report).
//!
//! Within lcrl it depends on `lcrl-agents`, `lcrl-physics`, `lcrl-nn`, `lcrl-proto` and
//! `lcrl-actor` (the in-process actor of serial mode, the remote env of evaluations on an
//! env-server); only the binaries and the tests depend on it.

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
pub mod metrics;
pub mod pareto;
pub mod pendulum;
pub mod plots;
pub mod report;
pub mod sweep;
pub mod train;
pub mod transport;
