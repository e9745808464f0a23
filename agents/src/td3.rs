//! TD3 (Fujimoto et al. 2018; the paper's Algorithm S1, in its Supplementary Information)
//! and the machinery all three agents share: [`Td3Core`] holds the actor π, the twin critics
//! Q1, Q2, their targets and optimisers, and has one method per line of the pseudocode:
//!
//! ```text
//! a' ← clip(π'(s') + clip(N(0, σ), −c, c), −1, 1)
//! y  ← r + γ (1 − d) min_i Q'_i(s', a')                 critic_targets
//! θ_i ← θ_i − λ ∇ mean (Q_i(s, a) − y)²                 update_critics
//! every policy_delay updates:
//!   φ ← φ + λ ∇ mean [Q1(s, π(s)) (+ β C(Ô(s, π(s))))]  update_actor
//!       (ours: − ρ mean Σ z², z the actor's tanh pre-activations, ρ = preactivation_penalty)
//!   θ'_i ← τ θ_i + (1 − τ) θ'_i, φ' ← τ φ + (1 − τ) φ   update_targets
//! ```
//!
//! Actions are in the normalised units `[−1, 1]` of the actor's tanh output.
//!
//! With `td3.threads = 2` an update runs on a pool of two threads ([`crate::parallel`]): the
//! steps of Q1 and Q2 (with the LC agents' surrogate fit beside Q2's), the two target
//! critics, and the critic's and constraint's parts of the actor gradient are the halves of
//! its sections, with the same bits as with one thread.
//!
//! **Conditional multi-objective agents** (`reward_dim = k > 1`): every transition carries the
//! preference weights α of its episode (one per objective, on the simplex). α is appended to
//! the actor's input, `π(s | α)` reads `[s, α]`, and to the critics', `Q(s, a, α)` reads
//! `[s, a, α]` and returns one value per objective, each trained on its own reward
//! component. The actor maximises `mean α · Q1(s, π(s | α), α)` (plus the constraint term).
//! With `k = 1` there is no α and every network and number is as in single-objective TD3.

use lcrl_nn::{Activation, Adam, Layout, Mlp, Workspace, check_len, mse_step, polyak};
use lcrl_physics::BandConstraint;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::AgentState;
use crate::config::{AgentKind, Td3Config};
use crate::parallel::{Sections, UpdatePool};
use crate::replay::{Batch, ReplayBuffer};
use crate::surrogate::{Surrogate, stage_pairs};
use crate::{Agent, AgentError, AgentShape, UpdateStats, named_tensors};

/// Preference weights per transition for `reward_dim` reward components: none for one
/// component, one weight per component otherwise.
pub fn preference_dim(reward_dim: usize) -> usize {
    if reward_dim > 1 { reward_dim } else { 0 }
}

/// Widths of the networks' inputs: the state, the action and the preference weights α
/// (none for single-objective agents).
#[derive(Debug, Clone, Copy)]
struct Dims {
    state: usize,
    action: usize,
    alpha: usize,
}

/// Rows of a critic's input `[s_b, a_b, α_b]` (`[s_b, a_b]` without α).
#[derive(Clone, Copy)]
struct CriticInput<'a> {
    states: &'a [f32],
    actions: &'a [f32],
    alpha: &'a [f32],
    rows: usize,
    dims: Dims,
}

impl CriticInput<'_> {
    /// Writes the rows into `ws`'s input.
    fn stage(&self, ws: &mut Workspace) -> Result<(), AgentError> {
        let Dims {
            state: sd,
            action: ad,
            alpha: kd,
        } = self.dims;
        let rows = self.rows;
        if kd == 0 {
            return stage_pairs(ws, self.states, self.actions, rows, sd, ad);
        }
        check_len("state rows", rows * sd, self.states.len())?;
        check_len("action rows", rows * ad, self.actions.len())?;
        check_len("preference rows", rows * kd, self.alpha.len())?;
        let input = ws.input_mut(rows)?;
        for (((row, s), a), w) in input
            .chunks_exact_mut(sd + ad + kd)
            .zip(self.states.chunks_exact(sd))
            .zip(self.actions.chunks_exact(ad))
            .zip(self.alpha.chunks_exact(kd))
        {
            row[..sd].copy_from_slice(s);
            row[sd..sd + ad].copy_from_slice(a);
            row[sd + ad..].copy_from_slice(w);
        }
        Ok(())
    }
}

