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
    /// The trip objective on the log scale (`reward.trip = "log"`), and the reward it
    /// stores in place of the environment's.
    log_trip: Option<LogTrip>,
    reward: Vec<f32>,
}

/// `r = −ln(T / T_ideal) / ln(T_ref / T_ideal)` from the step's measured trip rate `T`
/// ([`crate::config::TripReward::Log`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogTrip {
    /// The trip rate's column in the observables.
    pub observable: usize,
    pub ideal: f64,
    pub reference: f64,
}

impl LogTrip {
    /// Smallest trip rate the log is taken of, relative to `ideal`: a rate of 0 (an
    /// underflow, or a machine's reading) gives a large finite reward rather than +∞.
    const FLOOR: f64 = 1e-9;

    /// For `cfg`'s trip objective on the log scale: the problem's box and the trip rate's
    /// observable; `None` for any other objective or scale.
    pub fn for_config(cfg: &TrainConfig, spec: &EnvSpec) -> Result<Option<Self>, AgentError> {
        if cfg.objective != lcrl_physics::Objective::Trip
            || cfg.reward.trip != crate::config::TripReward::Log
        {
            return Ok(None);
        }
        let problem = lcrl_physics::Problem::by_name(&cfg.problem)
            .map_err(|e| AgentError::Config(format!("reward.trip = \"log\": {e}")))?;
        let observable = spec
            .observable_names
            .iter()
            .position(|n| n == "trip")
            .ok_or_else(|| {
                AgentError::Config(format!(
                    "reward.trip = \"log\": {} has no trip observable",
                    spec.problem
                ))
            })?;
        Ok(Some(Self {
            observable,
            ideal: problem.hv_ideal[1],
            reference: problem.hv_ref[1],
        }))
    }

    pub fn reward(&self, trip: f64) -> f64 {
        let t = trip.max(Self::FLOOR * self.ideal);
        -(t / self.ideal).ln() / (self.reference / self.ideal).ln()
    }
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
            log_trip: LogTrip::for_config(cfg, spec)?,
            reward: Vec::new(),
        })
    }

    /// Stores one transition, its reward on the learner's scale ([`LogTrip`]).
    pub fn insert(&mut self, transition: &TransitionView<'_>) -> Result<(), ReplayError> {
        let Some(log_trip) = self.log_trip else {
            return self.replay.push(transition);
        };
        // A transition without the observable keeps its reward, and the buffer refuses
        // it for its shape.
        let Some(&trip) = transition.observables.get(log_trip.observable) else {
            return self.replay.push(transition);
        };
        self.reward.clear();
        self.reward.push(log_trip.reward(f64::from(trip)) as f32);
        self.replay.push(&TransitionView {
            reward: &self.reward,
            ..*transition
        })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TripReward;

    fn learner(objective: lcrl_physics::Objective, trip: TripReward) -> Learner {
        let mut cfg = TrainConfig::defaults("32d", lcrl_agents::config::AgentKind::SparseLcTd3);
        cfg.objective = objective;
        cfg.reward.trip = trip;
        let spec = crate::run::setup(&cfg).unwrap().spec;
        Learner::new(&cfg, &spec, &crate::config::agent_shape(&spec, &cfg)).unwrap()
    }

    /// The reward of the one transition stored, with trip rate `trip` and env reward `r`.
    fn stored_reward(learner: &mut Learner, trip: f32, r: f32) -> f32 {
        let obs = [0.0f32; 32];
        learner
            .insert(&TransitionView {
                obs: &obs,
                action: &obs,
                reward: &[r],
                next_obs: &obs,
                done: 1.0,
                observables: &[120.0, 270.0, trip],
                alpha: &[],
            })
            .unwrap();
        let (mut rows, mut batch) = (Vec::new(), Batch::default());
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        learner
            .replay()
            .sample_into(1, &mut rng, &mut rows, &mut batch)
            .unwrap();
        batch.reward[0]
    }

    #[test]
    fn the_log_trip_reward_spans_the_box_and_keeps_the_order() {
        let log = LogTrip {
            observable: 2,
            ideal: 0.01,
            reference: 0.4,
        };
        assert!(log.reward(0.01).abs() < 1e-12);
        assert!((log.reward(0.4) + 1.0).abs() < 1e-12);
        // Strictly decreasing in T, and finite where T is 0.
        let rates = [0.0, 1e-6, 0.0078, 0.011, 0.1, 0.87, 5.0];
        for w in rates.windows(2) {
            assert!(log.reward(w[0]) > log.reward(w[1]), "{w:?}");
        }
        assert!(log.reward(0.0).is_finite());
        // 40 % above 32d's minimum: a sliver of the linear reward's range, not of the log's.
        let linear = (0.011 - 0.0078) / (0.4 - 0.01);
        let logged = log.reward(0.0078) - log.reward(0.011);
        assert!(logged > 10.0 * linear, "{logged} vs {linear}");
    }

    #[test]
    fn the_learner_stores_the_log_trip_reward_for_the_trip_objective_only() {
        use lcrl_physics::Objective;
        let mut logged = learner(Objective::Trip, TripReward::Log);
        let want = -(0.02f64 / 0.01).ln() / (0.4f64 / 0.01).ln();
        let got = stored_reward(&mut logged, 0.02, -0.5);
        assert!((f64::from(got) - want).abs() < 1e-6, "{got} vs {want}");
        // The environment's reward as it came: the linear scale, and other objectives.
        let mut linear = learner(Objective::Trip, TripReward::Linear);
        assert_eq!(stored_reward(&mut linear, 0.02, -0.5), -0.5);
        let mut heat = learner(Objective::Heat, TripReward::Log);
        assert_eq!(stored_reward(&mut heat, 0.02, -0.5), -0.5);
    }
}
