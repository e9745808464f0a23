//! The update LC-TD3 and Sparse-LC-TD3 share. The paper's Algorithms 1 and 2 differ only in
//! the surrogate `Ô` and how it is fitted; the rest of an update is the same, and is here:
//!
//! ```text
//! y  ← r + γ (1 − d) min_i Q'_i(s', a')                 r without penalty
//! θ_i ← θ_i − λ ∇ mean (Q_i(s, a) − y)²                 beside the surrogate's fit to o
//! every policy_delay updates:
//!   φ ← φ + λ ∇ mean [Q1(s, π(s)) + β C(Ô(s, π(s)))]
//!   θ'_i ← τ θ_i + (1 − τ) θ'_i, φ' ← τ φ + (1 − τ) φ'
//! ```
//!
//! Each agent passes its fit (`lc_td3`: one Adam step of the surrogate network;
//! `sparse_lc_td3`: a gradient step on the library weights, or an STLSQ refit).

use lcrl_physics::BandConstraint;

use crate::config::ConstraintConfig;
use crate::replay::Batch;
use crate::surrogate::{Surrogate, observable_column};
use crate::td3::{ConstraintTerm, Td3Core};
use crate::{AgentError, AgentShape, UpdateStats};

/// The constraint term's settings and the buffers of an LC update.
pub struct LcUpdate {
    constraint: BandConstraint,
    beta: f32,
    observable_dim: usize,
    /// The batch's constrained observable `o`, the surrogate's target.
    observed: Vec<f32>,
    y: Vec<f32>,
}

impl LcUpdate {
    pub fn new(constraint: &ConstraintConfig, shape: &AgentShape, batch_size: usize) -> Self {
        Self {
            constraint: shape.constraint,
            beta: constraint.beta,
            observable_dim: shape.observable_dim,
            observed: Vec::with_capacity(batch_size),
            y: Vec::with_capacity(batch_size * shape.reward_dim),
        }
    }

    /// The constraint on the observable (narrowed by the training margin); its
    /// `observable` is the column of the transitions' observables the surrogate fits.
    pub fn constraint(&self) -> &BandConstraint {
        &self.constraint
    }

    /// One update of `core` and `surrogate` on `batch`. `fit(surrogate, o)` fits the
    /// surrogate to the batch's observed `o` and returns its MSE on the batch; it reads
    /// neither critic, so it runs beside their steps (on the second thread with
    /// `td3.threads = 2`).
    pub fn update<S: Surrogate>(
        &mut self,
        core: &mut Td3Core,
        surrogate: &mut S,
        batch: &Batch,
        fit: impl FnOnce(&mut S, &[f32]) -> Result<f32, AgentError> + Send,
    ) -> Result<UpdateStats, AgentError> {
        core.pool().run(|| self.steps(core, surrogate, batch, fit))
    }

    fn steps<S: Surrogate>(
        &mut self,
        core: &mut Td3Core,
        surrogate: &mut S,
        batch: &Batch,
        fit: impl FnOnce(&mut S, &[f32]) -> Result<f32, AgentError> + Send,
    ) -> Result<UpdateStats, AgentError> {
        core.decay_learning_rates();
        // y ← r + γ (1 − d) min_i Q'_i(s', a'), r without penalty
        core.critic_targets(batch, &batch.reward, &mut self.y)?;
        observable_column(
            &batch.observables,
            self.observable_dim,
            self.constraint.observable,
            &mut self.observed,
        )?;
        // Q_i ← argmin mean (Q_i(s, a) − y)², beside the surrogate's fit to o
        let observed = &self.observed;
        let (critics, surrogate_loss) =
            core.update_critics_beside(batch, &self.y, || fit(&mut *surrogate, observed))?;
        let surrogate_loss = surrogate_loss?;
        // every policy_delay updates: π ← argmax mean [Q1(s, π(s)) + β C(Ô(s, π(s)))];
        // soft target update
        let mut actor_loss = None;
        if core.policy_update_due() {
            let term = ConstraintTerm {
                beta: self.beta,
                constraint: &self.constraint,
                surrogate,
            };
            actor_loss = Some(core.update_actor(batch, Some(term))?);
            core.update_targets()?;
        }
        core.count_update();
        Ok(UpdateStats::new(critics, actor_loss, Some(surrogate_loss)))
    }
}