/// The actor's input rows: `s` itself, or `[s_b, α_b]` written into `buf` for the
/// conditional agents.
fn policy_input<'a>(
    states: &'a [f32],
    alpha: &[f32],
    rows: usize,
    dims: Dims,
    buf: &'a mut Vec<f32>,
) -> Result<&'a [f32], AgentError> {
    if dims.alpha == 0 {
        return Ok(states);
    }
    check_len("state rows", rows * dims.state, states.len())?;
    check_len("preference rows", rows * dims.alpha, alpha.len())?;
    buf.clear();
    for (s, w) in states
        .chunks_exact(dims.state)
        .zip(alpha.chunks_exact(dims.alpha))
    {
        buf.extend_from_slice(s);
        buf.extend_from_slice(w);
    }
    Ok(buf.as_slice())
}

/// One of the twin critics `Q_i` with its target `Q'_i` and everything its step writes
/// (optimiser, workspace, gradient buffer), so that the two critics' work can run at once.
struct Critic {
    net: Mlp,
    target: Mlp,
    adam: Adam,
    ws: Workspace,
    /// dL/dQ.
    d_q: Vec<f32>,
}

impl Critic {
    /// `θ' ← θ`.
    fn new(net: Mlp, lr: f32, batch_size: usize, reward_dim: usize) -> Self {
        Self {
            target: net.clone(),
            adam: Adam::new(net.params().len(), f64::from(lr)),
            ws: net.workspace(batch_size),
            d_q: Vec::with_capacity(batch_size * reward_dim),
            net,
        }
    }

    /// `Q_i(s, a)`.
    fn value(&mut self, pairs: CriticInput<'_>) -> Result<&[f32], AgentError> {
        pairs.stage(&mut self.ws)?;
        Ok(self.net.forward_in_place(&mut self.ws)?)
    }

    /// `Q'_i(s', a')`.
    fn target_value(&mut self, pairs: CriticInput<'_>) -> Result<&[f32], AgentError> {
        pairs.stage(&mut self.ws)?;
        Ok(self.target.forward_in_place(&mut self.ws)?)
    }

    /// One Adam step on `mean (Q_i(s, a) − y)²`; returns the loss and `Σ Q_i(s, a)`, both
    /// before the step.
    fn step(&mut self, pairs: CriticInput<'_>, y: &[f32]) -> Result<(f32, f64), AgentError> {
        pairs.stage(&mut self.ws)?;
        let loss = mse_step(
            &mut self.net,
            &mut self.adam,
            &mut self.ws,
            y,
            &mut self.d_q,
        )?;
        let q_sum = self.ws.output().iter().map(|&q| f64::from(q)).sum();
        Ok((loss, q_sum))
    }
}

/// Seeds of the networks and the target-noise stream, derived from the run's seed:
/// SplitMix64 of (SplitMix64 of `seed`) + k. Hashing the seed first keeps these streams
/// apart from other roles' streams derived from the same seed by a one-level mix.
pub(crate) fn derive_seed(seed: u64, k: u64) -> u64 {
    use lcrl_proto::seed::splitmix64;
    splitmix64(splitmix64(seed).wrapping_add(k))
}

/// The LC agents' term in the actor objective, `β · C(Ô(s, π(s)))`: the surrogate gives `Ô`
/// and `∂Ô/∂a`, the band constraint gives `C` and `C'`.
pub struct ConstraintTerm<'a> {
    pub beta: f32,
    pub constraint: &'a BandConstraint,
    pub surrogate: &'a mut dyn Surrogate,
}

/// What [`Td3Core::update_critics`] measured on its batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CriticStats {
    pub critic1_loss: f32,
    pub critic2_loss: f32,
    /// Mean of Q1(s, a) over the batch's rows (and reward components), before the step.
    pub q_mean: f32,
}

/// The buffers of the actor objective's gradient: dL/dÔ and dL/da.
struct ActorGradient {
    d_o: Vec<f32>,
    d_actions: Vec<f32>,
}

