//! TD3 (Fujimoto et al. 2018; the paper's Algorithm 3) and the machinery all three agents
//! share: [`Td3Core`] holds the actor π, the twin critics Q1, Q2, their targets and
//! optimisers, and has one method per line of the pseudocode:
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
//! With `td3.threads = 2` an update runs on a pool of two threads ([`Td3Core::on_threads`]):
//! the steps of Q1 and Q2 (with the LC agents' surrogate fit beside Q2's), the two target
//! critics, and the critic's and constraint's parts of the actor gradient are the halves of
//! `agents::join`, and `lcrl_nn` splits the other large products, Adam steps and Polyak
//! averages by rows or halves; each part keeps its own buffers, so the results are the same
//! bits as with one thread.
//!
//! **Conditional multi-objective agents** (`reward_dim = k > 1`): every transition carries the
//! preference weights α of its episode (one per objective, on the simplex). α is appended to
//! the actor's input, `π(s | α)` reads `[s, α]`, and to the critics', `Q(s, a, α)` reads
//! `[s, a, α]` and returns one value per objective, each trained on its own reward
//! component. The actor maximises `mean α · Q1(s, π(s | α), α)` (plus the constraint term).
//! With `k = 1` there is no α and every network and number is as in single-objective TD3.

use lcrl_nn::{Activation, Adam, Layout, Mlp, Workspace, polyak};
use lcrl_physics::BandConstraint;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::AgentState;
use crate::config::{AgentKind, Td3Config};
use crate::replay::{Batch, ReplayBuffer};
use crate::surrogate::{Surrogate, stage_pairs};
use crate::{Agent, AgentError, AgentShape, UpdateStats, join, named_tensors};

/// Preference weights per transition for `reward_dim` reward components: none for one
/// component, one weight per component otherwise.
pub fn preference_dim(reward_dim: usize) -> usize {
    if reward_dim > 1 { reward_dim } else { 0 }
}

fn check_rows(what: &str, got: usize, expected: usize) -> Result<(), AgentError> {
    if got == expected {
        Ok(())
    } else {
        Err(AgentError::Config(format!(
            "{what}: expected {expected} values, got {got}"
        )))
    }
}

/// Writes the critic's input rows `[s_b, a_b, α_b]` (`[s_b, a_b]` when `alpha_dim = 0`).
#[allow(clippy::too_many_arguments)]
fn stage_critic_input(
    ws: &mut Workspace,
    states: &[f32],
    actions: &[f32],
    alpha: &[f32],
    rows: usize,
    state_dim: usize,
    action_dim: usize,
    alpha_dim: usize,
) -> Result<(), AgentError> {
    if alpha_dim == 0 {
        return stage_pairs(ws, states, actions, rows, state_dim, action_dim);
    }
    check_rows("state rows", states.len(), rows * state_dim)?;
    check_rows("action rows", actions.len(), rows * action_dim)?;
    check_rows("preference rows", alpha.len(), rows * alpha_dim)?;
    let input = ws.input_mut(rows)?;
    let (sd, ad) = (state_dim, action_dim);
    for (((row, s), a), w) in input
        .chunks_exact_mut(sd + ad + alpha_dim)
        .zip(states.chunks_exact(sd))
        .zip(actions.chunks_exact(ad))
        .zip(alpha.chunks_exact(alpha_dim))
    {
        row[..sd].copy_from_slice(s);
        row[sd..sd + ad].copy_from_slice(a);
        row[sd + ad..].copy_from_slice(w);
    }
    Ok(())
}

/// The actor's input rows `[s_b, α_b]` into `out`.
fn conditioned_states(
    states: &[f32],
    alpha: &[f32],
    rows: usize,
    state_dim: usize,
    alpha_dim: usize,
    out: &mut Vec<f32>,
) -> Result<(), AgentError> {
    check_rows("state rows", states.len(), rows * state_dim)?;
    check_rows("preference rows", alpha.len(), rows * alpha_dim)?;
    out.clear();
    for (s, w) in states
        .chunks_exact(state_dim)
        .zip(alpha.chunks_exact(alpha_dim))
    {
        out.extend_from_slice(s);
        out.extend_from_slice(w);
    }
    Ok(())
}

