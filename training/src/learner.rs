//! The learner of a run, serial or distributed: the agent, the replay buffer it learns from
//! and the generator that samples its batches. Both training loops drive one [`Learner`]:
//! [`Learner::insert`] for each transition (serial mode's actor adds straight into it),
//! then [`Learner::step`] for the updates that transition is worth.

use lcrl_actor::Adder;
use lcrl_agents::replay::{Batch, ReplayBuffer, ReplayError, TransitionShape, TransitionView};
use lcrl_agents::{Agent, AgentError, AgentShape, UpdateStats, preference_dim};
use lcrl_physics::EnvSpec;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{TrainConfig, seeds};

/// The agent and what it learns from: see the module's doc.
pub struct Learner {
    agent: Box<dyn Agent>,
    replay: ReplayBuffer,
    sample_rng: ChaCha8Rng,
    /// The sampled rows and their batch, reused from update to update.
    rows: Vec<usize>,
    batch: Batch,
    warmup: u64,
    updates_per_step: u32,
    batch_size: usize,
}

impl Learner {
    /// The learner `cfg` asks for, for an environment of `spec` and an agent of `shape`:
    /// the agent seeded from the run's seed, an empty buffer of `td3.replay_capacity` rows
    /// (no more than the run's steps), the batch sampler on the run's replay stream.
    pub fn new(cfg: &TrainConfig, spec: &EnvSpec, shape: &AgentShape) -> Result<Self, AgentError> {
        let replay = ReplayBuffer::new(
            TransitionShape {
                obs: spec.obs_dim,
                action: spec.action_dim,
                reward: spec.objective_names.len(),
                observables: spec.observable_names.len(),
                alpha: preference_dim(shape.reward_dim),
            },
            cfg.td3.replay_capacity.min(cfg.steps as usize).max(1),
        );
        Ok(Self {
            agent: cfg.build_agent(shape)?,
            replay,
            sample_rng: ChaCha8Rng::seed_from_u64(seeds::stream(cfg.seed, seeds::REPLAY)),
            rows: Vec::new(),
            batch: Batch::default(),
            warmup: cfg.td3.warmup,
            updates_per_step: cfg.td3.updates_per_step,
            batch_size: cfg.td3.batch_size,
        })
    }

    /// Stores one transition.
    pub fn insert(&mut self, transition: &TransitionView<'_>) -> Result<(), ReplayError> {
        self.replay.push(transition)
    }

    /// The updates after environment step `step` (counted from 1, its transition inserted):
    /// none before `td3.warmup`, then `td3.updates_per_step`, each on a batch sampled from
    /// the buffer; `each` sees every update's statistics. Returns whether the step was past
    /// the warm-up, i.e. whether the policy may have changed.
    pub fn step<E>(
        &mut self,
        step: u64,
        mut each: impl FnMut(&UpdateStats, &dyn Agent) -> Result<(), E>,
    ) -> Result<bool, E>
    where
        E: From<ReplayError> + From<AgentError>,
    {
        if step < self.warmup {
            return Ok(false);
        }
        for _ in 0..self.updates_per_step {
            self.replay.sample_into(
                self.batch_size,
                &mut self.sample_rng,
                &mut self.rows,
                &mut self.batch,
            )?;
            let stats = self.agent.update(&self.batch, &self.replay)?;
            each(&stats, self.agent.as_ref())?;
        }
        Ok(true)
    }

    pub fn agent(&self) -> &dyn Agent {
        self.agent.as_ref()
    }

    pub fn agent_mut(&mut self) -> &mut dyn Agent {
        self.agent.as_mut()
    }

    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    pub fn sample_rng(&self) -> &ChaCha8Rng {
        &self.sample_rng
    }

    /// Updates made so far (the policy's version).
    pub fn updates(&self) -> u64 {
        self.agent.updates()
    }

    /// The checkpoint's parts, to be restored into (`checkpoint::restore`).
    pub(crate) fn parts_mut(&mut self) -> (&mut dyn Agent, &mut ReplayBuffer, &mut ChaCha8Rng) {
        (self.agent.as_mut(), &mut self.replay, &mut self.sample_rng)
    }
}

/// Serial mode's actor adds its transitions straight into the learner.
impl Adder for Learner {
    type Error = ReplayError;
    fn add(&mut self, transition: &TransitionView<'_>) -> Result<(), ReplayError> {
        self.insert(transition)
    }
}
