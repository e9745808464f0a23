//! The actor role (Acme's vocabulary): it holds a copy of the policy, adds exploration
//! noise, steps an environment, and hands every transition `(s, a, r, s', d, o)` to an
//! [`Adder`]. It does not know whether the environment is in-process (serial mode) or an
//! env-server across iceoryx2, nor whether the adder writes the replay buffer directly or
//! publishes to a learner process.
//!
//! Within lcrl it depends on `lcrl-physics` (the `Env` trait), `lcrl-nn` (the policy),
//! `lcrl-proto` (the wire) and `lcrl-agents` (the safety filter's projection alone), never on
//! the learner, whose serial mode runs this crate's [`Actor`] in its own process. Its tests also serve a simulator with `lcrl-env-server`
//! (a dev-dependency only).

pub mod frozen;
pub mod mailbox;
pub mod process;
pub mod remote;
pub mod safety;

use std::collections::VecDeque;

use lcrl_agents::safety::{SafetyError, SafetyFilter};
use lcrl_nn::Mlp;
use lcrl_physics::{Env, EnvError, Step, from_env_units, to_env_units};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// One transition, borrowed: the same view an actor publishes and the learner receives
/// ([`lcrl_proto::runtime::TransitionView`]), so serial and distributed mode hand the
/// replay buffer the same thing.
pub use lcrl_proto::runtime::TransitionView;

