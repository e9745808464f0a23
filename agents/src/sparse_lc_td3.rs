//! Sparse-LC-TD3 (the paper's Algorithm 2): LC-TD3 with the surrogate network replaced by
//! a library of candidate terms, `Ô = L(s, a) w`, whose weights can be read as an equation.
//!
//! `w` is fitted every update by one gradient step on the batch MSE (the paper's; Adam at
//! `library_lr`), or, with `library_fit = stlsq` **(ours)**, refitted every `stlsq_every`
//! updates by thresholded least squares on the whole replay buffer, with no gradient steps
//! in between.

use crate::AgentState;
use crate::config::{AgentKind, ConstraintConfig, LibraryFit, Td3Config};
use crate::lc::LcUpdate;
use crate::replay::{Batch, ReplayBuffer};
use crate::safety::{ObservableModel, SafetyModel};
use crate::stlsq::StlsqConfig;
use crate::surrogate::LibrarySurrogate;
use crate::td3::Td3Core;
use crate::{Agent, AgentError, AgentShape, LearningRates, UpdateStats, check_constraint};

pub struct SparseLcTd3 {
    core: Td3Core,
    surrogate: LibrarySurrogate,
    fit: LibraryFit,
    stlsq: StlsqConfig,
    stlsq_every: u64,
    lc: LcUpdate,
}

impl SparseLcTd3 {
    pub fn new(
        td3: &Td3Config,
        constraint: &ConstraintConfig,
        shape: &AgentShape,
        seed: u64,
    ) -> Result<Self, AgentError> {
        check_constraint(shape)?;
        if constraint.library_fit == LibraryFit::Stlsq && constraint.stlsq_every == 0 {
            return Err(AgentError::Config(
                "constraint.stlsq_every must be at least 1".into(),
            ));
        }
        Ok(Self {
            core: Td3Core::new(td3, shape, seed)?,
            surrogate: LibrarySurrogate::new(
                constraint.library.clone(),
                shape.state_dim,
                shape.action_dim,
                f64::from(constraint.library_lr),
            )?,
            fit: constraint.library_fit,
            stlsq: StlsqConfig {
                threshold: f64::from(constraint.stlsq_threshold),
                ..StlsqConfig::default()
            },
            stlsq_every: constraint.stlsq_every,
            lc: LcUpdate::new(constraint, shape, td3.batch_size),
        })
    }

    pub fn surrogate(&self) -> &LibrarySurrogate {
        &self.surrogate
    }
}

/// `w ← argmin mean (L(s, a) w − o)²`, by the configured fit (`refit`: this update is an
/// STLSQ refit's); returns the batch MSE. Reads neither critic, so it can run beside them.
#[allow(clippy::too_many_arguments)]
fn fit_weights(
    surrogate: &mut LibrarySurrogate,
    fit: LibraryFit,
    stlsq: &StlsqConfig,
    refit: bool,
    observable: usize,
    batch: &Batch,
    observed: &[f32],
    replay: &ReplayBuffer,
) -> Result<f32, AgentError> {
    let (s, a, o, rows) = (&batch.obs, &batch.action, observed, batch.size);
    match fit {
        LibraryFit::GradientDescent => surrogate.fit_gradient_step(s, a, o, rows),
        LibraryFit::Stlsq => {
            if refit {
                surrogate.refit_stlsq(replay, observable, stlsq)?;
            }
            surrogate.mse(s, a, o, rows)
        }
    }
}

impl Agent for SparseLcTd3 {
    fn kind(&self) -> AgentKind {
        AgentKind::SparseLcTd3
    }

    fn core(&self) -> &Td3Core {
        &self.core
    }

    fn core_mut(&mut self) -> &mut Td3Core {
        &mut self.core
    }

    fn update(&mut self, batch: &Batch, replay: &ReplayBuffer) -> Result<UpdateStats, AgentError> {
        // The update of `agents::lc`, with the weights' fit w ← argmin mean (L(s, a) w − o)².
        let refit = self.core.updates().is_multiple_of(self.stlsq_every);
        let (fit, stlsq) = (self.fit, &self.stlsq);
        let observable = self.lc.constraint().observable;
        self.lc.update(
            &mut self.core,
            &mut self.surrogate,
            batch,
            |surrogate, o| fit_weights(surrogate, fit, stlsq, refit, observable, batch, o, replay),
        )
    }

    fn learning_rates(&self) -> LearningRates {
        let (actor, critic) = self.core.learning_rates();
        // STLSQ solves for the weights: no rate.
        let surrogate = match self.fit {
            LibraryFit::GradientDescent => Some(self.surrogate.lr()),
            LibraryFit::Stlsq => None,
        };
        LearningRates {
            actor,
            critic,
            surrogate,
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

    fn library_surrogate(&self) -> Option<&LibrarySurrogate> {
        Some(&self.surrogate)
    }

    fn safety_model(&self) -> Option<SafetyModel> {
        let library = self.surrogate.library();
        let band = self.lc.constraint();
        self.surrogate.is_fitted().then(|| SafetyModel {
            lower: band.lower,
            upper: band.upper,
            model: ObservableModel::Library {
                config: library.config().clone(),
                state_dim: library.state_dim(),
                action_dim: library.action_dim(),
                weights: self.surrogate.weights().to_vec(),
            },
        })
    }

    fn tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = self.core.tensors();
        let w = self.surrogate.weights();
        out.push(("library.weights".to_string(), vec![w.len()], w.to_vec()));
        out
    }

    fn save_state(&self) -> AgentState {
        let mut state = AgentState::new(AgentKind::SparseLcTd3.name());
        self.core.save_state(&mut state);
        self.surrogate.save_state("library", &mut state);
        state
    }

    fn load_state(&mut self, state: &AgentState) -> Result<(), AgentError> {
        state.expect_agent(AgentKind::SparseLcTd3.name())?;
        self.core.load_state(state)?;
        self.surrogate.load_state("library", state)
    }
}
