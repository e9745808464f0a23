//! An agent's mutable state by name, [`AgentState`]: what [`Agent::save_state`] writes into
//! a checkpoint and [`Agent::load_state`] reads back. The checkpoint file around it is the
//! learner's (`crate::checkpoint`); this is only the agent's part, so that the agents need
//! nothing of the learner.

use lcrl_nn::Adam;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[cfg(doc)]
use crate::Agent;
use crate::AgentError;

/// One flat f32 tensor (a network's parameters, a weight vector).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TensorState {
    pub name: String,
    pub values: Vec<f32>,
}

/// An Adam optimiser: steps taken, learning rate, first and second moments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    pub name: String,
    pub t: u64,
    pub lr: f64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

/// An agent's mutable state, by name: what [`Agent::save_state`] writes and
/// [`Agent::load_state`] reads back into an agent built from the same configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// [`crate::config::AgentKind::name`] of the agent that wrote it.
    pub agent: String,
    pub tensors: Vec<TensorState>,
    pub optimisers: Vec<AdamState>,
    pub rngs: Vec<(String, ChaCha8Rng)>,
    pub counters: Vec<(String, u64)>,
    /// Double-precision arrays (STLSQ's normal equations, a surrogate's target scale).
    pub f64_arrays: Vec<(String, Vec<f64>)>,
}

impl AgentState {
    /// The name of the first tensor, optimiser moment or f64 array holding a NaN or an
    /// infinity, if any: a state that must never be saved over a good one.
    pub fn first_non_finite(&self) -> Option<String> {
        let tensors = self
            .tensors
            .iter()
            .find(|t| t.values.iter().any(|x| !x.is_finite()))
            .map(|t| t.name.clone());
        let moments = || {
            self.optimisers
                .iter()
                .find(|a| a.m.iter().chain(&a.v).any(|x| !x.is_finite()) || !a.lr.is_finite())
                .map(|a| format!("{} (its optimiser)", a.name))
        };
        let arrays = || {
            self.f64_arrays
                .iter()
                .find(|(_, v)| v.iter().any(|x| !x.is_finite()))
                .map(|(name, _)| name.clone())
        };
        tensors.or_else(moments).or_else(arrays)
    }
}

fn missing(what: &str, name: &str) -> AgentError {
    AgentError::Config(format!(
        "checkpoint: no {what} named {name:?} in the agent state"
    ))
}

fn wrong_len(what: &str, name: &str, expected: usize, got: usize) -> AgentError {
    AgentError::Config(format!(
        "checkpoint: {what} {name:?} has {got} values, this agent needs {expected}"
    ))
}

impl AgentState {
    pub fn new(agent: &str) -> Self {
        Self {
            agent: agent.to_string(),
            tensors: Vec::new(),
            optimisers: Vec::new(),
            rngs: Vec::new(),
            counters: Vec::new(),
            f64_arrays: Vec::new(),
        }
    }

    /// Refuses a state written by another agent.
    pub fn expect_agent(&self, agent: &str) -> Result<(), AgentError> {
        if self.agent == agent {
            Ok(())
        } else {
            Err(AgentError::Config(format!(
                "checkpoint: the state is of agent {}, not {agent}",
                self.agent
            )))
        }
    }

    pub fn put_tensor(&mut self, name: &str, values: &[f32]) {
        self.tensors.push(TensorState {
            name: name.to_string(),
            values: values.to_vec(),
        });
    }

    /// The tensor `name`, which must have `len` values.
    pub fn tensor(&self, name: &str, len: usize) -> Result<&[f32], AgentError> {
        let t = self
            .tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| missing("tensor", name))?;
        if t.values.len() != len {
            return Err(wrong_len("tensor", name, len, t.values.len()));
        }
        Ok(&t.values)
    }

    pub fn put_adam(&mut self, name: &str, adam: &Adam) {
        self.optimisers.push(AdamState {
            name: name.to_string(),
            t: adam.t(),
            lr: adam.lr(),
            m: adam.m().to_vec(),
            v: adam.v().to_vec(),
        });
    }

    /// Restores optimiser `name` into `adam` (same parameter count).
    pub fn restore_adam(&self, name: &str, adam: &mut Adam) -> Result<(), AgentError> {
        let s = self
            .optimisers
            .iter()
            .find(|o| o.name == name)
            .ok_or_else(|| missing("optimiser", name))?;
        let len = adam.m().len();
        if s.m.len() != len || s.v.len() != len {
            return Err(wrong_len("optimiser", name, len, s.m.len().max(s.v.len())));
        }
        adam.set_state(s.t, &s.m, &s.v)?;
        adam.set_lr(s.lr);
        Ok(())
    }

    pub fn put_rng(&mut self, name: &str, rng: &ChaCha8Rng) {
        self.rngs.push((name.to_string(), rng.clone()));
    }

    pub fn rng(&self, name: &str) -> Result<ChaCha8Rng, AgentError> {
        self.rngs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, r)| r.clone())
            .ok_or_else(|| missing("generator", name))
    }

    pub fn put_counter(&mut self, name: &str, value: u64) {
        self.counters.push((name.to_string(), value));
    }

    pub fn counter(&self, name: &str) -> Result<u64, AgentError> {
        self.counters
            .iter()
            .find(|(n, _)| n == name)
            .map(|&(_, v)| v)
            .ok_or_else(|| missing("counter", name))
    }

    pub fn put_f64s(&mut self, name: &str, values: &[f64]) {
        self.f64_arrays.push((name.to_string(), values.to_vec()));
    }

    /// The f64 array `name`, if present (optional parts of a state, such as normal
    /// equations not built yet, are simply left out).
    pub fn f64s(&self, name: &str) -> Option<&[f64]> {
        self.f64_arrays
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngCore, SeedableRng};

    use super::*;

    /// A state with one of each kind of entry.
    fn sample() -> AgentState {
        let mut agent = AgentState::new("td3");
        agent.put_tensor("actor", &[1.0, -2.5, f32::MIN_POSITIVE]);
        let mut adam = Adam::new(3, 1e-3);
        let mut p = [0.1f32, 0.2, 0.3];
        adam.step(&mut p, &[0.5, -0.5, 1.0]).expect("step");
        agent.put_adam("actor", &adam);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        rng.next_u64();
        agent.put_rng("target_noise", &rng);
        agent.put_counter("updates", 17);
        agent.put_f64s("normal", &[1.0, f64::NAN]);
        agent
    }

    #[test]
    fn agent_state_lookups_name_what_is_missing_or_mis_sized() {
        let state = sample();
        assert_eq!(state.tensor("actor", 3).expect("actor").len(), 3);
        let e = state.tensor("actor", 4).expect_err("size").to_string();
        assert!(
            e.contains("\"actor\" has 3 values, this agent needs 4"),
            "{e}"
        );
        let e = state.tensor("critic1", 3).expect_err("missing").to_string();
        assert!(e.contains("no tensor named \"critic1\""), "{e}");
        let mut adam = Adam::new(3, 0.5);
        state.restore_adam("actor", &mut adam).expect("adam");
        assert_eq!((adam.t(), adam.lr()), (1, 1e-3));
        assert!(state.restore_adam("actor", &mut Adam::new(2, 0.5)).is_err());
        assert!(state.expect_agent("lc-td3").is_err());
    }
}