/// Where an actor's transitions go.
pub trait Adder {
    type Error: std::error::Error + Send + Sync + 'static;
    fn add(&mut self, transition: &TransitionView<'_>) -> Result<(), Self::Error>;
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError<E: std::error::Error + 'static> {
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    #[error("policy: {0}")]
    Policy(#[from] lcrl_nn::NnError),
    #[error("adder: {0}")]
    Adder(#[source] E),
    #[error(transparent)]
    Safety(#[from] SafetyError),
}

/// Why [`Actor::load_policy`] kept the policy it had.
#[derive(Debug, thiserror::Error)]
pub enum LoadPolicyError {
    #[error("{0}; the last good policy is kept")]
    NotFinite(lcrl_proto::runtime::RuntimeError),
    #[error(transparent)]
    Layout(#[from] lcrl_nn::NnError),
}

/// Exploration schedule: uniform random actions for the first `warmup` steps, then
/// Gaussian noise σ on the policy's action, decayed ×`decay` every `decay_every` actions.
/// With `decades` > 0 (ours) each action's σ is that one times 10^(−decades·u), u uniform
/// in [0, 1): noise at every distance from the policy's action, not only at σ√n.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exploration {
    pub warmup: u64,
    pub sigma: f32,
    pub decay: f32,
    pub decay_every: u64,
    pub decades: f32,
}

impl Exploration {
    /// Noise σ after `steps` actions.
    pub fn sigma_at(&self, steps: u64) -> f32 {
        let decays = steps.checked_div(self.decay_every).unwrap_or(0);
        self.sigma * self.decay.powi(decays.min(i32::MAX as u64) as i32)
    }
}

/// What one step produced, for the caller's bookkeeping: lent from the actor's own
/// buffers, which the next step reuses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome<'a> {
    pub reward: &'a [f64],
    pub constraint: f64,
    pub observables: &'a [f64],
    pub episode_done: bool,
}

/// What an actor carries from one step to the next besides its policy and settings, for
/// checkpoints: restored into an actor built with the same policy layout and exploration,
/// it continues exactly as the saved one would have.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorState {
    /// The exploration (and preference-drawing) generator.
    pub rng: ChaCha8Rng,
    /// Actions taken (the exploration schedule's clock).
    pub steps: u64,
    /// Observation of the episode in progress, `None` between episodes.
    pub obs: Option<Vec<f32>>,
    /// Preference weights of the episode in progress (empty for single-objective policies).
    pub alpha: Vec<f32>,
}

pub struct Actor {
    policy: Mlp,
    exploration: Exploration,
    rng: ChaCha8Rng,
    steps: u64,
    /// Observation of the episode in progress while `in_episode` (not before the first
    /// reset, nor after an episode ends or a step failed).
    obs: Vec<f32>,
    in_episode: bool,
    alpha: Vec<f32>,
    /// Conditional multi-objective agents: objectives to draw fresh preference weights α
    /// for at the start of every episode (0: α stays as [`Actor::set_alpha`] left it).
    preferences: usize,
    // Reused across steps, so a step allocates nothing of its own once they have grown
    // (an env that fills them in place, such as `RemoteEnv`, allocates nothing either):
    // the policy's action and its env-unit copy, the env's reset and step, their `f32`
    // copies for the transition, and the policy's input with α appended.
    action: Vec<f32>,
    env_action: Vec<f64>,
    reset_obs: Vec<f64>,
    step: Step,
    next_obs: Vec<f32>,
    reward: Vec<f32>,
    observables: Vec<f32>,
    input: Vec<f32>,
    /// The safety filter: every target projected onto the band the agent's model predicts
    /// before it is sent ([`Actor::set_safety_filter`]).
    safety: Option<SafetyFilter>,
    /// Targets the filter moved.
    filtered: u64,
    /// The warm-up's draws around the episode's start instead of over the whole box
    /// ([`Actor::set_local_warmup`]).
    local_warmup: Option<f32>,
    /// Hand over a ramp's intermediate settings as transitions of their own
    /// ([`Actor::set_ramp_transitions`]).
    ramp_transitions: bool,
    /// Those not handed over yet, one per step: the state, the setting (policy units) and
    /// what the machine measured there.
    ramp_queue: VecDeque<(Vec<f32>, Vec<f32>, Step)>,
}

impl Actor {
    pub fn new(policy: Mlp, exploration: Exploration, seed: u64) -> Self {
        let action_dim = policy.layout().output_dim();
        Self {
            policy,
            exploration,
            rng: ChaCha8Rng::seed_from_u64(seed),
            steps: 0,
            obs: Vec::new(),
            in_episode: false,
            alpha: Vec::new(),
            preferences: 0,
            action: vec![0.0; action_dim],
            env_action: Vec::with_capacity(action_dim),
            reset_obs: Vec::new(),
            step: Step::empty(),
            next_obs: Vec::new(),
            reward: Vec::new(),
            observables: Vec::new(),
            input: Vec::new(),
            safety: None,
            filtered: 0,
            local_warmup: None,
            ramp_transitions: false,
            ramp_queue: VecDeque::new(),
        }
    }

    pub fn policy(&self) -> &Mlp {
        &self.policy
    }

    /// From the next step on, project each target (the warm-up's random ones too) onto the
    /// band `filter`'s model predicts for the step's state, before it is sent; `None`
    /// sends targets as drawn. The filter's model must take the env's observation as its
    /// state and give one value per action component.
    pub fn set_safety_filter(&mut self, filter: Option<SafetyFilter>) {
        self.safety = filter;
    }

    /// Draw each warm-up action uniformly within `radius` (policy units) of the episode's
    /// start in every component, inside the box, instead of over the whole box: on a
    /// machine behind an energy interlock (whose state is its setting), a target drawn over
    /// the box lies far out of the band, and a ramp toward it trips at its first step, so the
    /// warm-up would measure nothing but its start. Draws around the setting walk the
    /// machine through the band instead, and give the surrogate the spread of settings its
    /// fit needs. `None`: over the whole box.
    pub fn set_local_warmup(&mut self, radius: Option<f32>) {
        self.local_warmup = radius;
    }

    /// Whether the settings a protected machine's ramp passes through on its way to a
    /// target ([`Env::ramp_steps`]) become transitions too: each is a setting the machine
    /// applied and measured, so the surrogate and the critics can learn from it. The step
    /// that ramped hands over its target's transition, and each later step one of the
    /// ramp's, oldest first, without moving the machine, until none is left: one
    /// transition per step, so the run's step budget counts them all. Those not handed over
    /// when the actor stops are dropped. Off (an actor's default; the training actor
    /// process turns it on unless told `--no-ramp-transitions`): a transition is a target.
    pub fn set_ramp_transitions(&mut self, on: bool) {
        self.ramp_transitions = on;
        if !on {
            self.ramp_queue.clear();
        }
    }

    /// Whether a safety filter is set.
    pub fn has_safety_filter(&self) -> bool {
        self.safety.is_some()
    }

    /// Targets the safety filter has moved so far.
    pub fn filtered(&self) -> u64 {
        self.filtered
    }

    /// Swap in new policy weights (same layout). Weights with a NaN or an infinity are
    /// refused and the policy stays as it was: an action from them would be NaN.
    pub fn load_policy(&mut self, params: &[f32]) -> Result<(), LoadPolicyError> {
        lcrl_proto::runtime::check_finite_policy(params).map_err(LoadPolicyError::NotFinite)?;
        Ok(self.policy.load_params(params)?)
    }

    /// Actions taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Whether an episode is in progress (the next step continues it rather than resetting).
    pub fn in_episode(&self) -> bool {
        self.in_episode
    }

    /// The generator, step count and episode in progress, for a checkpoint.
    pub fn state(&self) -> ActorState {
        ActorState {
            rng: self.rng.clone(),
            steps: self.steps,
            obs: self.in_episode.then(|| self.obs.clone()),
            alpha: self.alpha.clone(),
        }
    }

    /// Restores [`Actor::state`]'s output. An observation in progress must fit the policy's
    /// input together with α.
    pub fn restore_state(&mut self, state: ActorState) -> Result<(), lcrl_nn::NnError> {
        if let Some(obs) = &state.obs {
            let input = self.policy.layout().input_dim();
            if obs.len() + state.alpha.len() != input {
                return Err(lcrl_nn::NnError::Layout(format!(
                    "actor state: {} observations and {} preference weights for a policy \
                     reading {input}",
                    obs.len(),
                    state.alpha.len()
                )));
            }
        }
        self.rng = state.rng;
        self.steps = state.steps;
        self.in_episode = state.obs.is_some();
        self.obs = state.obs.unwrap_or_default();
        self.alpha = state.alpha;
        Ok(())
    }

    /// Set the preference weights appended to observations for the episodes that follow.
    pub fn set_alpha(&mut self, alpha: &[f32]) {
        self.alpha.clear();
        self.alpha.extend_from_slice(alpha);
    }

    /// Draw new preference weights α over `objectives` objectives at the start of every
    /// episode, from this actor's generator (so they are reproducible from its seed), for a
    /// conditional multi-objective policy `π(s | α)`. For two objectives
    /// `α = (u, 1 − u)` with `u ~ U[0, 1]`; for more, α is uniform on the simplex. `0` or
    /// `1` turns the draws off (a single objective has no preference to draw).
    pub fn with_preferences(mut self, objectives: usize) -> Self {
        self.preferences = if objectives > 1 { objectives } else { 0 };
        self
    }

    /// The preference weights of the episode in progress (empty for single-objective
    /// policies).
    pub fn alpha(&self) -> &[f32] {
        &self.alpha
    }

    fn draw_alpha(&mut self) {
        let k = self.preferences;
        self.alpha.clear();
        if k == 2 {
            let u: f32 = self.rng.random_range(0.0..=1.0);
            self.alpha.extend_from_slice(&[u, 1.0 - u]);
        } else {
            // Normalised exponential spacings are uniform on the simplex.
            for _ in 0..k {
                let u: f32 = self.rng.random_range(f32::MIN_POSITIVE..=1.0);
                self.alpha.push(-u.ln());
            }
            let total: f32 = self.alpha.iter().sum();
            self.alpha.iter_mut().for_each(|w| *w /= total);
        }
    }

    /// Deterministic policy action for `obs` (with α appended when set), in `[−1, 1]`.
    pub fn greedy(&self, obs: &[f32], out: &mut [f32]) -> Result<(), lcrl_nn::NnError> {
        act(&self.policy, obs, &self.alpha, &mut Vec::new(), out)
    }

    /// Gaussian exploration noise of the current σ (of this action's scale, with decades),
    /// clamped to `[−1, 1]`.
    fn add_noise(&mut self, action: &mut [f32]) -> Result<(), lcrl_nn::NnError> {
        let mut sigma = self.exploration.sigma_at(self.steps);
        // Without decades no scale is drawn, so the generator's stream is the paper's.
        if self.exploration.decades > 0.0 {
            let u: f32 = self.rng.random_range(0.0..1.0);
            sigma *= 10f32.powf(-self.exploration.decades * u);
        }
        if sigma > 0.0 {
            let noise = Normal::new(0.0, sigma).map_err(|_| {
                lcrl_nn::NnError::Layout(format!("exploration sigma {sigma} is not valid"))
            })?;
            for a in action {
                *a = (*a + noise.sample(&mut self.rng)).clamp(-1.0, 1.0);
            }
        }
        Ok(())
    }

    /// Choose an exploratory action, step the environment, hand the transition to `adder`.
    pub fn step<A: Adder>(
        &mut self,
        env: &mut dyn Env,
        adder: &mut A,
    ) -> Result<StepOutcome<'_>, ActorError<A::Error>> {
        if let Some((obs, action, step)) = self.ramp_queue.pop_front() {
            return self.hand_over_ramp_step(&obs, &action, step, adder);
        }
        if !self.in_episode {
            // A new episode: a new preference for conditional policies.
            if self.preferences > 0 {
                self.draw_alpha();
            }
            // A failed reset leaves the actor out of an episode: the next step resets again.
            env.reset_into(None, &mut self.reset_obs)?;
            copy_to_f32(&mut self.obs, &self.reset_obs);
        }
        // Until this step has handed its transition over: a failed step ends the episode,
        // and the next one resets.
        self.in_episode = false;
        if self.steps < self.exploration.warmup {
            match self.local_warmup {
                Some(r) if self.obs.len() == self.action.len() => {
                    for (a, &s) in self.action.iter_mut().zip(&self.obs) {
                        let (lo, hi) = ((s - r).max(-1.0), (s + r).min(1.0));
                        *a = self.rng.random_range(lo..=hi.max(lo));
                    }
                }
                _ => {
                    for a in &mut self.action {
                        *a = self.rng.random_range(-1.0..=1.0);
                    }
                }
            }
        } else {
            let mut action = std::mem::take(&mut self.action);
            let acted = act(
                &self.policy,
                &self.obs,
                &self.alpha,
                &mut self.input,
                &mut action,
            )
            .and_then(|()| self.add_noise(&mut action));
            // The buffer goes back even on failure: the actor must survive a failed step
            // and step again.
            self.action = action;
            acted?;
        }
        if let Some(filter) = &mut self.safety
            && filter.project(&self.obs, &mut self.action)?.moved
        {
            self.filtered += 1;
        }
        let spec = env.spec();
        to_env_units(
            &self.action,
            &spec.action_low,
            &spec.action_high,
            &mut self.env_action,
        );
        env.step_into(&self.env_action, &mut self.step)?;
        // A ramp stopped short: the transition is the move the machine made, not the one
        // asked for.
        if let Some(applied) = env.applied_action() {
            let spec = env.spec();
            from_env_units(
                applied,
                &spec.action_low,
                &spec.action_high,
                &mut self.action,
            );
        }
        if self.ramp_transitions {
            self.queue_ramp_steps(env);
        }
        self.steps += 1;
        let step = &self.step;
        copy_to_f32(&mut self.next_obs, &step.next_obs);
        copy_to_f32(&mut self.reward, &step.reward);
        copy_to_f32(&mut self.observables, &step.observables);
        adder
            .add(&TransitionView {
                obs: &self.obs,
                action: &self.action,
                reward: &self.reward,
                next_obs: &self.next_obs,
                done: if step.terminated { 1.0 } else { 0.0 },
                observables: &self.observables,
                alpha: &self.alpha,
            })
            .map_err(ActorError::Adder)?;
        let episode_done = step.done();
        if !episode_done {
            // The next observation becomes the current one; the old buffer is reused.
            std::mem::swap(&mut self.obs, &mut self.next_obs);
            self.in_episode = true;
        }
        Ok(StepOutcome {
            reward: &step.reward,
            constraint: step.constraint,
            observables: &step.observables,
            episode_done,
        })
    }
}

impl Actor {
    /// Queue the last step's ramp settings as transitions ([`Actor::set_ramp_transitions`]):
    /// each starts where the one before it left the machine, and the step's own transition
    /// starts where the last of them did.
    fn queue_ramp_steps(&mut self, env: &dyn Env) {
        let ramp = env.ramp_steps();
        if ramp.is_empty() {
            return;
        }
        let spec = env.spec();
        let mut state = self.obs.clone();
        for (setting, step) in ramp {
            let mut action = Vec::with_capacity(setting.len());
            from_env_units(setting, &spec.action_low, &spec.action_high, &mut action);
            let mut reached = Vec::with_capacity(step.next_obs.len());
            copy_to_f32(&mut reached, &step.next_obs);
            let from = std::mem::replace(&mut state, reached);
            self.ramp_queue.push_back((from, action, step.clone()));
        }
        self.obs = state;
    }