impl ActorGradient {
    /// `J(a) = mean_b [α_b · Q1(s_b, a_b, α_b) + β C(Ô(s_b, a_b))]` at `pairs`' actions and
    /// the gradient of the loss `−J` with respect to them ([`Td3Core::actor_objective_gradient`]).
    fn of_objective<'g>(
        &'g mut self,
        q1: &mut Critic,
        sections: &mut Sections,
        pairs: CriticInput<'_>,
        constraint: Option<ConstraintTerm<'_>>,
    ) -> Result<(f32, &'g [f32]), AgentError> {
        let CriticInput {
            states,
            actions,
            alpha,
            rows,
            dims,
        } = pairs;
        check_len("preference rows", rows * dims.alpha, alpha.len())?;
        let (d_o, d_actions) = (&mut self.d_o, &mut self.d_actions);
        let critic_part = || -> Result<f64, AgentError> {
            pairs.stage(&mut q1.ws)?;
            let q = q1.net.forward_in_place(&mut q1.ws)?;
            let objective;
            q1.d_q.clear();
            if dims.alpha == 0 {
                // mean Q1(s, a) and d(−mean Q1)/da through Q1's action columns.
                objective = q.iter().map(|&q| f64::from(q)).sum::<f64>() / rows as f64;
                q1.d_q.resize(rows, -1.0 / rows as f32);
            } else {
                // mean α · Q1(s, a, α): component j of row b has weight α_bj, so its
                // upstream gradient in the loss −J is −α_bj / B.
                objective = q
                    .iter()
                    .zip(alpha)
                    .map(|(&q, &w)| f64::from(w) * f64::from(q))
                    .sum::<f64>()
                    / rows as f64;
                q1.d_q.extend(alpha.iter().map(|&w| -w / rows as f32));
            }
            let action_columns = dims.state..dims.state + dims.action;
            let d_a = q1.net.input_grad(&mut q1.ws, &q1.d_q, action_columns)?;
            d_actions.clear();
            d_actions.extend_from_slice(d_a);
            Ok(objective)
        };
        // β C(Ô(s, a)): d(−β C/B)/da = −(β/B) C'(Ô) ∂Ô/∂a.
        let parallel = constraint.is_some();
        let constraint_part = move || -> Result<Option<(f64, &[f32])>, AgentError> {
            let Some(term) = constraint else {
                return Ok(None);
            };
            let surrogate = term.surrogate;
            let o_hat = surrogate.predict(states, actions, rows)?;
            let beta = f64::from(term.beta);
            let mut penalty = 0.0f64;
            d_o.clear();
            for &o in o_hat {
                let o = f64::from(o);
                penalty += term.constraint.value(o);
                d_o.push((-beta * term.constraint.derivative(o) / rows as f64) as f32);
            }
            let vjp = surrogate.action_vjp(states, actions, rows, d_o)?;
            Ok(Some((beta * penalty / rows as f64, vjp)))
        };
        // The two parts read the same actions and nothing of each other's; the constraint's
        // gradient is added afterwards, as with one thread.
        let (critic, constraint) = sections.join_if(parallel, critic_part, constraint_part);
        let mut objective = critic?;
        if let Some((term, vjp)) = constraint? {
            check_len(
                "constraint action gradient",
                self.d_actions.len(),
                vjp.len(),
            )?;
            objective += term;
            for (acc, &g) in self.d_actions.iter_mut().zip(vjp) {
                *acc += g;
            }
        }
        Ok((objective as f32, &self.d_actions))
    }
}

/// The six networks under their checkpoint names, in checkpoint order, borrowed with `&` or
/// `&mut`: `networks!(self, &)`.
macro_rules! networks {
    ($core:expr, $($borrow:tt)+) => {
        [
            ("actor", $($borrow)+ $core.actor),
            ("actor_target", $($borrow)+ $core.actor_target),
            ("critic1", $($borrow)+ $core.critic1.net),
            ("critic2", $($borrow)+ $core.critic2.net),
            ("critic1_target", $($borrow)+ $core.critic1.target),
            ("critic2_target", $($borrow)+ $core.critic2.target),
        ]
    };
}

/// TD3's networks, optimisers and buffers, preallocated for one batch size.
pub struct Td3Core {
    dims: Dims,
    reward_dim: usize,
    batch_size: usize,
    cfg: Td3Config,

    actor: Mlp,
    actor_target: Mlp,
    actor_adam: Adam,
    actor_ws: Workspace,
    critic1: Critic,
    critic2: Critic,

    /// `td3.threads`: the pool an update runs on ([`Td3Core::pool`]), and the sections whose
    /// halves ran on it.
    pool: UpdatePool,
    sections: Sections,

    /// Base of the target-policy noise: update k draws from stream k of this generator,
    /// from its start (see [`Td3Core::critic_targets`]).
    noise_rng: ChaCha8Rng,
    /// Tests: false forces the target networks to run even on all-terminal batches.
    #[cfg(test)]
    skip_terminal_targets: bool,
    /// Batches whose critic target ran the target networks.
    target_passes: u64,
    updates: u64,

    /// a' = π'(s') + noise.
    actions: Vec<f32>,
    /// min_i Q'_i(s', a').
    q_min: Vec<f32>,
    gradient: ActorGradient,
    /// Conditional agents: the actor's input rows `[s, α]` (or `[s', α]`).
    actor_input: Vec<f32>,
}

