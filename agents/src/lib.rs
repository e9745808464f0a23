//! The paper's three agents. They share TD3's machinery ([`td3`]) and differ only where the
//! paper's algorithms differ: TD3 puts the constraint into the reward; LC-TD3 and
//! Sparse-LC-TD3 fit a surrogate of the constrained observable every update and put
//! `β · C(surrogate(s, π(s)))` into the actor's objective.
//!
//! Each has a conditional multi-objective form, chosen by the shape's `reward_dim > 1`
//! (heat and trip): the policy `π(s | α)` and vector critics `Q(s, a, α)` read the episode's
//! preference weights α, and the actor maximises `α · Q1` plus the same constraint term.
//!
//! The crate also holds what the agents are made of: the replay buffer ([`replay`]), the
//! polynomial library ([`library`]), STLSQ ([`stlsq`]), the learned equation ([`equation`])
//! and the agents' hyper-parameters ([`config`]). It does no I/O and starts no process; an
//! agent's whole state ([`AgentState`]) is data the learner writes.
//!
//! Within lcrl it depends on `lcrl-nn` (the networks), `lcrl-physics` (the band
//! constraint) and `lcrl-proto` for two data pieces only: the transition a replay buffer
//! takes (`TransitionView`, what actors publish) and the workspace's seed mixer.

pub mod config;
pub mod equation;
pub mod lc;
pub mod lc_td3;
pub mod library;
pub mod parallel;
pub mod replay;
pub mod safety;
pub mod sparse_lc_td3;
pub mod state;
pub mod stlsq;
pub mod surrogate;
pub mod td3;

#[cfg(test)]
mod tests;

pub use lc_td3::LcTd3;
pub use sparse_lc_td3::SparseLcTd3;
pub use state::{AdamState, AgentState, TensorState};
pub use td3::{ConstraintTerm, CriticStats, Td3, Td3Core, preference_dim};

use lcrl_nn::Mlp;
use lcrl_physics::BandConstraint;

use crate::config::{AgentKind, ConstraintConfig, Td3Config};
use crate::replay::{Batch, ReplayBuffer};
use surrogate::{LibrarySurrogate, Surrogate};

/// Sizes and the constraint an agent is built for (from the env spec).
#[derive(Debug, Clone)]
pub struct AgentShape {
    pub state_dim: usize,
    pub action_dim: usize,
    /// Reward components (critic outputs): 1, or 2 for heat/trip vectors.
    pub reward_dim: usize,
    pub observable_dim: usize,
    /// The constraint used in training (already narrowed by the training margin).
    pub constraint: BandConstraint,
}

/// What one update measured, for `train.csv` and TensorBoard: values the update computes
/// anyway (no forward pass of its own).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    /// Each critic's `mean (Q_i(s, a) − y)²` on the batch.
    pub critic1_loss: f32,
    pub critic2_loss: f32,
    /// Mean Q1(s, a) of the batch (before the critic step).
    pub q_mean: f32,
    /// Present on updates where the (delayed) actor step ran: `−J(π(s))`.
    pub actor_loss: Option<f32>,
    /// Surrogate MSE on the batch (LC agents).
    pub surrogate_loss: Option<f32>,
}

impl UpdateStats {
    pub fn new(
        critics: td3::CriticStats,
        actor_loss: Option<f32>,
        surrogate_loss: Option<f32>,
    ) -> Self {
        Self {
            critic1_loss: critics.critic1_loss,
            critic2_loss: critics.critic2_loss,
            q_mean: critics.q_mean,
            actor_loss,
            surrogate_loss,
        }
    }
}