    /// Hand over one queued ramp setting as this step's transition.
    fn hand_over_ramp_step<A: Adder>(
        &mut self,
        obs: &[f32],
        action: &[f32],
        step: Step,
        adder: &mut A,
    ) -> Result<StepOutcome<'_>, ActorError<A::Error>> {
        self.step = step;
        copy_to_f32(&mut self.next_obs, &self.step.next_obs);
        copy_to_f32(&mut self.reward, &self.step.reward);
        copy_to_f32(&mut self.observables, &self.step.observables);
        adder
            .add(&TransitionView {
                obs,
                action,
                reward: &self.reward,
                next_obs: &self.next_obs,
                done: if self.step.terminated { 1.0 } else { 0.0 },
                observables: &self.observables,
                alpha: &self.alpha,
            })
            .map_err(ActorError::Adder)?;
        self.steps += 1;
        Ok(StepOutcome {
            reward: &self.step.reward,
            constraint: self.step.constraint,
            observables: &self.step.observables,
            // The episode that ramped has already ended or goes on: this adds no episode.
            episode_done: false,
        })
    }
}

/// The policy's action for `obs`, with `alpha` appended (in `input`) when there is one.
fn act(
    policy: &Mlp,
    obs: &[f32],
    alpha: &[f32],
    input: &mut Vec<f32>,
    out: &mut [f32],
) -> Result<(), lcrl_nn::NnError> {
    if alpha.is_empty() {
        return policy.act(obs, out);
    }
    input.clear();
    input.extend_from_slice(obs);
    input.extend_from_slice(alpha);
    policy.act(input, out)
}