impl Td3Core {
    pub fn new(cfg: &Td3Config, shape: &AgentShape, seed: u64) -> Result<Self, AgentError> {
        let (sd, ad, rd) = (shape.state_dim, shape.action_dim, shape.reward_dim);
        if sd == 0 || ad == 0 || rd == 0 {
            return Err(AgentError::Config(format!(
                "state, action and reward dimensions must be positive (got {sd}, {ad}, {rd})"
            )));
        }
        if cfg.batch_size == 0 || cfg.policy_delay == 0 {
            return Err(AgentError::Config(
                "td3.batch_size and td3.policy_delay must be at least 1".into(),
            ));
        }
        let pool = UpdatePool::new(cfg.threads)?;
        let b = cfg.batch_size;
        let kd = preference_dim(rd);
        let mut actor = Mlp::new(
            Layout::mlp(sd + kd, &cfg.hidden, ad, Activation::Tanh)?,
            derive_seed(seed, 1),
        );
        let critic = |k| -> Result<Mlp, AgentError> {
            Ok(Mlp::new(
                Layout::mlp(sd + ad + kd, &cfg.hidden, rd, Activation::Identity)?,
                derive_seed(seed, k),
            ))
        };
        let (mut critic1, mut critic2) = (critic(2)?, critic(3)?);
        // Ours, `td3.state_input = false`: the state columns stay zero for good, and the
        // target networks, cloned below, inherit the pin.
        let pinned_state = cfg.pinned_state(sd);
        for net in [&mut actor, &mut critic1, &mut critic2] {
            net.pin_inputs(pinned_state.clone())?;
        }
        Ok(Self {
            dims: Dims {
                state: sd,
                action: ad,
                alpha: kd,
            },
            reward_dim: rd,
            batch_size: b,
            cfg: cfg.clone(),
            actor_adam: Adam::new(actor.params().len(), f64::from(cfg.actor_lr)),
            actor_ws: actor.workspace(b),
            // φ' ← φ (and θ'_i ← θ_i in `Critic::new`).
            actor_target: actor.clone(),
            actor,
            critic1: Critic::new(critic1, cfg.critic_lr, b, rd),
            critic2: Critic::new(critic2, cfg.critic_lr, b, rd),
            pool,
            sections: Sections::default(),
            noise_rng: ChaCha8Rng::seed_from_u64(derive_seed(seed, 4)),
            #[cfg(test)]
            skip_terminal_targets: true,
            target_passes: 0,
            updates: 0,
            actions: Vec::with_capacity(b * ad),
            q_min: Vec::with_capacity(b * rd),
            gradient: ActorGradient {
                d_o: Vec::with_capacity(b),
                d_actions: Vec::with_capacity(b * ad),
            },
            actor_input: Vec::with_capacity(b * (sd + kd)),
        })
    }

    pub fn actor(&self) -> &Mlp {
        &self.actor
    }

    pub fn critic1(&self) -> &Mlp {
        &self.critic1.net
    }

    /// Length of the preference vector α (0 for single-objective agents).
    pub fn alpha_dim(&self) -> usize {
        self.dims.alpha
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Threads an update runs on (`td3.threads`: 1 or 2).
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }

    /// The pool an agent runs its whole update on ([`UpdatePool::run`]); a shared handle,
    /// since the update borrows the core mutably while it runs.
    pub fn pool(&self) -> UpdatePool {
        self.pool.clone()
    }

    /// Sections of updates so far whose halves went through the update pool's `join`.
    pub fn parallel_sections(&self) -> u64 {
        self.sections.joined()
    }

    /// Most rows one batch may have (the workspaces' size).
    pub fn batch_capacity(&self) -> usize {
        self.batch_size
    }

    /// Learning rates in use (actor, critics).
    pub fn learning_rates(&self) -> (f64, f64) {
        (self.actor_adam.lr(), self.critic1.adam.lr())
    }

    /// Tests: `false` runs the target networks on every batch, terminal or not; the default
    /// `true` skips them when `d = 1` for the whole batch.
    #[cfg(test)]
    pub fn set_skip_terminal_targets(&mut self, skip: bool) {
        self.skip_terminal_targets = skip;
    }

    #[cfg(test)]
    fn skips_terminal_targets(&self) -> bool {
        self.skip_terminal_targets
    }

    #[cfg(not(test))]
    fn skips_terminal_targets(&self) -> bool {
        true
    }