/// One critic's Adam step on `mean (Q(s, a) − y)²` with its own network, optimiser,
/// workspace and gradient buffer `d_q`; returns its loss and `Σ Q(s, a)` before the step.
#[allow(clippy::too_many_arguments)]
fn critic_step(
    critic: &mut Mlp,
    adam: &mut Adam,
    ws: &mut Workspace,
    d_q: &mut Vec<f32>,
    batch: &Batch,
    y: &[f32],
    (sd, ad, kd): (usize, usize, usize),
) -> Result<(f32, f64), AgentError> {
    let b = batch.size;
    let n = y.len() as f32;
    stage_critic_input(ws, &batch.obs, &batch.action, &batch.alpha, b, sd, ad, kd)?;
    let q = critic.forward_in_place(ws)?;
    d_q.clear();
    let mut sse = 0.0f64;
    for (&q, &y) in q.iter().zip(y) {
        let r = q - y;
        sse += f64::from(r) * f64::from(r);
        d_q.push(2.0 * r / n);
    }
    let q_sum = q.iter().map(|&q| f64::from(q)).sum();
    let loss = (sse / f64::from(n)) as f32;
    critic.zero_grad();
    critic.backward(ws, d_q)?;
    let (params, grads) = critic.params_and_grads_mut();
    adam.step(params, grads)?;
    Ok((loss, q_sum))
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

/// Sets its flag when dropped.
struct SetOnDrop<'a>(&'a AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// TD3's networks, optimisers and buffers, preallocated for one batch size.
pub struct Td3Core {
    state_dim: usize,
    action_dim: usize,
    reward_dim: usize,
    /// Length of α: `reward_dim` for the conditional multi-objective agents, else 0.
    alpha_dim: usize,
    batch_size: usize,
    cfg: Td3Config,

    actor: Mlp,
    actor_target: Mlp,
    critic1: Mlp,
    critic2: Mlp,
    critic1_target: Mlp,
    critic2_target: Mlp,
    actor_adam: Adam,
    critic1_adam: Adam,
    critic2_adam: Adam,

    actor_ws: Workspace,
    critic1_ws: Workspace,
    critic2_ws: Workspace,
    /// `td3.threads = 2`: the pool of two threads an update runs on ([`Td3Core::on_threads`]):
    /// the independent halves of an update (the two critics' steps, the critic's and the
    /// surrogate's parts of the actor gradient) at once, and the large matrix products of the
    /// rest split by rows. Each half's arithmetic and buffers are its own, so the bits do not
    /// depend on it. `None` with one thread.
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Sections whose halves went through the pool's `join` (tests check that path ran).
    parallel_sections: u64,

    /// Base of the target-policy noise: update k draws from stream k of this generator,
    /// from its start (see [`Td3Core::critic_targets`]).
    noise_rng: ChaCha8Rng,
    /// False forces the target networks to run even on all-terminal batches (tests,
    /// benchmarks).
    skip_terminal_targets: bool,
    /// Batches whose critic target ran the target networks.
    target_passes: u64,
    updates: u64,

    /// a' = π'(s') + noise, then π(s) for the actor step; and dL/da.
    actions: Vec<f32>,
    d_actions: Vec<f32>,
    /// min_i Q'_i(s', a'), dL/dQ (Q1, and Q2's of its own for its thread), dL/dÔ.
    q_min: Vec<f32>,
    d_q: Vec<f32>,
    d_q2: Vec<f32>,
    d_o: Vec<f32>,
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
        if !(1..=2).contains(&cfg.threads) {
            return Err(AgentError::Config(format!(
                "td3.threads must be 1 or 2, got {}",
                cfg.threads
            )));
        }
        let pool = if cfg.threads > 1 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(cfg.threads)
                .thread_name(|i| format!("learner-update-{i}"))
                .build()
                .map_err(|e| {
                    AgentError::Config(format!(
                        "td3.threads = {}: could not start the update's threads: {e}",
                        cfg.threads
                    ))
                })?;
            Some(Arc::new(pool))
        } else {
            None
        };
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
            state_dim: sd,
            action_dim: ad,
            reward_dim: rd,
            alpha_dim: kd,
            batch_size: b,
            cfg: cfg.clone(),
            actor_adam: Adam::new(actor.params().len(), f64::from(cfg.actor_lr)),
            critic1_adam: Adam::new(critic1.params().len(), f64::from(cfg.critic_lr)),
            critic2_adam: Adam::new(critic2.params().len(), f64::from(cfg.critic_lr)),
            actor_ws: actor.workspace(b),
            critic1_ws: critic1.workspace(b),
            critic2_ws: critic2.workspace(b),
            pool,
            parallel_sections: 0,
            // θ' ← θ, φ' ← φ.
            actor_target: actor.clone(),
            critic1_target: critic1.clone(),
            critic2_target: critic2.clone(),
            actor,
            critic1,
            critic2,
            noise_rng: ChaCha8Rng::seed_from_u64(derive_seed(seed, 4)),
            skip_terminal_targets: true,
            target_passes: 0,
            updates: 0,
            actions: Vec::with_capacity(b * ad),
            d_actions: Vec::with_capacity(b * ad),
            q_min: Vec::with_capacity(b * rd),
            d_q: Vec::with_capacity(b * rd),
            d_q2: Vec::with_capacity(b * rd),
            d_o: Vec::with_capacity(b),
            actor_input: Vec::with_capacity(b * (sd + kd)),
        })
    }

    pub fn actor(&self) -> &Mlp {
        &self.actor
    }

    pub fn critic1(&self) -> &Mlp {
        &self.critic1
    }

    /// Length of the preference vector α (0 for single-objective agents).
    pub fn alpha_dim(&self) -> usize {
        self.alpha_dim
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Threads an update runs on (`td3.threads`: 1 or 2).
    pub fn threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or(1, |pool| pool.current_num_threads())
    }

    /// Runs `f` (an agent's whole update) on the update pool when `td3.threads = 2`, else
    /// here. On the pool, `agents::join` runs its halves at once and the networks' large
    /// products split by rows (`lcrl_nn`); one thread takes exactly the code path of before.
    pub fn on_threads<R: Send>(
        pool: Option<Arc<rayon::ThreadPool>>,
        f: impl FnOnce() -> R + Send,
    ) -> R {
        let Some(pool) = pool else {
            return f();
        };
        pool.install(|| {
            // The other thread stays on call for the whole update: it takes every half the
            // update offers (`rayon::yield_now` steals) instead of falling asleep between
            // products and waking tens of microseconds late for the next. It is the first job
            // this thread pushes, so it is the first the other takes (rayon's thieves take
            // the oldest); this thread only pops jobs it pushed after it.
            let done = AtomicBool::new(false);
            let (r, ()) = rayon::join(
                || {
                    // Set on the way out, a panic included: join waits for the other half.
                    let _done = SetOnDrop(&done);
                    f()
                },
                || {
                    while !done.load(Ordering::Acquire) {
                        if let Some(rayon::Yield::Idle) = rayon::yield_now() {
                            std::hint::spin_loop();
                        }
                    }
                },
            );
            r
        })
    }

    /// The update pool, for [`Td3Core::on_threads`] (shared: the agent's update borrows the
    /// core mutably while it runs).
    pub fn pool(&self) -> Option<Arc<rayon::ThreadPool>> {
        self.pool.clone()
    }

    /// Sections of updates so far whose halves went through the update pool's `join`.
    pub fn parallel_sections(&self) -> u64 {
        self.parallel_sections
    }

    /// Most rows one batch may have (the workspaces' size).
    pub fn batch_capacity(&self) -> usize {
        self.batch_size
    }

    /// Learning rates in use (actor, critics).
    pub fn learning_rates(&self) -> (f64, f64) {
        (self.actor_adam.lr(), self.critic1_adam.lr())
    }

    /// `false` runs the target networks on every batch, terminal or not (for the
    /// equivalence test and benchmarks); the default `true` skips them when `d = 1` for the
    /// whole batch.
    pub fn set_skip_terminal_targets(&mut self, skip: bool) {
        self.skip_terminal_targets = skip;
    }

    /// Batches on which the target networks ran.
    pub fn target_passes(&self) -> u64 {
        self.target_passes
    }

    fn check_batch(&self, batch: &Batch) -> Result<(), AgentError> {
        let b = batch.size;
        let shapes = [
            ("batch.obs", batch.obs.len(), b * self.state_dim),
            ("batch.action", batch.action.len(), b * self.action_dim),
            ("batch.reward", batch.reward.len(), b * self.reward_dim),
            ("batch.next_obs", batch.next_obs.len(), b * self.state_dim),
            ("batch.done", batch.done.len(), b),
            ("batch.alpha", batch.alpha.len(), b * self.alpha_dim),
        ];
        for (what, got, expected) in shapes {
            if got != expected {
                return Err(AgentError::Config(format!(
                    "{what}: expected {expected} values, got {got}"
                )));
            }
        }
        if b == 0 || b > self.batch_size {
            return Err(AgentError::Config(format!(
                "batch of {b} rows outside 1..={}",
                self.batch_size
            )));
        }
        Ok(())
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
        self.critic1_adam.set_lr(critic_lr);
        self.critic2_adam.set_lr(critic_lr);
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
        if rewards.len() != b * rd {
            return Err(AgentError::Config(format!(
                "rewards: expected {} values, got {}",
                b * rd,
                rewards.len()
            )));
        }
        y.clear();
        if self.skip_terminal_targets && batch.all_terminal() {
            y.extend_from_slice(rewards);
            return Ok(());
        }
        self.target_passes += 1;

        // a' = clip(π'(s') + clip(N(0, σ), −c, c), −1, 1)
        let mut rng = self.noise_rng.clone();
        rng.set_stream(self.updates);
        let (sigma, c) = (self.cfg.target_noise, self.cfg.target_noise_clip);
        let (sd, ad, kd) = (self.state_dim, self.action_dim, self.alpha_dim);
        let next_input = if kd == 0 {
            &batch.next_obs
        } else {
            conditioned_states(
                &batch.next_obs,
                &batch.alpha,
                b,
                sd,
                kd,
                &mut self.actor_input,
            )?;
            &self.actor_input
        };
        let next = self
            .actor_target
            .forward(&mut self.actor_ws, next_input, b)?;
        self.actions.clear();
        self.actions.extend(next.iter().map(|&a| {
            let eps: f32 = rng.sample::<f32, _>(StandardNormal) * sigma;
            (a + eps.clamp(-c, c)).clamp(-1.0, 1.0)
        }));

        // min_i Q'_i(s', a')
        for ws in [&mut self.critic1_ws, &mut self.critic2_ws] {
            stage_critic_input(
                ws,
                &batch.next_obs,
                &self.actions,
                &batch.alpha,
                b,
                sd,
                ad,
                kd,
            )?;
        }
        let (target1, target2) = (&self.critic1_target, &self.critic2_target);
        let (ws1, ws2) = (&mut self.critic1_ws, &mut self.critic2_ws);
        let (q1, q2, two) = join(
            true,
            || target1.forward_in_place(ws1),
            || target2.forward_in_place(ws2),
        );
        self.parallel_sections += u64::from(two);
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

    /// [`Td3Core::update_critics`], with `side` (work that reads neither critic, such as the
    /// LC agents' surrogate fit) run after Q2's step, on Q2's thread when `td3.threads = 2`.
    /// With one thread the order is Q1, Q2, `side`; the two critics' steps are independent
    /// given the batch and `y` (each its own network, optimiser, workspace and gradient
    /// buffer), so either way every number is the same.
    pub fn update_critics_beside<R: Send>(
        &mut self,
        batch: &Batch,
        y: &[f32],
        side: impl FnOnce() -> R + Send,
    ) -> Result<(CriticStats, R), AgentError> {
        self.check_batch(batch)?;
        let b = batch.size;
        if y.len() != b * self.reward_dim {
            return Err(AgentError::Config(format!(
                "critic targets: expected {} values, got {}",
                b * self.reward_dim,
                y.len()
            )));
        }
        let dims = (self.state_dim, self.action_dim, self.alpha_dim);
        let Self {
            critic1,
            critic2,
            critic1_adam,
            critic2_adam,
            critic1_ws,
            critic2_ws,
            d_q,
            d_q2,
            parallel_sections,
            ..
        } = self;
        let (first, (second, side), two) = join(
            true,
            || critic_step(critic1, critic1_adam, critic1_ws, d_q, batch, y, dims),
            || {
                let step = critic_step(critic2, critic2_adam, critic2_ws, d_q2, batch, y, dims);
                (step, side())
            },
        );
        *parallel_sections += u64::from(two);
        let ((loss1, q_sum), (loss2, _)) = (first?, second?);
        let n = (b * self.reward_dim) as f32;
        Ok((
            CriticStats {
                critic1_loss: loss1,
                critic2_loss: loss2,
                q_mean: (q_sum / f64::from(n)) as f32,
            },
            side,
        ))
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
        let (sd, ad, kd) = (self.state_dim, self.action_dim, self.alpha_dim);
        check_rows("preference rows", alpha.len(), rows * kd)?;
        // Q1's part and the constraint's part read the same actions and nothing of each
        // other's: with two threads they run at once, and the constraint's gradient is added
        // afterwards, as one thread adds it.
        let parallel = constraint.is_some();
        let Self {
            critic1,
            critic1_ws,
            d_q,
            d_o,
            d_actions,
            parallel_sections,
            ..
        } = self;
        let critic_part = || -> Result<f64, AgentError> {
            stage_critic_input(critic1_ws, states, actions, alpha, rows, sd, ad, kd)?;
            let q = critic1.forward_in_place(critic1_ws)?;
            let objective;
            d_q.clear();
            if kd == 0 {
                // mean Q1(s, a) and d(−mean Q1)/da through Q1's action columns.
                objective = q.iter().map(|&q| f64::from(q)).sum::<f64>() / rows as f64;
                d_q.resize(rows, -1.0 / rows as f32);
            } else {
                // mean α · Q1(s, a, α): component j of row b has weight α_bj, so its
                // upstream gradient in the loss −J is −α_bj / B.
                objective = q
                    .iter()
                    .zip(alpha)
                    .map(|(&q, &w)| f64::from(w) * f64::from(q))
                    .sum::<f64>()
                    / rows as f64;
                d_q.extend(alpha.iter().map(|&w| -w / rows as f32));
            }
            let d_a = critic1.input_grad(critic1_ws, d_q, sd..sd + ad)?;
            d_actions.clear();
            d_actions.extend_from_slice(d_a);
            Ok(objective)
        };
        // β C(Ô(s, a)): d(−β C/B)/da = −(β/B) C'(Ô) ∂Ô/∂a.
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
        let (critic, constraint, two) = join(parallel, critic_part, constraint_part);
        *parallel_sections += u64::from(two);
        let mut objective = critic?;
        if let Some((term, vjp)) = constraint? {
            check_rows("constraint action gradient", vjp.len(), d_actions.len())?;
            objective += term;
            for (acc, &g) in d_actions.iter_mut().zip(vjp) {
                *acc += g;
            }
        }
        Ok((objective as f32, d_actions))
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
        // π(s | α), kept in the actor's workspace for the backward pass.
        let input = if self.alpha_dim == 0 {
            &batch.obs
        } else {
            conditioned_states(
                &batch.obs,
                &batch.alpha,
                b,
                self.state_dim,
                self.alpha_dim,
                &mut self.actor_input,
            )?;
            &self.actor_input
        };
        let pi = self.actor.forward(&mut self.actor_ws, input, b)?;
        let mut actions = std::mem::take(&mut self.actions);
        actions.clear();
        actions.extend_from_slice(pi);
        let objective = self
            .actor_objective_gradient(&batch.obs, &actions, &batch.alpha, b, constraint)
            .map(|(j, _)| j);
        self.actions = actions;
        let objective = objective?;
        self.actor.zero_grad();
        // Ours: + ρ · mean_b Σ_i z_bi² on the tanh pre-activations (0 turns it off).
        self.actor.backward_with_preactivation_penalty(
            &mut self.actor_ws,
            &self.d_actions,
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
        polyak(self.critic1_target.params_mut(), self.critic1.params(), tau)?;
        polyak(self.critic2_target.params_mut(), self.critic2.params(), tau)?;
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
        let (sd, ad, kd) = (self.state_dim, self.action_dim, self.alpha_dim);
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
            stage_critic_input(
                &mut self.critic1_ws,
                &s,
                &actions[start * ad..(start + n) * ad],
                &w,
                n,
                sd,
                ad,
                kd,
            )?;
            out.extend_from_slice(self.critic1.forward_in_place(&mut self.critic1_ws)?);
            start += n;
        }
        Ok(out)
    }

    /// Every network's tensors: `actor.`, `actor_target.`, `critic1.`, `critic2.`,
    /// `critic1_target.`, `critic2_target.`.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = Vec::new();
        for (prefix, net) in [
            ("actor", &self.actor),
            ("actor_target", &self.actor_target),
            ("critic1", &self.critic1),
            ("critic2", &self.critic2),
            ("critic1_target", &self.critic1_target),
            ("critic2_target", &self.critic2_target),
        ] {
            out.extend(named_tensors(prefix, net));
        }
        out
    }
}