/// The learning rates an agent's latest update used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningRates {
    pub actor: f64,
    pub critic: f64,
    /// The surrogate's optimiser (LC agents with a gradient fit); `None` otherwise.
    pub surrogate: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Nn(#[from] lcrl_nn::NnError),
    #[error(transparent)]
    Library(#[from] crate::library::LibraryError),
    #[error(transparent)]
    Stlsq(#[from] crate::stlsq::StlsqError),
    #[error(transparent)]
    Length(#[from] lcrl_nn::LengthMismatch),
    #[error("{0}")]
    Config(String),
}

/// What the training loop (serial or distributed) needs of an agent.
pub trait Agent: Send {
    fn kind(&self) -> AgentKind;
    /// The TD3 machinery every agent shares: actor, twin critics, targets, optimisers.
    fn core(&self) -> &Td3Core;
    fn core_mut(&mut self) -> &mut Td3Core;
    /// The deterministic policy π(s) (outputs in [−1, 1]); its parameters are what actors run.
    fn policy(&self) -> &Mlp {
        self.core().actor()
    }
    /// One TD3 update (plus the surrogate fit for LC agents) on a batch. `replay` gives
    /// whole-buffer access for fits that use it (STLSQ).
    fn update(&mut self, batch: &Batch, replay: &ReplayBuffer) -> Result<UpdateStats, AgentError>;
    /// The surrogate's prediction of the constrained observable for `rows` (state, action)
    /// pairs; `None` for TD3, which has no surrogate.
    fn predict_observable(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Option<Vec<f32>> {
        let _ = (states, actions, rows);
        None
    }
    /// Critic Q1's value of (state, action) rows, for the local-accuracy study: `rows ×
    /// reward_dim` values. `states` are rows of the policy's input (`[s, α]` for the
    /// conditional multi-objective agents).
    fn critic_value(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<Vec<f32>, AgentError> {
        self.core_mut().critic_value(states, actions, rows)
    }
    /// Sparse-LC-TD3: its surrogate `L(s, a) w`, whose terms and weights read as the learned
    /// equation. `None` for the agents without a library.
    fn library_surrogate(&self) -> Option<&LibrarySurrogate> {
        None
    }
    /// LC agents, once their surrogate has been fitted: the surrogate and the training band,
    /// for the actors' safety filter ([`safety`]). `None` for TD3, which has no model.
    fn safety_model(&self) -> Option<safety::SafetyModel> {
        None
    }
    /// Every learnable tensor by name (`actor.layers.0.weight`, `critic1...`, `surrogate...`,
    /// `library.weights`), with its shape, for safetensors checkpoints.
    fn tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)>;
    /// The learning rates of the latest update (the schedule's, after its decay).
    fn learning_rates(&self) -> LearningRates {
        let (actor, critic) = self.core().learning_rates();
        LearningRates {
            actor,
            critic,
            surrogate: None,
        }
    }
    /// Updates done so far.
    fn updates(&self) -> u64 {
        self.core().updates()
    }
    /// Everything an update reads and changes (networks and targets, each Adam's `(t, m, v)`
    /// and rate, generators, counters, the surrogate's fit state), for `state.bin`
    /// checkpoints (the learner's).
    fn save_state(&self) -> AgentState;
    /// Restores [`Agent::save_state`]'s output into an agent built from the same
    /// configuration, which then continues exactly as the saved one would have; a state of
    /// another agent or shape is refused.
    fn load_state(&mut self, state: &AgentState) -> Result<(), AgentError>;
}

/// Build the agent `kind` with its hyper-parameters.
///
/// The networks are seeded from `seed` (one derived stream per network and one for the
/// target-policy noise), so the same configuration gives the same agent. A shape with more
/// than one reward component gives the conditional multi-objective form of the agent
/// ([`td3`]): α in the actor's and critics' inputs, `α · Q1` in the actor's objective.
pub fn build(
    kind: AgentKind,
    td3: &Td3Config,
    constraint: &ConstraintConfig,
    shape: &AgentShape,
    seed: u64,
) -> Result<Box<dyn Agent>, AgentError> {
    Ok(match kind {
        AgentKind::Td3 => Box::new(Td3::new(td3, shape, constraint.penalty_weight, seed)?),
        AgentKind::LcTd3 => Box::new(LcTd3::new(td3, constraint, shape, seed)?),
        AgentKind::SparseLcTd3 => Box::new(SparseLcTd3::new(td3, constraint, shape, seed)?),
    })
}

/// The constrained observable must be one of the observables.
fn check_constraint(shape: &AgentShape) -> Result<(), AgentError> {
    let k = shape.constraint.observable;
    if k >= shape.observable_dim {
        return Err(AgentError::Config(format!(
            "the constraint reads observable {k}, the environment has {}",
            shape.observable_dim
        )));
    }
    Ok(())
}

/// A network's tensors under `prefix.` (`actor.layers.0.weight`, ...).
fn named_tensors(prefix: &str, net: &Mlp) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let params = net.params();
    net.tensors()
        .into_iter()
        .map(|t| {
            let values = params[t.offset..t.offset + t.len()].to_vec();
            (format!("{prefix}.{}", t.name), t.shape, values)
        })
        .collect()
}

/// A surrogate's predictions for any number of rows, `chunk` rows at a time (its
/// workspace's size); `None` when the shapes do not fit.
fn predict_in_chunks(
    surrogate: &mut dyn Surrogate,
    states: &[f32],
    actions: &[f32],
    rows: usize,
    chunk: usize,
) -> Option<Vec<f32>> {
    if rows == 0 || !states.len().is_multiple_of(rows) || !actions.len().is_multiple_of(rows) {
        return None;
    }
    let (sd, ad) = (states.len() / rows, actions.len() / rows);
    let mut out = Vec::with_capacity(rows);
    let mut start = 0;
    while start < rows {
        let n = chunk.max(1).min(rows - start);
        let s = &states[start * sd..(start + n) * sd];
        let a = &actions[start * ad..(start + n) * ad];
        out.extend_from_slice(surrogate.predict(s, a, n).ok()?);
        start += n;
    }
    Some(out)
}