    /// Batches on which the target networks ran.
    pub fn target_passes(&self) -> u64 {
        self.target_passes
    }

    fn check_batch(&self, batch: &Batch) -> Result<(), AgentError> {
        let b = batch.size;
        let Dims {
            state: sd,
            action: ad,
            alpha: kd,
        } = self.dims;
        check_len("batch.obs", b * sd, batch.obs.len())?;
        check_len("batch.action", b * ad, batch.action.len())?;
        check_len("batch.reward", b * self.reward_dim, batch.reward.len())?;
        check_len("batch.next_obs", b * sd, batch.next_obs.len())?;
        check_len("batch.done", b, batch.done.len())?;
        check_len("batch.alpha", b * kd, batch.alpha.len())?;
        if b == 0 || b > self.batch_size {
            return Err(AgentError::Config(format!(
                "batch of {b} rows outside 1..={}",
                self.batch_size
            )));
        }
        Ok(())
    }

    /// The batch's `(s, a)` rows (with α) as a critic's input.
    fn batch_pairs<'a>(&self, batch: &'a Batch) -> CriticInput<'a> {
        CriticInput {
            states: &batch.obs,
            actions: &batch.action,
            alpha: &batch.alpha,
            rows: batch.size,
            dims: self.dims,
        }
    }

    /// lr ← lr₀ · decay^⌊k / every⌋ before update k (0-based): the rates change after every
    /// `lr_decay_every` updates. Computed from k rather than multiplied in place, so it does
    /// not drift and survives a checkpoint restore of the update count.
    pub fn decay_learning_rates(&mut self) {
        let every = self.cfg.lr_decay_every;
        let steps = self.updates.checked_div(every).unwrap_or(0);
        let factor = f64::from(self.cfg.lr_decay).powi(steps.min(i32::MAX as u64) as i32);
        self.actor_adam
            .set_lr(f64::from(self.cfg.actor_lr) * factor);
        let critic_lr = f64::from(self.cfg.critic_lr) * factor;
        self.critic1.adam.set_lr(critic_lr);
        self.critic2.adam.set_lr(critic_lr);
    }

    /// `y = r + γ (1 − d) min_i Q'_i(s', a')`, `a' = clip(π'(s') + clip(N(0, σ), −c, c), −1, 1)`,
    /// per reward component, into `y` (`batch × reward_dim`).
    ///
    /// When every transition is terminal (`d = 1`; every CEBAF batch) `y = r` exactly and the
    /// target networks are skipped. The full path gives the same bits: `(1 − 1) · q = ±0` and
    /// `r ± 0 = r` for finite `q`. The noise of update k is drawn from stream k of the noise
    /// generator, from its start, so skipping the draws does not shift the noise of later
    /// updates: skipped or not, every later update sees the same `a'`.
    pub fn critic_targets(
        &mut self,
        batch: &Batch,
        rewards: &[f32],
        y: &mut Vec<f32>,
    ) -> Result<(), AgentError> {
        self.check_batch(batch)?;
        let (b, rd) = (batch.size, self.reward_dim);
        check_len("rewards", b * rd, rewards.len())?;
        y.clear();
        if self.skips_terminal_targets() && batch.all_terminal() {
            y.extend_from_slice(rewards);
            return Ok(());
        }
        self.target_passes += 1;

        // a' = clip(π'(s') + clip(N(0, σ), −c, c), −1, 1)
        let mut rng = self.noise_rng.clone();
        rng.set_stream(self.updates);
        let (sigma, c) = (self.cfg.target_noise, self.cfg.target_noise_clip);
        let next_input = policy_input(
            &batch.next_obs,
            &batch.alpha,
            b,
            self.dims,
            &mut self.actor_input,
        )?;
        let next = self
            .actor_target
            .forward(&mut self.actor_ws, next_input, b)?;
        self.actions.clear();
        self.actions.extend(next.iter().map(|&a| {
            let eps: f32 = rng.sample::<f32, _>(StandardNormal) * sigma;
            (a + eps.clamp(-c, c)).clamp(-1.0, 1.0)
        }));

        // min_i Q'_i(s', a')
        let next_pairs = CriticInput {
            states: &batch.next_obs,
            actions: &self.actions,
            alpha: &batch.alpha,
            rows: b,
            dims: self.dims,
        };
        let (q1, q2) = self.sections.join(
            || self.critic1.target_value(next_pairs),
            || self.critic2.target_value(next_pairs),
        );
        let (q1, q2) = (q1?, q2?);
        self.q_min.clear();
        self.q_min.extend_from_slice(q1);
        for (m, &q) in self.q_min.iter_mut().zip(q2) {
            *m = m.min(q);
        }

        // y = r + γ (1 − d) min_i Q'_i
        let gamma = self.cfg.gamma;
        for ((r_row, q_row), &d) in rewards
            .chunks_exact(rd)
            .zip(self.q_min.chunks_exact(rd))
            .zip(&batch.done)
        {
            y.extend(
                r_row
                    .iter()
                    .zip(q_row)
                    .map(|(&r, &q)| r + gamma * (1.0 - d) * q),
            );
        }
        Ok(())
    }

    /// One Adam step of each critic on `mean (Q_i(s, a) − y)²` (mean over rows and reward
    /// components); returns each critic's loss and the batch's mean Q1(s, a), read off the
    /// forward passes the step makes anyway.
    pub fn update_critics(&mut self, batch: &Batch, y: &[f32]) -> Result<CriticStats, AgentError> {
        self.update_critics_beside(batch, y, || ())
            .map(|(stats, ())| stats)
    }

    /// [`Td3Core::update_critics`], with `beside` (work that reads neither critic: the LC
    /// agents' surrogate fit) after Q2's step, in Q2's half of the section. The two critics'
    /// steps are independent given the batch and `y`, so the order does not change a bit.
    pub fn update_critics_beside<R: Send>(
        &mut self,
        batch: &Batch,
        y: &[f32],
        beside: impl FnOnce() -> R + Send,
    ) -> Result<(CriticStats, R), AgentError> {
        self.check_batch(batch)?;
        let rows = batch.size * self.reward_dim;
        check_len("critic targets", rows, y.len())?;
        let pairs = self.batch_pairs(batch);
        let (first, (second, beside)) = self.sections.join(
            || self.critic1.step(pairs, y),
            || (self.critic2.step(pairs, y), beside()),
        );
        let ((loss1, q_sum), (loss2, _)) = (first?, second?);
        let stats = CriticStats {
            critic1_loss: loss1,
            critic2_loss: loss2,
            q_mean: (q_sum / f64::from(rows as f32)) as f32,
        };
        Ok((stats, beside))
    }

    /// The actor's objective `J(a) = mean_b [α_b · Q1(s_b, a_b, α_b) + β C(Ô(s_b, a_b))]` at
    /// the given actions (the constraint part only with `constraint`), and the gradient of the
    /// loss `−J` with respect to the actions, `batch × action_dim`.
    ///
    /// `states` are the environment's states (the surrogate reads them as they are), `alpha`
    /// the rows' preference weights: empty for single-objective agents, whose objective is Q1
    /// itself, `rows × reward_dim` for the conditional multi-objective agents.
    pub fn actor_objective_gradient(
        &mut self,
        states: &[f32],
        actions: &[f32],
        alpha: &[f32],
        rows: usize,
        constraint: Option<ConstraintTerm<'_>>,
    ) -> Result<(f32, &[f32]), AgentError> {
        let pairs = CriticInput {
            states,
            actions,
            alpha,
            rows,
            dims: self.dims,
        };
        self.gradient
            .of_objective(&mut self.critic1, &mut self.sections, pairs, constraint)
    }

    /// One Adam step of the actor on `−J(π(s))` ([`Td3Core::actor_objective_gradient`]);
    /// returns the loss `−J`.
    pub fn update_actor(
        &mut self,
        batch: &Batch,
        constraint: Option<ConstraintTerm<'_>>,
    ) -> Result<f32, AgentError> {
        self.check_batch(batch)?;
        let b = batch.size;
        // a = π(s | α), kept in the actor's workspace for the backward pass.
        let input = policy_input(
            &batch.obs,
            &batch.alpha,
            b,
            self.dims,
            &mut self.actor_input,
        )?;
        let actions = self.actor.forward(&mut self.actor_ws, input, b)?;
        let pairs = CriticInput {
            states: &batch.obs,
            actions,
            alpha: &batch.alpha,
            rows: b,
            dims: self.dims,
        };
        let (objective, d_actions) =
            self.gradient
                .of_objective(&mut self.critic1, &mut self.sections, pairs, constraint)?;
        // φ ← φ + λ ∇J: one Adam step on −J. Ours: + ρ · mean_b Σ_i z_bi² on the tanh
        // pre-activations (0 turns it off).
        self.actor.zero_grad();
        self.actor.backward_with_preactivation_penalty(
            &mut self.actor_ws,
            d_actions,
            self.cfg.preactivation_penalty / b as f32,
        )?;
        let (params, grads) = self.actor.params_and_grads_mut();
        self.actor_adam.step(params, grads)?;
        Ok(-objective)
    }

    /// θ'_i ← τ θ_i + (1 − τ) θ'_i, φ' ← τ φ + (1 − τ) φ'.
    pub fn update_targets(&mut self) -> Result<(), AgentError> {
        let tau = self.cfg.tau;
        polyak(self.actor_target.params_mut(), self.actor.params(), tau)?;
        for critic in [&mut self.critic1, &mut self.critic2] {
            polyak(critic.target.params_mut(), critic.net.params(), tau)?;
        }
        Ok(())
    }

    /// Whether this update (the k-th, 1-based) steps the actor: every `policy_delay`-th, as
    /// in Fujimoto et al.'s reference code.
    pub fn policy_update_due(&self) -> bool {
        (self.updates + 1).is_multiple_of(self.cfg.policy_delay)
    }

    /// Ends an update.
    pub fn count_update(&mut self) {
        self.updates += 1;
    }

    /// Q1(s, a) of `rows` rows (`rows × reward_dim`), in chunks of the batch size.
    ///
    /// `states` are rows of the actor's input: `s`, or `[s, α]` for the conditional
    /// multi-objective agents (so that the critic is asked about the preference the policy
    /// was asked about).
    pub fn critic_value(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<Vec<f32>, AgentError> {
        let Dims {
            state: sd,
            action: ad,
            alpha: kd,
        } = self.dims;
        let width = sd + kd;
        if states.len() != rows * width || actions.len() != rows * ad {
            return Err(AgentError::Config(format!(
                "critic_value: {rows} rows need {} state and {} action values, got {} and {}",
                rows * width,
                rows * ad,
                states.len(),
                actions.len()
            )));
        }
        let (mut s, mut w) = (Vec::new(), Vec::new());
        let mut out = Vec::with_capacity(rows * self.reward_dim);
        let mut start = 0;
        while start < rows {
            let n = self.batch_size.min(rows - start);
            let chunk = &states[start * width..(start + n) * width];
            s.clear();
            w.clear();
            for row in chunk.chunks_exact(width) {
                s.extend_from_slice(&row[..sd]);
                w.extend_from_slice(&row[sd..]);
            }
            let pairs = CriticInput {
                states: &s,
                actions: &actions[start * ad..(start + n) * ad],
                alpha: &w,
                rows: n,
                dims: self.dims,
            };
            out.extend_from_slice(self.critic1.value(pairs)?);
            start += n;
        }
        Ok(out)
    }

    /// Every network's tensors under its name: `actor.`, `actor_target.`, `critic1.`, ….
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        networks!(self, &)
            .into_iter()
            .flat_map(|(prefix, net)| named_tensors(prefix, net))
            .collect()
    }
}

