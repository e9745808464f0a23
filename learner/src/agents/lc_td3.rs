//! LC-TD3 (the paper's Algorithm 1): TD3 with the reward left alone, plus a neural surrogate
//! `O_ξ(s, a)` of the constrained observable fitted every update, and the constraint applied
//! to the surrogate's prediction in the actor's objective:
//! `max_π mean [Q1(s, π(s)) + β C(O_ξ(s, π(s)))]`.

use lcrl_physics::BandConstraint;

use super::AgentState;
use super::surrogate::{NeuralSurrogate, observable_column};
use super::td3::{ConstraintTerm, Td3Core, derive_seed};
use super::{
    Agent, AgentError, AgentShape, LearningRates, UpdateStats, check_constraint, named_tensors,
};
use crate::config::{AgentKind, ConstraintConfig, Td3Config};
use crate::replay::{Batch, ReplayBuffer};

pub struct LcTd3 {
    core: Td3Core,
    surrogate: NeuralSurrogate,
    constraint: BandConstraint,
    beta: f32,
    observable_dim: usize,
    /// The batch's constrained observable, `o`.
    observed: Vec<f32>,
    y: Vec<f32>,
}

impl LcTd3 {
    pub fn new(
        td3: &Td3Config,
        constraint: &ConstraintConfig,
        shape: &AgentShape,
        seed: u64,
    ) -> Result<Self, AgentError> {
        check_constraint(shape)?;
        Ok(Self {
            core: Td3Core::new(td3, shape, seed)?,
            surrogate: NeuralSurrogate::new(
                shape.state_dim,
                shape.action_dim,
                &constraint.surrogate_hidden,
                f64::from(constraint.surrogate_lr),
                td3.batch_size,
                derive_seed(seed, 5),
                td3.pinned_state(shape.state_dim),
            )?,
            constraint: shape.constraint,
            beta: constraint.beta,
            observable_dim: shape.observable_dim,
            observed: Vec::with_capacity(td3.batch_size),
            y: Vec::with_capacity(td3.batch_size * shape.reward_dim),
        })
    }

    pub fn surrogate(&self) -> &NeuralSurrogate {
        &self.surrogate
    }
}

impl Agent for LcTd3 {
    fn kind(&self) -> AgentKind {
        AgentKind::LcTd3
    }

    fn core(&self) -> &Td3Core {
        &self.core
    }

    fn core_mut(&mut self) -> &mut Td3Core {
        &mut self.core
    }

    fn update(&mut self, batch: &Batch, _replay: &ReplayBuffer) -> Result<UpdateStats, AgentError> {
        self.core.decay_learning_rates();
        // y ← r + γ (1 − d) min_i Q'_i(s', a'), r without penalty
        self.core
            .critic_targets(batch, &batch.reward, &mut self.y)?;
        // ξ ← argmin mean (O_ξ(s, a) − o)², below
        observable_column(
            &batch.observables,
            self.observable_dim,
            self.constraint.observable,
            &mut self.observed,
        )?;
        // Q_i ← argmin mean (Q_i(s, a) − y)², beside the surrogate's step (neither reads the
        // other's networks: with td3.threads = 2 they share the two threads).
        let (surrogate, observed) = (&mut self.surrogate, &self.observed);
        let (critics, surrogate_loss) = self.core.update_critics_beside(batch, &self.y, || {
            surrogate.fit(&batch.obs, &batch.action, observed, batch.size)
        })?;
        let surrogate_loss = surrogate_loss?;
        // every policy_delay updates: π ← argmax mean [Q1(s, π(s)) + β C(O_ξ(s, π(s)))];
        // soft target update
        let mut actor_loss = None;
        if self.core.policy_update_due() {
            let term = ConstraintTerm {
                beta: self.beta,
                constraint: &self.constraint,
                surrogate: &mut self.surrogate,
            };
            actor_loss = Some(self.core.update_actor(batch, Some(term))?);
            self.core.update_targets()?;
        }
        self.core.count_update();
        Ok(UpdateStats::new(critics, actor_loss, Some(surrogate_loss)))
    }

    fn learning_rates(&self) -> LearningRates {
        let (actor, critic) = self.core.learning_rates();
        LearningRates {
            actor,
            critic,
            surrogate: Some(self.surrogate.lr()),
        }
    }

    fn predict_observable(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Option<Vec<f32>> {
        super::predict_in_chunks(
            &mut self.surrogate,
            states,
            actions,
            rows,
            self.core.batch_capacity(),
        )
    }

    fn tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = self.core.tensors();
        out.extend(named_tensors("surrogate", self.surrogate.net()));
        if let Some(scale) = self.surrogate.scale() {
            // Ô = mean + std · net(s, a): what a loader needs to read the surrogate in MeV.
            out.push((
                "surrogate.target_scale".to_string(),
                vec![2],
                vec![scale.mean, scale.std],
            ));
        }
        out
    }

    fn save_state(&self) -> AgentState {
        let mut state = AgentState::new(AgentKind::LcTd3.name());
        self.core.save_state(&mut state);
        self.surrogate.save_state("surrogate", &mut state);
        state
    }

    fn load_state(&mut self, state: &AgentState) -> Result<(), AgentError> {
        state.expect_agent(AgentKind::LcTd3.name())?;
        self.core.load_state(state)?;
        self.surrogate.load_state("surrogate", state)
    }
}
