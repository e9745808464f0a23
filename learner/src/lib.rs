//! The learner: replay buffer, surrogates, the three agents (TD3, LC-TD3, Sparse-LC-TD3), and
//! the training loop in serial mode.

pub mod agents;
pub mod config;
pub mod equation;
pub mod library;
pub mod replay;
pub mod stlsq;
pub mod surrogate;
pub mod train;
