//! The agents' hyper-parameters: which agent, TD3's (shared by all three) and the
//! constraint's and surrogates'. The learner's `TrainConfig` holds them as its `[td3]` and
//! `[constraint]` tables.

use serde::{Deserialize, Serialize};

use crate::library::LibraryConfig;

/// Which of the paper's three agents to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum AgentKind {
    /// TD3 with the energy penalty C(E) in the reward.
    Td3,
    /// TD3 + a neural surrogate of the energy; the constraint acts on the actor's objective.
    LcTd3,
    /// TD3 + a sparse polynomial-library surrogate whose equation can be read.
    SparseLcTd3,
}

impl AgentKind {
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::Td3 => "td3",
            AgentKind::LcTd3 => "lc-td3",
            AgentKind::SparseLcTd3 => "sparse-lc-td3",
        }
    }
}

/// How Sparse-LC-TD3 fits its library weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LibraryFit {
    /// The paper's: one gradient step on the batch's MSE every update (Adam).
    GradientDescent,
    /// Ours: sequentially thresholded least squares on the whole replay buffer, every
    /// `stlsq_every` updates (SINDy's optimiser, one of the paper's proposed remedies).
    Stlsq,
}

/// TD3 hyper-parameters shared by all three agents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    pub hidden: Vec<usize>,
    pub batch_size: usize,
    pub actor_lr: f32,
    pub critic_lr: f32,
    /// Multiplicative learning-rate decay applied every `lr_decay_every` updates.
    pub lr_decay: f32,
    pub lr_decay_every: u64,
    pub gamma: f32,
    /// Polyak coefficient of the target networks.
    pub tau: f32,
    pub policy_delay: u64,
    /// Target policy smoothing noise σ and its clip c.
    pub target_noise: f32,
    pub target_noise_clip: f32,
    /// Transitions collected with uniformly random actions before learning starts.
    pub warmup: u64,
    /// Gaussian exploration noise σ (in action units), decayed ×`exploration_decay` every
    /// `exploration_decay_every` actions.
    pub exploration_noise: f32,
    pub exploration_decay: f32,
    pub exploration_decay_every: u64,
    /// Ours: each action's σ is drawn log-uniformly over this many decades below the
    /// (decayed) `exploration_noise`, σ·10^(−d·u) with u uniform in [0, 1); 0, the paper's,
    /// keeps it constant. In high dimension Gaussian noise of one σ lies on a shell of radius
    /// σ√n around the policy's action, so the critics are fitted everywhere but at the action
    /// whose gradient the actor reads; scales over decades put samples at every distance.
    pub exploration_decades: f32,
    /// Gradient updates per inserted transition (the rate limiter's ratio).
    pub updates_per_step: u32,
    /// Ours: ρ in the actor's loss term `ρ · mean Σ z²` over its tanh pre-activations z.
    /// Without it an output pushed into saturation (|a| → 1) loses its gradient and stays
    /// there, right or wrong; 0 turns it off.
    pub preactivation_penalty: f32,
    pub replay_capacity: usize,
    /// Ours: `false` zeroes the first-layer weights on the state `s` of the actor, the twin
    /// critics and LC-TD3's surrogate, and keeps them at zero, so that the networks see the
    /// action (and the preference) alone. In the one-step CEBAF problems the action sets
    /// absolute gradients: reward and observables do not depend on the start state, which
    /// then only adds noise to the critics' fit and to the policy's output.
    pub state_input: bool,
    /// Threads one update runs on: 1, or 2 to run the twin critics' steps (and the LC
    /// agents' surrogate fit and constraint gradient) beside each other and split the other
    /// large products, Adam steps and Polyak averages between the two. The results are
    /// bit-identical either way; only the time differs (docs/benchmarks.md).
    pub threads: usize,
}

/// `td3.threads` when neither a config file nor `--threads` sets it. One thread: the
/// learner shares its machine with the actors and env-server of a distributed run, with a
/// sweep's other trials, or with other runs, and the second thread only pays where a whole
/// core is idle: 1.4–1.7× per update and 1.6–1.7× end to end on two idle cores, 0.6–0.9×
/// with the second core busy (docs/benchmarks.md, "Two threads per update"). `learner
/// sweep --jobs N` with N > 1 gives every trial one thread whatever this is.
pub const DEFAULT_THREADS: usize = 1;

impl Td3Config {
    /// The first-layer input columns kept at zero: the state's (first in every input row)
    /// when `state_input` is off, else none.
    pub fn pinned_state(&self, state_dim: usize) -> std::ops::Range<usize> {
        if self.state_input { 0..0 } else { 0..state_dim }
    }
}

impl Default for Td3Config {
    fn default() -> Self {
        // The paper authors' public toolkit defaults (docs/tuning.md, column "toolkit (8d)").
        Self {
            hidden: vec![256, 256],
            batch_size: 256,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            lr_decay: 0.95,
            lr_decay_every: 1000,
            gamma: 0.99,
            tau: 0.005,
            policy_delay: 2,
            target_noise: 0.2,
            target_noise_clip: 0.5,
            warmup: 500,
            exploration_noise: 0.01,
            exploration_decay: 0.95,
            exploration_decay_every: 1000,
            exploration_decades: 0.0,
            updates_per_step: 1,
            preactivation_penalty: 0.0,
            replay_capacity: 1_000_000,
            state_input: true,
            threads: DEFAULT_THREADS,
        }
    }
}

/// The constraint and the surrogates of the LC agents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConstraintConfig {
    /// β: weight of the constraint term in the LC agents' actor objective.
    pub beta: f32,
    /// κ: weight of the penalty in TD3's reward, `r + κ C(o)` (the paper's TD3 has κ = 1).
    pub penalty_weight: f64,
    /// Training-only narrowing of the constrained band on each side (MeV for CEBAF):
    /// agents aim just inside the edge instead of straddling it; evaluation uses the true band.
    pub margin: f64,
    /// Hidden sizes and learning rate of LC-TD3's neural surrogate.
    pub surrogate_hidden: Vec<usize>,
    pub surrogate_lr: f32,
    /// Sparse-LC-TD3's library and fit.
    pub library: LibraryConfig,
    pub library_fit: LibraryFit,
    pub library_lr: f32,
    /// Updates between STLSQ refits.
    pub stlsq_every: u64,
    /// STLSQ threshold on coefficients.
    pub stlsq_threshold: f32,
    /// Pendulum's kinetic-energy bound T_max.
    pub tmax: f64,
}

impl Default for ConstraintConfig {
    fn default() -> Self {
        Self {
            beta: 20.0,
            penalty_weight: 1.0,
            margin: 0.05,
            surrogate_hidden: vec![256, 256],
            surrogate_lr: 1e-3,
            library: LibraryConfig::default(),
            library_fit: LibraryFit::GradientDescent,
            library_lr: 1e-2,
            stlsq_every: 1000,
            stlsq_threshold: 0.05,
            tmax: 2.0,
        }
    }
}