/// `src` as `f32` in `dst`, reusing its capacity.
fn copy_to_f32(dst: &mut Vec<f32>, src: &[f64]) {
    dst.clear();
    dst.extend(src.iter().map(|&x| x as f32));
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_nn::{Activation, Layout};
    use lcrl_physics::{Objective, PendulumEnv};

    /// One handed-over transition, owned.
    #[derive(Debug, Clone, PartialEq)]
    struct Record {
        obs: Vec<f32>,
        action: Vec<f32>,
        next_obs: Vec<f32>,
        done: f32,
        observables: Vec<f32>,
        alpha: Vec<f32>,
    }

    /// An adder that keeps every transition it is given.
    #[derive(Default)]
    struct Collect(Vec<Record>);

    impl Adder for Collect {
        type Error = std::convert::Infallible;
        fn add(&mut self, t: &TransitionView<'_>) -> Result<(), Self::Error> {
            self.0.push(Record {
                obs: t.obs.to_vec(),
                action: t.action.to_vec(),
                next_obs: t.next_obs.to_vec(),
                done: t.done,
                observables: t.observables.to_vec(),
                alpha: t.alpha.to_vec(),
            });
            Ok(())
        }
    }

    fn pendulum_actor(exploration: Exploration) -> Actor {
        let layout = Layout::mlp(3, &[8], 1, Activation::Tanh).expect("valid layout");
        Actor::new(Mlp::new(layout, 3), exploration, 9)
    }

    #[test]
    fn a_local_warm_up_draws_around_the_start_and_a_global_one_over_the_box() {
        let problem = lcrl_physics::Problem::by_name("8d").unwrap();
        let exploration = Exploration {
            warmup: u64::MAX,
            sigma: 0.0,
            decay: 1.0,
            decay_every: 1,
            decades: 0.0,
        };
        let layout = Layout::mlp(8, &[4], 8, Activation::Tanh).expect("valid layout");
        let farthest = |radius: Option<f32>| {
            let mut env = lcrl_physics::CebafEnv::new(
                problem,
                problem.shipped_table().unwrap(),
                Objective::Heat,
                4,
            )
            .unwrap();
            let mut actor = Actor::new(Mlp::new(layout.clone(), 1), exploration, 2);
            actor.set_local_warmup(radius);
            let mut adder = Collect::default();
            for _ in 0..50 {
                actor.step(&mut env, &mut adder).expect("step");
            }
            adder
                .0
                .iter()
                .flat_map(|t| {
                    assert!(t.action.iter().all(|a| (-1.0..=1.0).contains(a)));
                    t.obs.iter().zip(&t.action).map(|(s, a)| (a - s).abs())
                })
                .fold(0.0f32, f32::max)
        };
        let local = farthest(Some(0.09));
        assert!(local <= 0.09 + 1e-6, "{local}");
        assert!(local > 0.05, "{local}");
        assert!(farthest(None) > 0.5);
    }

    #[test]
    fn transitions_chain_within_an_episode_and_actions_stay_normalised() {
        let mut env = PendulumEnv::new(Objective::Reward, 2.0, 1).expect("pendulum");
        let exploration = Exploration {
            warmup: 5,
            sigma: 0.5,
            decay: 1.0,
            decay_every: 1000,
            decades: 0.0,
        };
        let mut actor = pendulum_actor(exploration);
        let mut adder = Collect::default();
        for _ in 0..450 {
            actor.step(&mut env, &mut adder).expect("step");
        }
        let t = &adder.0;
        for (i, pair) in t.windows(2).enumerate() {
            // Truncation (200 steps) is not terminal: done stays 0 for Pendulum.
            assert_eq!(pair[0].done, 0.0);
            if (i + 1) % 200 != 0 {
                assert_eq!(
                    pair[0].next_obs, pair[1].obs,
                    "next_obs must be the next transition's obs"
                );
            } else {
                assert_ne!(
                    pair[0].next_obs, pair[1].obs,
                    "a new episode starts from a reset"
                );
            }
        }
        assert!(
            t.iter()
                .all(|x| x.action.iter().all(|a| (-1.0..=1.0).contains(a)))
        );
    }

    /// An 8d linac that reaches each target through straight-line moves of at most
    /// `RAMP_STEP` in every gradient, as a protected machine's ramp does, keeping the
    /// intermediate settings and their steps.
    struct Ramps {
        inner: lcrl_physics::CebafEnv,
        setting: Vec<f64>,
        ramp: Vec<(Vec<f64>, Step)>,
    }

    const RAMP_STEP: f64 = 0.1;

    impl Env for Ramps {
        fn spec(&self) -> &lcrl_physics::EnvSpec {
            self.inner.spec()
        }
        fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
            self.setting = self.inner.reset(seed)?;
            Ok(self.setting.clone())
        }
        fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
            self.setting = self.inner.reset_to(state)?;
            Ok(self.setting.clone())
        }
        fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
            let from = self.setting.clone();
            let farthest = from
                .iter()
                .zip(action)
                .map(|(f, t)| (t - f).abs())
                .fold(0.0, f64::max);
            let moves = (farthest / RAMP_STEP).ceil().max(1.0) as usize;
            self.ramp.clear();
            for k in 1..moves {
                let u = k as f64 / moves as f64;
                let point: Vec<f64> = from
                    .iter()
                    .zip(action)
                    .map(|(f, t)| f + u * (t - f))
                    .collect();
                let step = self.inner.step(&point)?;
                self.ramp.push((point, step));
            }
            let step = self.inner.step(action)?;
            self.setting = step.next_obs.clone();
            Ok(step)
        }
        fn ramp_steps(&self) -> &[(Vec<f64>, Step)] {
            &self.ramp
        }
    }

    /// (obs, action, next_obs, done, energy) of each transition.
    #[test]
    fn ramp_transitions_hand_over_every_measured_setting_one_per_step() {
        let problem = lcrl_physics::Problem::by_name("8d").unwrap();
        let env = || Ramps {
            inner: lcrl_physics::CebafEnv::new(
                problem,
                problem.shipped_table().unwrap(),
                Objective::Heat,
                4,
            )
            .unwrap(),
            setting: Vec::new(),
            ramp: Vec::new(),
        };
        // Warm-up draws over the whole box: most targets are several ramp steps away.
        let exploration = Exploration {
            warmup: u64::MAX,
            sigma: 0.0,
            decay: 1.0,
            decay_every: 1,
            decades: 0.0,
        };
        let layout = Layout::mlp(8, &[4], 8, Activation::Tanh).expect("valid layout");
        let run = |on: bool| {
            let mut env = env();
            let mut actor = Actor::new(Mlp::new(layout.clone(), 1), exploration, 2);
            actor.set_ramp_transitions(on);
            let mut adder = Collect::default();
            let mut settings_applied = 0;
            for _ in 0..200 {
                let outcome = actor.step(&mut env, &mut adder).expect("step");
                // A queued ramp setting is handed over without touching the machine.
                if outcome.episode_done {
                    settings_applied += env.ramp.len() + 1;
                }
            }
            assert_eq!(actor.steps(), 200, "one transition per step");
            (adder.0, settings_applied)
        };
        let (targets, applied_for_targets) = run(false);
        let (all, applied) = run(true);
        assert_eq!(targets.len(), 200);
        assert_eq!(all.len(), 200);
        // With them on, a transition costs one setting (the last ramp's queue aside, at
        // most 2 / RAMP_STEP settings); without, a whole ramp.
        assert!(
            (200..200 + 20).contains(&applied),
            "{applied} settings for 200 transitions"
        );
        assert!(
            applied_for_targets > 3 * 200,
            "{applied_for_targets} settings for 200 targets"
        );
        assert!(
            all.iter().all(|t| t.done == 1.0),
            "every CEBAF step ends its episode"
        );
        // Every transition is one setting the machine applied: its action is where it went
        // (next_obs), its energy the energy there, and a ramp's first setting starts from
        // the state its target's transition came from.
        let mut check = env();
        for Record {
            obs,
            action,
            next_obs,
            observables,
            ..
        } in &all
        {
            let energy = observables[0];
            assert_eq!(action, next_obs);
            let at: Vec<f64> = action.iter().map(|&a| a as f64).collect();
            check.inner.reset_to(&at).unwrap();
            let e = check.inner.step(&at).unwrap().observables[0] as f32;
            assert!((e - energy).abs() <= 1e-3 * e.abs(), "{e} vs {energy}");
            // No move between a transition's state and its setting is over one ramp step.
            let farthest = obs
                .iter()
                .zip(action)
                .map(|(s, a)| (a - s).abs())
                .fold(0.0f32, f32::max);
            assert!(farthest <= RAMP_STEP as f32 + 1e-5, "a move of {farthest}");
        }
        // Without, a transition is a whole ramp: from its start straight to the target.
        let longest = targets
            .iter()
            .map(|t| {
                t.obs
                    .iter()
                    .zip(&t.action)
                    .map(|(s, a)| (a - s).abs())
                    .fold(0.0f32, f32::max)
            })
            .fold(0.0f32, f32::max);
        assert!(longest > 5.0 * RAMP_STEP as f32, "{longest}");
    }

    #[test]
    fn weights_that_are_not_finite_are_refused_and_the_policy_kept() {
        let exploration = Exploration {
            warmup: 0,
            sigma: 0.0,
            decay: 1.0,
            decay_every: 1,
            decades: 0.0,
        };
        let mut actor = pendulum_actor(exploration);
        let obs = [0.3f32, -0.2, 0.5];
        let act = |actor: &Actor| {
            let mut out = [0.0f32];
            actor.policy().act(&obs, &mut out).unwrap();
            out[0]
        };
        let before = act(&actor);
        let mut params = actor.policy().params().to_vec();
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let saved = params[3];
            params[3] = bad;
            let err = actor
                .load_policy(&params)
                .expect_err("non-finite weights loaded");
            assert!(err.to_string().contains("parameter 3 of"), "{err}");
            assert_eq!(act(&actor), before, "the last good policy acts still");
            params[3] = saved;
        }
        // Finite weights still load.
        params.iter_mut().for_each(|p| *p *= 1.5);
        actor.load_policy(&params).unwrap();
        assert_ne!(act(&actor), before);
    }

    /// A pendulum whose every step "stops short" at half the torque asked for, as a ramp
    /// the interlock stopped would: it applies that and says so.
    struct StopsShort {
        inner: PendulumEnv,
        applied: Vec<f64>,
    }

    impl Env for StopsShort {
        fn spec(&self) -> &lcrl_physics::EnvSpec {
            self.inner.spec()
        }
        fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, lcrl_physics::EnvError> {
            self.inner.reset(seed)
        }
        fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, lcrl_physics::EnvError> {
            self.inner.reset_to(state)
        }
        fn step(&mut self, action: &[f64]) -> Result<lcrl_physics::Step, lcrl_physics::EnvError> {
            self.applied = action.iter().map(|a| 0.5 * a).collect();
            self.inner.step(&self.applied)
        }
        fn applied_action(&self) -> Option<&[f64]> {
            Some(&self.applied)
        }
    }

    #[test]
    fn a_step_that_stopped_short_is_recorded_with_the_action_applied() {
        let inner = PendulumEnv::new(Objective::Reward, 2.0, 1).expect("pendulum");
        let mut env = StopsShort {
            inner,
            applied: Vec::new(),
        };
        let exploration = Exploration {
            warmup: 50,
            sigma: 0.5,
            decay: 1.0,
            decay_every: 1000,
            decades: 0.0,
        };
        let mut actor = pendulum_actor(exploration);
        let mut adder = Collect::default();
        for _ in 0..20 {
            actor.step(&mut env, &mut adder).expect("step");
        }
        // Every recorded action is half a uniform one (the pendulum's torque bound is 2, the
        // policy's units 1): none beyond ±0.5, and not all at zero.
        let actions: Vec<f32> = adder.0.iter().map(|t| t.action[0]).collect();
        assert!(actions.iter().all(|a| a.abs() <= 0.5 + 1e-6), "{actions:?}");
        assert!(actions.iter().any(|a| a.abs() > 0.1), "{actions:?}");
    }

    #[test]
    fn exploration_decays_and_actions_map_to_env_bounds() {
        let e = Exploration {
            warmup: 0,
            sigma: 0.01,
            decay: 0.95,
            decay_every: 1000,
            decades: 0.0,
        };
        assert_eq!(e.sigma_at(999), 0.01);
        assert!((e.sigma_at(2500) - 0.01 * 0.95 * 0.95).abs() < 1e-9);
        let mut out = Vec::new();
        to_env_units(
            &[-1.0, 0.0, 1.0],
            &[-2.0, -2.0, -2.0],
            &[2.0, 2.0, 2.0],
            &mut out,
        );
        assert_eq!(out, vec![-2.0, 0.0, 2.0]);
    }

    #[test]
    fn exploration_over_decades_puts_noise_at_every_scale() {
        // The noise's RMS over a 256-wide action estimates that action's σ (±5 %: ±0.02 in
        // log10, up to 0.1 at the tails of 2000 draws).
        let scales = |decades: f32| {
            let e = Exploration {
                warmup: 0,
                sigma: 0.1,
                decay: 1.0,
                decay_every: 1000,
                decades,
            };
            let layout = Layout::mlp(3, &[8], 256, Activation::Tanh).expect("valid layout");
            let mut actor = Actor::new(Mlp::new(layout, 3), e, 5);
            (0..2000)
                .map(|_| {
                    let mut action = vec![0.0f32; 256];
                    actor.add_noise(&mut action).expect("noise");
                    let ms = action.iter().map(|a| a * a).sum::<f32>() / 256.0;
                    (ms.sqrt() / 0.1).log10()
                })
                .collect::<Vec<f32>>()
        };
        let one = scales(0.0);
        assert!(
            one.iter().all(|l| l.abs() < 0.1),
            "σ constant without decades"
        );
        let two = scales(2.0);
        let (lo, hi) = two
            .iter()
            .fold((0f32, -9f32), |(lo, hi), &l| (lo.min(l), hi.max(l)));
        assert!(lo < -1.9 && lo > -2.1, "smallest scale 10^{lo}");
        assert!(hi > -0.1 && hi < 0.1, "largest scale 10^{hi}");
        // Log-uniform: half of the actions' σ lie below σ/10.
        let below = two.iter().filter(|&&l| l < -1.0).count() as f32 / 2000.0;
        assert!(
            (below - 0.5).abs() < 0.05,
            "{below} of the scales below σ/10"
        );
    }

    #[test]
    fn same_seed_gives_the_same_transitions() {
        let run = || {
            let mut env = PendulumEnv::new(Objective::Reward, 2.0, 4).expect("pendulum");
            let e = Exploration {
                warmup: 10,
                sigma: 0.2,
                decay: 1.0,
                decay_every: 1000,
                decades: 0.0,
            };
            let mut actor = pendulum_actor(e);
            let mut adder = Collect::default();
            for _ in 0..50 {
                actor.step(&mut env, &mut adder).expect("step");
            }
            adder.0
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn a_restored_state_continues_the_same_transitions() {
        let e = Exploration {
            warmup: 20,
            sigma: 0.3,
            decay: 0.9,
            decay_every: 25,
            decades: 0.0,
        };
        let mut env = PendulumEnv::new(Objective::Reward, 2.0, 4).expect("pendulum");
        let mut actor = pendulum_actor(e);
        let mut adder = Collect::default();
        for _ in 0..130 {
            actor.step(&mut env, &mut adder).expect("step");
        }
        // Mid-episode: the state carries the observation in progress.
        let (saved, saved_env) = (actor.state(), env.clone());
        assert!(actor.in_episode() && saved.obs.is_some());
        let mut rest = Collect::default();
        for _ in 0..100 {
            actor.step(&mut env, &mut rest).expect("step");
        }
        // Another seed: only the restored state can make the two runs agree.
        let layout = Layout::mlp(3, &[8], 1, Activation::Tanh).expect("valid layout");
        let mut resumed = Actor::new(Mlp::new(layout, 3), e, 1234);
        resumed.restore_state(saved).expect("restore");
        let mut env = saved_env;
        let mut again = Collect::default();
        for _ in 0..100 {
            resumed.step(&mut env, &mut again).expect("step");
        }
        assert_eq!(rest.0, again.0);
        assert_eq!(resumed.steps(), 230);
        // A state whose observation does not fit the policy is refused.
        let mut bad = resumed.state();
        bad.obs = Some(vec![0.0; 5]);
        assert!(resumed.restore_state(bad).is_err());
    }

    /// A Pendulum whose resets fail (as a lost env-server's do: a remote error) while
    /// `failing` is set.
    struct FlakyReset {
        inner: PendulumEnv,
        failing: bool,
    }

    impl Env for FlakyReset {
        fn spec(&self) -> &lcrl_physics::EnvSpec {
            self.inner.spec()
        }
        fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
            if self.failing {
                return Err(EnvError::remote(std::io::Error::other("env-server gone")));
            }
            self.inner.reset(seed)
        }
        fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
            self.inner.reset_to(state)
        }
        fn step(&mut self, action: &[f64]) -> Result<lcrl_physics::Step, EnvError> {
            self.inner.step(action)
        }
    }

    #[test]
    fn a_failed_reset_leaves_the_actor_able_to_step_again() {
        let e = Exploration {
            warmup: 0,
            sigma: 0.1,
            decay: 1.0,
            decay_every: 1000,
            decades: 0.0,
        };
        let mut env = FlakyReset {
            inner: PendulumEnv::new(Objective::Reward, 2.0, 4).expect("pendulum"),
            failing: true,
        };
        let mut actor = pendulum_actor(e);
        let mut adder = Collect::default();
        assert!(actor.step(&mut env, &mut adder).is_err());
        assert!(adder.0.is_empty() && !actor.in_episode() && actor.steps() == 0);
        // The server is back: the next step starts an episode and publishes normally.
        env.failing = false;
        for _ in 0..3 {
            actor
                .step(&mut env, &mut adder)
                .expect("step after the failure");
        }
        assert_eq!(adder.0.len(), 3);
        assert!(
            adder
                .0
                .iter()
                .all(|t| t.action.len() == 1 && t.obs.len() == 3)
        );
    }

    fn conditional_run(seed: u64, steps: usize) -> (Actor, Vec<Record>) {
        let mut env = PendulumEnv::new(Objective::Reward, 2.0, 4).expect("pendulum");
        let e = Exploration {
            warmup: 0,
            sigma: 0.0,
            decay: 1.0,
            decay_every: 1000,
            decades: 0.0,
        };
        // π(s | α) reads the 3 observations and 2 weights.
        let layout = Layout::mlp(5, &[8], 1, Activation::Tanh).expect("valid layout");
        let mut actor = Actor::new(Mlp::new(layout, 3), e, seed).with_preferences(2);
        let mut adder = Collect::default();
        for _ in 0..steps {
            actor.step(&mut env, &mut adder).expect("step");
        }
        (actor, adder.0)
    }

    #[test]
    fn preferences_are_drawn_per_episode_and_condition_the_policy() {
        let (actor, t) = conditional_run(9, 1000);
        let episodes: Vec<&[f32]> = t.chunks(200).map(|e| e[0].alpha.as_slice()).collect();
        for (k, episode) in t.chunks(200).enumerate() {
            // One α per episode, on the simplex.
            assert!(
                episode.iter().all(|x| x.alpha == episode[0].alpha),
                "episode {k}"
            );
            let a = &episode[0].alpha;
            assert_eq!(a.len(), 2);
            assert!((0.0..=1.0).contains(&a[0]) && (a[0] + a[1] - 1.0).abs() < 1e-6);
        }
        for pair in episodes.windows(2) {
            assert_ne!(pair[0], pair[1], "a new episode draws a new α");
        }
        // Without noise the action is π([s, α]).
        for r in t.iter().step_by(37) {
            let input: Vec<f32> = r.obs.iter().chain(&r.alpha).copied().collect();
            let mut expected = [0.0f32];
            actor.policy().act(&input, &mut expected).expect("act");
            assert_eq!(r.action.as_slice(), &expected);
        }
        assert_eq!(actor.alpha(), t[999].alpha.as_slice());
        // Seeded: the same seed draws the same α, another seed others.
        assert_eq!(conditional_run(9, 1000).1, t);
        assert_ne!(conditional_run(10, 1000).1[0].alpha, t[0].alpha);
    }

    #[test]
    fn one_objective_draws_nothing_and_changes_nothing() {
        let run = |conditional: bool| {
            let mut env = PendulumEnv::new(Objective::Reward, 2.0, 4).expect("pendulum");
            let e = Exploration {
                warmup: 10,
                sigma: 0.2,
                decay: 1.0,
                decay_every: 1000,
                decades: 0.0,
            };
            let mut actor = pendulum_actor(e);
            if conditional {
                actor = actor.with_preferences(1);
            }
            let mut adder = Collect::default();
            for _ in 0..450 {
                actor.step(&mut env, &mut adder).expect("step");
            }
            adder.0
        };
        let plain = run(false);
        assert_eq!(run(true), plain);
        assert!(plain.iter().all(|x| x.alpha.is_empty()));
    }
}