impl Td3Core {
    /// Networks, targets, optimisers, the target-noise generator and the counters into a
    /// checkpoint ([`Agent::save_state`]).
    pub fn save_state(&self, state: &mut AgentState) {
        for (name, net) in [
            ("actor", &self.actor),
            ("actor_target", &self.actor_target),
            ("critic1", &self.critic1),
            ("critic2", &self.critic2),
            ("critic1_target", &self.critic1_target),
            ("critic2_target", &self.critic2_target),
        ] {
            state.put_tensor(name, net.params());
        }
        state.put_adam("actor", &self.actor_adam);
        state.put_adam("critic1", &self.critic1_adam);
        state.put_adam("critic2", &self.critic2_adam);
        state.put_rng("target_noise", &self.noise_rng);
        state.put_counter("updates", self.updates);
        state.put_counter("target_passes", self.target_passes);
        state.put_counter(
            "skip_terminal_targets",
            u64::from(self.skip_terminal_targets),
        );
    }

    /// Restores [`Td3Core::save_state`]'s entries (same layouts).
    pub fn load_state(&mut self, state: &AgentState) -> Result<(), AgentError> {
        for (name, net) in [
            ("actor", &mut self.actor),
            ("actor_target", &mut self.actor_target),
            ("critic1", &mut self.critic1),
            ("critic2", &mut self.critic2),
            ("critic1_target", &mut self.critic1_target),
            ("critic2_target", &mut self.critic2_target),
        ] {
            let params = state.tensor(name, net.params().len())?;
            net.load_params(params)?;
        }
        state.restore_adam("actor", &mut self.actor_adam)?;
        state.restore_adam("critic1", &mut self.critic1_adam)?;
        state.restore_adam("critic2", &mut self.critic2_adam)?;
        self.noise_rng = state.rng("target_noise")?;
        self.updates = state.counter("updates")?;
        self.target_passes = state.counter("target_passes")?;
        self.skip_terminal_targets = state.counter("skip_terminal_targets")? != 0;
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

    /// One update of the paper's TD3 (its Algorithm 1, with κ C(o) in the reward).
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
        Td3Core::on_threads(self.core.pool(), || self.update_steps(batch))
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
