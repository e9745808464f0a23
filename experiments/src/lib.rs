//! Experiments over many training runs: `learner sweep` (trials as separate processes,
//! resumable, or a Slurm array script), `learner summarize` (the sweep's tables) and
//! `learner report` (figures, tables and the local-accuracy study from run directories),
//! with the plots they draw.
//!
//! Within lcrl it depends on `lcrl-training` (a run's configuration, metrics and summary,
//! the hypervolume), `lcrl-agents` (an agent rebuilt from a checkpoint for the
//! local-accuracy study), `lcrl-physics` and `lcrl-nn`; only the `learner` binary and the
//! tests depend on it.

pub mod plots;
pub mod report;
pub mod sweep;
