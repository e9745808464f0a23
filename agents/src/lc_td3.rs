//! LC-TD3 (the paper's Algorithm 1): TD3 with the reward left alone, plus a neural surrogate
//! `O_ξ(s, a)` of the constrained observable fitted every update, and the constraint applied
//! to the surrogate's prediction in the actor's objective:
//! `max_π mean [Q1(s, π(s)) + β C(O_ξ(s, π(s)))]`.

use crate::AgentState;
use crate::config::{AgentKind, ConstraintConfig, Td3Config};
use crate::lc::LcUpdate;
use crate::replay::{Batch, ReplayBuffer};
use crate::safety::{ObservableModel, SafetyModel};
use crate::surrogate::NeuralSurrogate;
use crate::td3::{Td3Core, derive_seed};
use crate::{
    Agent, AgentError, AgentShape, LearningRates, UpdateStats, check_constraint, named_tensors,
};

pub struct LcTd3 {
    core: Td3Core,
    surrogate: NeuralSurrogate,
    lc: LcUpdate,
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
            lc: LcUpdate::new(constraint, shape, td3.batch_size),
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
        // The update of `agents::lc`, with the surrogate's fit
        // ξ ← ξ − λ_ξ ∇ mean (O_ξ(s, a) − o)²: one Adam step on the batch.
        self.lc.update(
            &mut self.core,
            &mut self.surrogate,
            batch,
            |surrogate, o| surrogate.fit(&batch.obs, &batch.action, o, batch.size),
        )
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
        crate::predict_in_chunks(
            &mut self.surrogate,
            states,
            actions,
            rows,
            self.core.batch_capacity(),
        )
    }

    fn safety_model(&self) -> Option<SafetyModel> {
        let net = self.surrogate.net();
        let band = self.lc.constraint();
        let scale = self.surrogate.scale()?;
        let layout = net.layout();
        let (state_dim, action_dim) = self.surrogate.dims();
        Some(SafetyModel {
            lower: band.lower,
            upper: band.upper,
            model: ObservableModel::Network {
                state_dim,
                action_dim,
                sizes: layout.sizes().to_vec(),
                activations: layout.activations().to_vec(),
                params: net.params().to_vec(),
                mean: scale.mean,
                std: scale.std,
            },
        })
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
