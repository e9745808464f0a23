//! The learner: replay buffer, surrogates, the three agents (TD3, LC-TD3, Sparse-LC-TD3),
//! the serial and distributed training loops with their checkpoints, and the experiment
//! tools (sweep, summarize, report, hypervolume, Pareto evaluation).
//!
//! Within lcrl it depends on `lcrl-physics`, `lcrl-nn`, `lcrl-proto` and `lcrl-actor` (the
//! in-process actor of serial mode, the remote env of evaluations on an env-server); only
//! the binaries and the tests depend on it.

pub mod admission;
pub mod agents;
pub mod atomic_file;
pub mod budget;
pub mod checkpoint;
pub mod config;
pub mod diagnostics;
pub mod distributed;
pub mod equation;
pub mod evaluate;
pub mod hypervolume;
pub mod intake;
pub mod library;
pub mod metrics;
pub mod pareto;
pub mod pendulum;
pub mod plots;
pub mod replay;
pub mod report;
pub mod stlsq;
pub mod sweep;
pub mod train;
pub mod transport;