impl Td3Core {
    /// Networks, targets, optimisers, the target-noise generator and the counters into a
    /// checkpoint ([`Agent::save_state`]).
    pub fn save_state(&self, state: &mut AgentState) {
        for (name, net) in networks!(self, &) {
            state.put_tensor(name, net.params());
        }
        state.put_adam("actor", &self.actor_adam);
        state.put_adam("critic1", &self.critic1.adam);
        state.put_adam("critic2", &self.critic2.adam);
        state.put_rng("target_noise", &self.noise_rng);
        state.put_counter("updates", self.updates);
        state.put_counter("target_passes", self.target_passes);
        // 1 but in the tests that force the target networks; kept so that checkpoints keep
        // their layout.
        state.put_counter(
            "skip_terminal_targets",
            u64::from(self.skips_terminal_targets()),
        );
    }

    /// Restores [`Td3Core::save_state`]'s entries (same layouts).
    pub fn load_state(&mut self, state: &AgentState) -> Result<(), AgentError> {
        for (name, net) in networks!(self, &mut) {
            let params = state.tensor(name, net.params().len())?;
            net.load_params(params)?;
        }
        state.restore_adam("actor", &mut self.actor_adam)?;
        state.restore_adam("critic1", &mut self.critic1.adam)?;
        state.restore_adam("critic2", &mut self.critic2.adam)?;
        self.noise_rng = state.rng("target_noise")?;
        self.updates = state.counter("updates")?;
        self.target_passes = state.counter("target_passes")?;
        // Outside the tests every batch skips the target networks where it may, which gives
        // the same bits as running them (`critic_targets`).
        let _skip = state.counter("skip_terminal_targets")? != 0;
        #[cfg(test)]
        self.set_skip_terminal_targets(_skip);
        Ok(())
    }
}

/// `r + C(o)`: TD3 carries the constraint in its reward (added to every reward component).
pub fn penalised_rewards(
    batch: &Batch,
    constraint: &BandConstraint,
    observable_dim: usize,
    out: &mut Vec<f32>,
) -> Result<(), AgentError> {
    let (b, od, k) = (batch.size, observable_dim, constraint.observable);
    if k >= od
        || batch.observables.len() != b * od
        || b == 0
        || !batch.reward.len().is_multiple_of(b)
    {
        return Err(AgentError::Config(format!(
            "observable {k} of a batch of {b} rows with {} observables and {} rewards",
            batch.observables.len(),
            batch.reward.len()
        )));
    }
    let rd = batch.reward.len() / b;
    out.clear();
    for (r_row, o_row) in batch
        .reward
        .chunks_exact(rd)
        .zip(batch.observables.chunks_exact(od))
    {
        let c = constraint.value(f64::from(o_row[k])) as f32;
        out.extend(r_row.iter().map(|&r| r + c));
    }
    Ok(())
}

/// TD3's penalty `κ C(o)` as a band constraint: `C` with κ times its slope. What TD3 adds
/// to its reward, and so what its critic learns.
pub fn penalty(constraint: &BandConstraint, penalty_weight: f64) -> BandConstraint {
    BandConstraint {
        weight: constraint.weight * penalty_weight,
        ..*constraint
    }
}

/// TD3 with the energy penalty in the reward, `r + κ C(o)`: the paper's baseline (κ = 1).
pub struct Td3 {
    core: Td3Core,
    constraint: BandConstraint,
    observable_dim: usize,
    rewards: Vec<f32>,
    y: Vec<f32>,
}

impl Td3 {
    /// `penalty_weight` is κ in TD3's reward `r + κ C(o)` (the paper's TD3: κ = 1).
    pub fn new(
        cfg: &Td3Config,
        shape: &AgentShape,
        penalty_weight: f64,
        seed: u64,
    ) -> Result<Self, AgentError> {
        super::check_constraint(shape)?;
        if !(penalty_weight.is_finite() && penalty_weight > 0.0) {
            return Err(AgentError::Config(format!(
                "constraint.penalty_weight must be a positive number, got {penalty_weight}"
            )));
        }
        let constraint = penalty(&shape.constraint, penalty_weight);
        Ok(Self {
            core: Td3Core::new(cfg, shape, seed)?,
            constraint,
            observable_dim: shape.observable_dim,
            rewards: Vec::with_capacity(cfg.batch_size * shape.reward_dim),
            y: Vec::with_capacity(cfg.batch_size * shape.reward_dim),
        })
    }

    /// One update of TD3 (the paper's Algorithm S1), with κ C(o) in the reward.
    fn update_steps(&mut self, batch: &Batch) -> Result<UpdateStats, AgentError> {
        self.core.decay_learning_rates();
        // r ← r + κ C(o)
        penalised_rewards(
            batch,
            &self.constraint,
            self.observable_dim,
            &mut self.rewards,
        )?;
        // y ← r + γ (1 − d) min_i Q'_i(s', a')
        self.core
            .critic_targets(batch, &self.rewards, &mut self.y)?;
        // Q_i ← argmin mean (Q_i(s, a) − y)²
        let critics = self.core.update_critics(batch, &self.y)?;
        // every policy_delay updates: π ← argmax mean Q1(s, π(s)); soft target update
        let mut actor_loss = None;
        if self.core.policy_update_due() {
            actor_loss = Some(self.core.update_actor(batch, None)?);
            self.core.update_targets()?;
        }
        self.core.count_update();
        Ok(UpdateStats::new(critics, actor_loss, None))
    }
}

impl Agent for Td3 {
    fn kind(&self) -> AgentKind {
        AgentKind::Td3
    }

    fn core(&self) -> &Td3Core {
        &self.core
    }

    fn core_mut(&mut self) -> &mut Td3Core {
        &mut self.core
    }

    fn update(&mut self, batch: &Batch, _replay: &ReplayBuffer) -> Result<UpdateStats, AgentError> {
        self.core.pool().run(|| self.update_steps(batch))
    }

    fn tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        self.core.tensors()
    }

    fn save_state(&self) -> AgentState {
        let mut state = AgentState::new(AgentKind::Td3.name());
        self.core.save_state(&mut state);
        state
    }

    fn load_state(&mut self, state: &AgentState) -> Result<(), AgentError> {
        state.expect_agent(AgentKind::Td3.name())?;
        self.core.load_state(state)
    }
}
