//! The actor process: supervision on a current-thread tokio runtime on the main thread, the
//! step loop on a thread of its own.
//!
//! - The main thread's tasks: SIGINT/SIGTERM ([`terminated`]); the policy subscription,
//!   which awaits `policy-ready` through an [`AsyncListener`], drains to the newest policy
//!   and posts it to the [`Mailbox`]; a periodic status line; and, while an env-server round
//!   trip hangs, the removal of dead nodes, so a killed env-server is noticed within a
//!   fraction of a second instead of at the round-trip timeout.
//! - The step thread: env-server round trips, transitions to the learner (one that no
//!   learner took is retried, never dropped), lockstep waits, and the wait for a lost
//!   env-server to come back. It blocks on the mailbox, never spins.
//!
//! iceoryx2 ports are not `Send`: each thread has its own node and creates the ports it
//! uses there.

use std::pin::pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use lcrl_nn::Layout;
use lcrl_proto::iceoryx2::prelude::{Node, ipc::Service as Ipc};
use lcrl_proto::iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use lcrl_proto::register;
use lcrl_proto::runtime::{self, PolicyHeader, RuntimeServiceNames, StepLimit, per_actor_seed};
use lcrl_proto::wake::{AsyncListener, terminated};
use lcrl_proto::{ClientError, RunId, Status, Termination};
use tracing::{debug, error, info, warn};

use crate::mailbox::{Mailbox, Stop, Wake};
use crate::remote::{
    PolicyUpdate, PublishAdder, Rejoin, RemoteEnv, RemoteError, check_hash, into_client_error,
    latest_policy, server_lost,
};
use crate::safety::SafetyModels;
use crate::{Actor, ActorError, Exploration, LoadPolicyError};

/// Longest wait on `policy-ready` before looking at the subscriber anyway: the current
/// policy reaches a late joiner from the history, without a notification.
const POLICY_SLICE: Duration = Duration::from_millis(50);
/// How often the supervision looks for a hanging round trip.
const REAP_EVERY: Duration = Duration::from_millis(100);
/// A round trip in flight this long makes the supervision remove dead nodes (an
/// env-server answers in microseconds; one that takes this long may have been killed).
const REAP_AFTER: Duration = Duration::from_millis(200);
/// One attempt to find a restarted env-server's spec.
const RECONNECT_SLICE: Duration = Duration::from_millis(500);
/// Pause before retrying a transition that no learner took, or whose send a signal cut
/// short: a backoff, so neither case spins.
const RETRY_PENDING: Duration = Duration::from_millis(20);
/// The status line says what holds the step thread once it has been held this long.
const HELD_AFTER: Duration = Duration::from_secs(1);

/// What an actor process is asked to do.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    pub run: RunId,
    pub problem: String,
    pub actor_id: u64,
    /// This start of the actor process ([`runtime::incarnation`]): a restart under the same
    /// id counts its sequence numbers from 1 again, and the learner tells it apart by this.
    pub incarnation: u64,
    /// Base seed of the exploration and env streams (by default the learner's).
    pub seed: Option<u64>,
    /// After each transition, wait for weights that account for it.
    pub lockstep: bool,
    /// Wait for the learner's first policy, for the env-server at start, and for each
    /// round trip.
    pub timeout: Duration,
    /// How long to wait for a lost env-server to come back: `None` without limit, zero
    /// not at all.
    pub env_wait: Option<Duration>,
    /// Period of the status line (`None`: no status line).
    pub status_every: Option<Duration>,
    /// Requests refused by the env-server in a row (its machine protection, a watchdog
    /// restore) after which the actor gives up; each one before resets and carries on.
    pub max_refusals: u32,
    /// Under an energy interlock, project each target onto the band the agent's model
    /// predicts ([`crate::safety`]); false: send targets as drawn.
    pub safety_filter: bool,
    /// On a machine that ramps, hand over the ramp's intermediate settings as transitions
    /// too ([`Actor::set_ramp_transitions`]).
    pub ramp_transitions: bool,
}

/// Whether a refusal of `status` is the machine's answer to this one request (a reset and
/// another action may be accepted) rather than a disagreement no retry can mend.
fn refusal_passes(status: Status) -> bool {
    !matches!(
        status,
        Status::VersionMismatch
            | Status::WrongDimension
            | Status::UnknownRequest
            | Status::TooManyActors
    )
}

/// The env-server's state as the status line reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EnvState {
    Connecting = 0,
    Connected = 1,
    Waiting = 2,
}

/// What the step thread shares with the supervision, for the status line and the reaper.
struct StepStatus {
    origin: Instant,
    steps: AtomicU64,
    sent: AtomicU64,
    /// Transition sends a signal interrupted (each retried).
    interrupted: AtomicU64,
    version: AtomicU64,
    restarts: AtomicU64,
    env: AtomicU8,
    /// When `env` last changed (µs since `origin`).
    env_since: AtomicU64,
    /// When the round trip in flight began (µs since `origin`, plus one; 0 when none is).
    /// It includes publishing the step's transition, which the learner's full buffer holds.
    round_trip: AtomicU64,
    /// When the step thread began waiting for a lockstep policy (same encoding).
    lockstep_wait: AtomicU64,
    /// When the pending transition began waiting for a learner to take it (same encoding).
    pending: AtomicU64,
    /// Moves the energy interlock undid, in all and after the warm-up, and targets the
    /// safety filter moved.
    trips: AtomicU64,
    trips_after_warmup: AtomicU64,
    filtered: AtomicU64,
}

impl StepStatus {
    fn new(version: u64) -> Self {
        Self {
            origin: Instant::now(),
            steps: AtomicU64::new(0),
            sent: AtomicU64::new(0),
            interrupted: AtomicU64::new(0),
            version: AtomicU64::new(version),
            restarts: AtomicU64::new(0),
            env: AtomicU8::new(EnvState::Connecting as u8),
            env_since: AtomicU64::new(0),
            round_trip: AtomicU64::new(0),
            lockstep_wait: AtomicU64::new(0),
            pending: AtomicU64::new(0),
            trips: AtomicU64::new(0),
            trips_after_warmup: AtomicU64::new(0),
            filtered: AtomicU64::new(0),
        }
    }

    fn now_us(&self) -> u64 {
        self.origin.elapsed().as_micros() as u64
    }

    fn set_env(&self, state: EnvState) {
        self.env_since.store(self.now_us(), Ordering::Relaxed);
        self.env.store(state as u8, Ordering::Relaxed);
    }

    fn env(&self) -> (EnvState, Duration) {
        let state = match self.env.load(Ordering::Relaxed) {
            1 => EnvState::Connected,
            2 => EnvState::Waiting,
            _ => EnvState::Connecting,
        };
        let since = self.env_since.load(Ordering::Relaxed);
        (
            state,
            Duration::from_micros(self.now_us().saturating_sub(since)),
        )
    }

    fn begin(&self, what: &AtomicU64) {
        what.store(self.now_us() + 1, Ordering::Relaxed);
    }

    fn end(&self, what: &AtomicU64) {
        what.store(0, Ordering::Relaxed);
    }

    /// How long `what` (begun with [`Self::begin`]) has lasted; `None` when it is not under way.
    fn lasting(&self, what: &AtomicU64) -> Option<Duration> {
        match what.load(Ordering::Relaxed) {
            0 => None,
            began => Some(Duration::from_micros(
                self.now_us().saturating_sub(began - 1),
            )),
        }
    }

    /// Whether a round trip has been in flight for longer than `limit`.
    fn round_trip_longer_than(&self, limit: Duration) -> bool {
        self.lasting(&self.round_trip).is_some_and(|d| d > limit)
    }
}

/// Run the actor until the learner's final policy or a signal; returns the steps taken.
pub fn run(options: &ActorOptions, termination: Termination) -> Result<u64, RemoteError> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| RemoteError::Process {
            what: "supervision runtime",
            reason: e.to_string(),
        })?;
    runtime.block_on(supervise(options, termination))
}

/// The newest policy, waiting up to `timeout` for the first.
async fn first_policy(
    subscriber: &PolicySubscriber,
    ready: &AsyncListener,
    timeout: Duration,
) -> Result<Option<PolicyUpdate>, RemoteError> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(update) = latest_policy(subscriber)? {
            return Ok(Some(update));
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        ready.wait_timeout(left.min(POLICY_SLICE)).await?;
    }
}

type PolicySubscriber = lcrl_proto::iceoryx2::port::subscriber::Subscriber<
    lcrl_proto::iceoryx2::prelude::ipc::Service,
    [f32],
    PolicyHeader,
>;

/// Post every new policy to the mailbox until the learner's final one.
async fn forward_policies(
    subscriber: &PolicySubscriber,
    ready: &AsyncListener,
    mailbox: &Mailbox,
) -> Result<(), RemoteError> {
    loop {
        if let Some(update) = latest_policy(subscriber)? {
            let last = update.is_final();
            mailbox.post(update);
            if last {
                return Ok(());
            }
        }
        ready.wait_timeout(POLICY_SLICE).await?;
    }
}

/// Waits for the next tick of `interval`, or forever without one.
async fn tick(interval: &mut Option<tokio::time::Interval>) {
    match interval {
        Some(i) => {
            i.tick().await;
        }
        None => std::future::pending().await,
    }
}

async fn supervise(options: &ActorOptions, termination: Termination) -> Result<u64, RemoteError> {
    let run = &options.run;
    let names = RuntimeServiceNames::new(run);
    // The supervision's node: the policy subscription lives on this thread.
    let node = runtime::run_node(run)?;
    let policy_service = runtime::policy_service(&node, &names)?;
    let policy_sub = runtime::policy_subscriber(&policy_service)?;
    let policy_ready = AsyncListener::new(runtime::listener(&node, &names.policy_ready)?)?;

    let first = tokio::select! {
        first = first_policy(&policy_sub, &policy_ready, options.timeout) => first?,
        () = terminated(termination) => return Ok(0),
    };
    let first = first.ok_or_else(|| RemoteError::NoLearner {
        run: run.to_string(),
        waited: options.timeout,
    })?;
    if first.is_final() {
        return Ok(0);
    }

    let mailbox = Mailbox::new();
    let progress = Arc::new(StepStatus::new(first.header.version));
    let (done_tx, mut done) = tokio::sync::oneshot::channel();
    let step_thread = {
        let (options, mailbox, progress) = (options.clone(), mailbox.clone(), progress.clone());
        std::thread::Builder::new()
            .name(format!("actor-{}-steps", options.actor_id))
            .spawn(move || {
                let result = step_loop(&options, &first, &mailbox, &progress, termination);
                // The env-server connection lives in this thread's storage: drop it here.
                RemoteEnv::disconnect();
                let _ = done_tx.send(result);
            })
            .map_err(|e| RemoteError::Process {
                what: "step thread",
                reason: e.to_string(),
            })?
    };

    let mut forward = pin!(forward_policies(&policy_sub, &policy_ready, &mailbox));
    let mut signal = pin!(terminated(termination));
    let (mut forwarding, mut signalled) = (true, false);
    let mut failure = None;
    let mut status = options
        .status_every
        .map(|period| tokio::time::interval_at(tokio::time::Instant::now() + period, period));
    let mut last_status = (Instant::now(), 0u64);
    let mut reaper = tokio::time::interval(REAP_EVERY);
    reaper.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);

    let outcome = loop {
        tokio::select! {
            result = &mut done => {
                break result.unwrap_or_else(|_| Err(RemoteError::Process {
                    what: "step loop",
                    reason: "it ended without a result".into(),
                }));
            }
            result = &mut forward, if forwarding => {
                forwarding = false;
                if let Err(e) = result {
                    error!("actor {}: the policy subscription failed: {e}", options.actor_id);
                    failure = Some(e);
                    mailbox.stop(Stop::Failed);
                }
            }
            () = &mut signal, if !signalled => {
                signalled = true;
                info!("actor {}: termination requested, stopping", options.actor_id);
                mailbox.stop(Stop::Interrupted);
            }
            () = tick(&mut status) => log_status(options, &progress, &mut last_status),
            _ = reaper.tick() => {
                if progress.round_trip_longer_than(REAP_AFTER) {
                    // A killed env-server's step server stays registered until its node is
                    // reaped; then the hanging request sees the server gone.
                    match run.reap_dead_nodes().map(|n| n.dead) {
                        Ok(0) => {}
                        Ok(n) => debug!("removed {n} dead node(s) of run {run}"),
                        Err(e) => debug!("looking for dead nodes: {e}"),
                    }
                }
            }
        }
    };
    if step_thread.join().is_err() {
        error!("actor {}: the step thread panicked", options.actor_id);
    }
    // A last status line: what this incarnation took and delivered in all.
    if options.status_every.is_some() {
        log_status(options, &progress, &mut last_status);
    }
    match failure {
        Some(e) => Err(e),
        None => outcome,
    }
}

fn log_status(options: &ActorOptions, progress: &StepStatus, last: &mut (Instant, u64)) {
    let steps = progress.steps.load(Ordering::Relaxed);
    let now = Instant::now();
    let rate = (steps - last.1.min(steps)) as f64 / now.duration_since(last.0).as_secs_f64();
    *last = (now, steps);
    let env = match progress.env() {
        (EnvState::Connecting, _) => "connecting".to_string(),
        (EnvState::Connected, _) => match progress.restarts.load(Ordering::Relaxed) {
            0 => "connected".to_string(),
            n => format!("connected ({n} restart(s) survived)"),
        },
        (EnvState::Waiting, since) => {
            format!(
                "gone for {:.1} s, waiting for a restart",
                since.as_secs_f64()
            )
        }
    };
    let interrupted = match progress.interrupted.load(Ordering::Relaxed) {
        0 => String::new(),
        n => format!(" ({n} sends interrupted by signals, retried)"),
    };
    let sent = progress.sent.load(Ordering::Relaxed);
    // What a stalled actor is held by, once it has been held for a while: what an operator
    // (or a failed test's log) needs to tell a slow learner from a lost one.
    let long = |what: &AtomicU64| progress.lasting(what).filter(|d| *d >= HELD_AFTER);
    let held = if let Some(d) = long(&progress.round_trip) {
        format!(
            "; step {} in flight for {:.1} s (its env-server round trip, or its transition held \
             by the learner's full buffer)",
            steps + 1,
            d.as_secs_f64()
        )
    } else if let Some(d) = long(&progress.pending) {
        format!(
            "; transition {} waiting {:.1} s for a learner to take it",
            sent + 1,
            d.as_secs_f64()
        )
    } else if let Some(d) = long(&progress.lockstep_wait) {
        format!(
            "; waiting {:.1} s for the lockstep policy accounting for transition {sent}",
            d.as_secs_f64()
        )
    } else {
        String::new()
    };
    let trips = progress.trips.load(Ordering::Relaxed);
    let filtered = progress.filtered.load(Ordering::Relaxed);
    let protection = match (trips, filtered) {
        (0, 0) => String::new(),
        _ => format!(
            "; {trips} interlock trips ({} after the warm-up), {filtered} targets moved by the \
             safety filter",
            progress.trips_after_warmup.load(Ordering::Relaxed)
        ),
    };
    info!(
        "actor {}: {steps} steps ({rate:.0} steps/s), {sent} transitions sent{interrupted}, \
         policy version {}, env-server {env}{held}{protection}",
        options.actor_id,
        progress.version.load(Ordering::Relaxed)
    );
}

/// Swap in `update`'s weights if they are new; false for the learner's final policy.
fn swap_in(
    actor: &mut Actor,
    layout: &Layout,
    current: &mut PolicyHeader,
    update: &PolicyUpdate,
    progress: &StepStatus,
) -> Result<bool, RemoteError> {
    if update.is_final() {
        return Ok(false);
    }
    check_hash(layout, &update.header)?;
    if update.header.version != current.version {
        match actor.load_policy(&update.params) {
            Ok(()) => {}
            // The learner never publishes such weights: whoever did is not to be followed.
            Err(e @ LoadPolicyError::NotFinite(_)) => {
                warn!(
                    "policy version {} refused: {e}; acting on version {} still",
                    update.header.version, current.version
                );
                return Ok(true);
            }
            Err(e @ LoadPolicyError::Layout(_)) => {
                return Err(RemoteError::Mismatch(format!("policy weights: {e}")));
            }
        }
    }
    *current = update.header;
    progress.version.store(current.version, Ordering::Relaxed);
    Ok(true)
}

/// The warm-up's reach around the setting on an interlocked machine
/// ([`Actor::set_local_warmup`]): one ramp step under a step limit (0.9 of it), else 0.1 of
/// the action range's half-width; in policy units.
fn local_warmup_radius(spec: &lcrl_proto::SpecInfo) -> f32 {
    let half_range = spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(lo, hi)| (hi - lo) / 2.0)
        .fold(f64::INFINITY, f64::min);
    let reach = spec
        .protection
        .max_step_change
        .map_or(0.1 * half_range, |x| lcrl_proto::ramp::SAFETY * x);
    (reach / half_range) as f32
}

/// Sets the learner's newest safety model, if one came since the last step, as the
/// actor's filter.
fn take_safety_model(
    actor: &mut Actor,
    models: Option<&mut SafetyModels>,
    (obs_dim, action_dim): (usize, usize),
    actor_id: u64,
) -> Result<(), RemoteError> {
    let Some(filter) = models
        .map(|m| m.newest(obs_dim, action_dim))
        .transpose()?
        .flatten()
    else {
        return Ok(());
    };
    if !actor.has_safety_filter() {
        let (lower, upper) = filter.band();
        info!(
            "actor {actor_id}: safety filter on: targets projected onto the agent's predicted \
             band [{lower}, {upper}]"
        );
    }
    actor.set_safety_filter(Some(filter));
    Ok(())
}

/// How a wait for the env-server ended.
enum Resume {
    /// It is back; the next step starts a fresh episode.
    Resumed,
    /// Training ended or a stop was requested while waiting.
    Ended,
}

/// The step thread: connects to the env-server, then steps and publishes until the
/// learner's final policy or a stop. Returns the steps taken.
fn step_loop(
    o: &ActorOptions,
    first: &PolicyUpdate,
    mailbox: &Mailbox,
    progress: &StepStatus,
    termination: Termination,
) -> Result<u64, RemoteError> {
    let Some(mut t) = Stepper::join(o, first, mailbox, progress, termination)? else {
        return Ok(0);
    };
    loop {
        if termination.requested() || mailbox.stopped().is_some() {
            return Ok(t.actor.steps());
        }
        // The newest policy before each step, also after a step that failed (a machine
        // fault waited out): its grant may have been withdrawn meanwhile.
        if !o.lockstep
            && let Some(update) = mailbox.take()
            && !t.follow(&update)?
        {
            return Ok(t.actor.steps());
        }
        let flow = if t.allowance.reached(t.actor.steps(), t.adder.sent) {
            t.wait_for_more_steps()?
        } else {
            match t.step()? {
                Flow::Next => t.deliver()?,
                other => other,
            }
        };
        if flow == Flow::Stop {
            return Ok(t.actor.steps());
        }
    }
}

/// What a phase of the step loop leads to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    /// The step went through: deliver its transition.
    Next,
    /// Back to the loop's top (the next step, or a wait for the learner).
    Again,
    /// Training ended or a stop was requested.
    Stop,
}

/// The step thread's state once it has joined the run: its actor, machine, transition
/// port and place in the step budget.
struct Stepper<'a> {
    o: &'a ActorOptions,
    mailbox: &'a Mailbox,
    progress: &'a StepStatus,
    termination: Termination,
    layout: Layout,
    actor: Actor,
    env: RemoteEnv,
    adder: PublishAdder,
    current: PolicyHeader,
    /// The steps the learner still wants from this actor (its grant of the run's budget).
    allowance: Allowance,
    /// Requests the env-server refused in a row.
    refusals: u32,
    /// MachineFault answers in a row, and when the first of them came.
    faults: Option<(u32, Instant)>,
    safety_models: Option<SafetyModels>,
    warmup: u64,
    dims: (usize, usize),
    // Fields drop in order: the ports before the node that made them.
    _transitions: PubSubFactory<Ipc, runtime::TransitionMsg, ()>,
    _node: Node<Ipc>,
}

impl<'a> Stepper<'a> {
    /// Registers with the learner, connects to the env-server and builds the actor;
    /// `None` when training ended or a stop came first.
    fn join(
        o: &'a ActorOptions,
        first: &PolicyUpdate,
        mailbox: &'a Mailbox,
        progress: &'a StepStatus,
        termination: Termination,
    ) -> Result<Option<Self>, RemoteError> {
        let run = &o.run;
        let policy = first.policy()?;
        let layout = policy.layout().clone();
        // This thread's own node for the registration and the transition ports.
        let names = RuntimeServiceNames::new(run);
        let node = runtime::run_node(run)?;
        let done = || termination.requested() || mailbox.stopped().is_some() || mailbox.has_final();
        // Registered before anything else: the learner refuses a sender without a token,
        // and its answer holds the run's seeds and exploration schedule.
        let registration = match register::register(
            &node,
            &names,
            run.as_str(),
            o.actor_id,
            o.incarnation,
            o.timeout,
            || !done(),
        ) {
            Ok(registration) => registration,
            // Stopped, or training ended before the learner answered (it serves
            // registrations only while it trains).
            Err(_) if done() => return Ok(None),
            Err(e) => return Err(e.into()),
        };
        let settings = registration.settings;
        let (actor_base, env_base) = match o.seed {
            Some(s) => (s, s),
            None => (settings.actor_seed, settings.env_seed),
        };
        let mut env = RemoteEnv::connect(
            run,
            &o.problem,
            o.actor_id,
            o.timeout,
            per_actor_seed(env_base, o.actor_id),
        )?;
        // On a protected machine a move the interlock stops on the way still yields the
        // transition of the setting it reached.
        env.keep_stopped_ramps();
        progress.set_env(EnvState::Connected);
        check_policy_fits(&env, &layout, settings.preferences)?;
        let exploration = Exploration {
            warmup: settings.warmup,
            sigma: settings.sigma,
            decay: settings.decay,
            decay_every: settings.decay_every,
            decades: settings.decades,
        };
        let mut actor = Actor::new(policy, exploration, per_actor_seed(actor_base, o.actor_id))
            .with_preferences(settings.preferences as usize);
        // Under an energy interlock, each target is first projected onto the band the
        // agent's own model predicts (once the learner has sent one).
        let dims = (env.info().obs_dim, env.info().action_dim);
        let interlocked = env.info().protection.energy_interlock_margin.is_some();
        let safety_models = match o.safety_filter && interlocked {
            true => Some(SafetyModels::subscribe(&node, &names)?),
            false => None,
        };
        if interlocked {
            actor.set_local_warmup(Some(local_warmup_radius(env.info())));
        }
        actor.set_ramp_transitions(o.ramp_transitions);
        let transitions = runtime::transition_service(&node, &names)?;
        let publisher = runtime::transition_publisher(&transitions)?;
        let notifier = runtime::notifier(&node, &names.transitions_ready)?;
        let token = registration.token;
        let adder = PublishAdder::new(publisher, notifier, o.actor_id, o.incarnation, token);
        let current = first.header;
        info!(
            "actor {} (incarnation {:#018x}) joined run {run} at policy version {} (lockstep: {})",
            o.actor_id, o.incarnation, current.version, o.lockstep
        );
        let allowance = Allowance::new(&current, o.actor_id, o.incarnation, actor.steps());
        Ok(Some(Self {
            o,
            mailbox,
            progress,
            termination,
            layout,
            actor,
            env,
            adder,
            current,
            allowance,
            refusals: 0,
            faults: None,
            safety_models,
            warmup: exploration.warmup,
            dims,
            _transitions: transitions,
            _node: node,
        }))
    }

    /// Swap in `update`'s weights and take its grant; false for the learner's final policy.
    fn follow(&mut self, update: &PolicyUpdate) -> Result<bool, RemoteError> {
        if !swap_in(
            &mut self.actor,
            &self.layout,
            &mut self.current,
            update,
            self.progress,
        )? {
            return Ok(false);
        }
        let o = self.o;
        self.allowance = Allowance::new(
            &update.header,
            o.actor_id,
            o.incarnation,
            self.actor.steps(),
        );
        Ok(true)
    }

    /// At its share of the step budget the actor waits for the learner: for the end of
    /// training, or a header that wants more (the learner's other transitions fell short).
    fn wait_for_more_steps(&mut self) -> Result<Flow, RemoteError> {
        debug!(
            "actor {}: at its share of the run's step budget ({:?}, {} sent); waiting for \
             the learner",
            self.o.actor_id, self.allowance.limit, self.adder.sent
        );
        match self.mailbox.wait_for(None, |_| true) {
            Wake::Policy(update) if !self.follow(&update)? => Ok(Flow::Stop),
            Wake::Policy(_) | Wake::TimedOut => Ok(Flow::Again),
            Wake::Stop(_) => Ok(Flow::Stop),
        }
    }

    /// One step of the actor on the machine, with the interlock trips it caused counted; a
    /// failed one is handled by [`Stepper::after_failure`].
    fn step(&mut self) -> Result<Flow, RemoteError> {
        let progress = self.progress;
        take_safety_model(
            &mut self.actor,
            self.safety_models.as_mut(),
            self.dims,
            self.o.actor_id,
        )?;
        progress
            .filtered
            .store(self.actor.filtered(), Ordering::Relaxed);
        // The warm-up's random actions are the first `warmup` steps' (`Actor::step`).
        let after_warmup = self.actor.steps() >= self.warmup;
        let trips_before = self.env.interlock_trips();
        progress.begin(&progress.round_trip);
        let stepped = self.actor.step(&mut self.env, &mut self.adder);
        progress.end(&progress.round_trip);
        let tripped = self.env.interlock_trips() - trips_before;
        progress.trips.fetch_add(tripped, Ordering::Relaxed);
        if after_warmup {
            progress
                .trips_after_warmup
                .fetch_add(tripped, Ordering::Relaxed);
        }
        if let Err(e) = stepped {
            return self.after_failure(e);
        }
        self.refusals = 0;
        if let Some((count, since)) = self.faults.take() {
            info!(
                "actor {}: the machine answers again after {count} faults in {:.1} s",
                self.o.actor_id,
                since.elapsed().as_secs_f64()
            );
            progress.set_env(EnvState::Connected);
        }
        progress.steps.store(self.actor.steps(), Ordering::Relaxed);
        Ok(Flow::Next)
    }

    /// After a failed step: wait for a lost env-server or a machine fault, start the next
    /// episode after an interlock trip or a passing refusal, or end the actor.
    fn after_failure(&mut self, e: ActorError<RemoteError>) -> Result<Flow, RemoteError> {
        let o = self.o;
        // A failed round trip (of the reset or the step) carries the connection's own
        // error; anything else ends the actor.
        let cause = match e {
            ActorError::Adder(e) => return Err(e),
            ActorError::Env(e) => match into_client_error(e) {
                Ok(cause) => cause,
                Err(e) => return Err(RemoteError::Mismatch(format!("environment: {e}"))),
            },
            ActorError::Policy(e) => return Err(RemoteError::Mismatch(e.to_string())),
            ActorError::Safety(e) => return Err(RemoteError::Mismatch(e.to_string())),
        };
        match cause {
            cause if server_lost(&cause) => {
                let resume = wait_for_env_server(
                    o,
                    &mut self.env,
                    cause,
                    (&mut self.actor, &self.layout, &mut self.current),
                    self.adder.sent,
                    self.mailbox,
                    self.progress,
                    self.termination,
                )?;
                Ok(match resume {
                    Resume::Resumed => Flow::Again,
                    Resume::Ended => Flow::Stop,
                })
            }
            // The machine cannot be driven now (a stuck cavity, a lost IOC behind the
            // env-server): wait for it as for a lost env-server, rather than spend the
            // refusal budget meant for bad requests.
            cause @ ClientError::Refused {
                status: Status::MachineFault,
                ..
            } => self.wait_out_fault(cause),
            // The move asked for left the band: the server undid it and the machine is
            // fine. Not a fault to wait out, nor a bad request: exploration (a warm-up's
            // random action) meets the interlock; the next episode starts at once, and the
            // move leaves no transition.
            cause @ ClientError::Refused {
                status: Status::InterlockTripped,
                ..
            } => {
                let trips = self.progress.trips.load(Ordering::Relaxed);
                if trips.is_power_of_two() {
                    info!(
                        "actor {}: {cause} ({trips} interlock trips so far); starting the \
                         next episode where the machine stands",
                        o.actor_id
                    );
                }
                Ok(Flow::Again)
            }
            cause @ ClientError::Refused { status, .. } if refusal_passes(status) => {
                self.refusals += 1;
                if self.refusals >= o.max_refusals {
                    return Err(RemoteError::Refusals {
                        actor_id: o.actor_id,
                        count: self.refusals,
                        last: Box::new(cause),
                    });
                }
                // The failed step took the episode with it: the next one resets.
                warn!(
                    "actor {}: {cause} ({} in a row, giving up at {}); nothing was applied; \
                     resetting and carrying on",
                    o.actor_id, self.refusals, o.max_refusals
                );
                Ok(Flow::Again)
            }
            cause => Err(cause.into()),
        }
    }

    /// A MachineFault answer: pause (longer the more in a row) and try again, until
    /// `--env-wait-s` has passed since the first.
    fn wait_out_fault(&mut self, cause: ClientError) -> Result<Flow, RemoteError> {
        let o = self.o;
        let (count, since) = self.faults.get_or_insert((0, Instant::now()));
        *count += 1;
        if let Some(wait) = o.env_wait
            && since.elapsed() > wait
        {
            return Err(RemoteError::MachineFaults {
                actor_id: o.actor_id,
                count: *count,
                seconds: since.elapsed().as_secs_f64(),
                last: Box::new(cause),
            });
        }
        if count.is_power_of_two() {
            warn!(
                "actor {}: {cause} ({count} in a row, for {:.1} s); waiting for the machine, \
                 then resetting",
                o.actor_id,
                since.elapsed().as_secs_f64()
            );
        }
        self.progress.set_env(EnvState::Waiting);
        let pause = crate::remote::fault_pause(*count);
        match self.mailbox.wait_for(Some(pause), |_| false) {
            // Only a stop or the final policy wakes it: training is over.
            Wake::Stop(_) | Wake::Policy(_) => Ok(Flow::Stop),
            Wake::TimedOut => Ok(Flow::Again),
        }
    }

    /// The step's transition delivered, then the policy to act with next: in lockstep the
    /// one accounting for it, else the newest there is.
    fn deliver(&mut self) -> Result<Flow, RemoteError> {
        if self.send_pending()? == Flow::Stop {
            return Ok(Flow::Stop);
        }
        let progress = self.progress;
        progress.sent.store(self.adder.sent, Ordering::Relaxed);
        let sent = self.adder.sent;
        let update = if self.o.lockstep {
            progress.begin(&progress.lockstep_wait);
            let wake = self
                .mailbox
                .wait_for(None, |u| u.header.transitions >= sent);
            progress.end(&progress.lockstep_wait);
            match wake {
                Wake::Policy(u) => Some(u),
                Wake::Stop(_) => return Ok(Flow::Stop),
                Wake::TimedOut => None,
            }
        } else {
            self.mailbox.take()
        };
        match update {
            Some(update) if !self.follow(&update)? => Ok(Flow::Stop),
            _ => Ok(Flow::Again),
        }
    }

    /// No learner took the transition (none yet, restarting, or finished), or a signal
    /// interrupted its send (SIGSTOP/SIGCONT, say): retry it until one does, until the end
    /// of training or until SIGINT/SIGTERM.
    fn send_pending(&mut self) -> Result<Flow, RemoteError> {
        let progress = self.progress;
        if self.adder.has_pending() {
            progress.begin(&progress.pending);
        }
        while self.adder.has_pending() {
            let before = progress
                .interrupted
                .swap(self.adder.interrupted, Ordering::Relaxed);
            if before == 0 && self.adder.interrupted > 0 {
                info!(
                    "actor {}: a signal interrupted sending transition {}; retrying it (the \
                     status line counts further ones)",
                    self.o.actor_id,
                    self.adder.sent + 1
                );
            }
            if self.termination.requested() {
                return Ok(Flow::Stop);
            }
            match self.mailbox.wait_for(Some(RETRY_PENDING), |_| false) {
                // Only a final policy is accepted here.
                Wake::Stop(_) | Wake::Policy(_) => return Ok(Flow::Stop),
                Wake::TimedOut => {}
            }
            self.adder.retry_pending()?;
        }
        progress.end(&progress.pending);
        Ok(Flow::Next)
    }
}

/// Refuses an env-server whose observations (with the `preferences` weights of a Pareto
/// policy) or actions do not fit the learner's policy.
fn check_policy_fits(
    env: &RemoteEnv,
    layout: &Layout,
    preferences: u32,
) -> Result<(), RemoteError> {
    use lcrl_physics::Env;
    let alpha_dim = if preferences > 1 {
        preferences as usize
    } else {
        0
    };
    let spec = env.spec();
    if spec.obs_dim + alpha_dim != layout.input_dim() || spec.action_dim != layout.output_dim() {
        return Err(RemoteError::Mismatch(format!(
            "env-server {} has obs_dim {} (+{alpha_dim} preference weights) and action_dim {}, \
             the learner's policy ({layout}) takes {} inputs and gives {} outputs",
            spec.problem,
            spec.obs_dim,
            spec.action_dim,
            layout.input_dim(),
            layout.output_dim()
        )));
    }
    Ok(())
}

/// This actor's place in the run's step budget: the latest header's limit, and the actor's
/// step count when that header came (for a limit counted from then).
struct Allowance {
    limit: StepLimit,
    since: u64,
}

impl Allowance {
    fn new(header: &PolicyHeader, actor_id: u64, incarnation: u64, steps: u64) -> Self {
        Self {
            limit: header.step_limit(actor_id, incarnation),
            since: steps,
        }
    }

    /// Whether the next step would go past it. `sent`: the sequence number of this
    /// incarnation's last transition (no transition is pending here).
    fn reached(&self, steps: u64, sent: u64) -> bool {
        match self.limit {
            StepLimit::Unlimited => false,
            StepLimit::Until(until) => sent >= until,
            StepLimit::Steps(n) => steps - self.since >= n,
        }
    }
}

/// The env-server was lost: publish nothing for the interrupted step, keep the policy
/// current, and look for the server's spec until it is back (then check that it is the
/// same machine), the wait limit passes, training ends or a stop is requested.
#[allow(clippy::too_many_arguments)]
fn wait_for_env_server(
    o: &ActorOptions,
    env: &mut RemoteEnv,
    cause: ClientError,
    (actor, layout, current): (&mut Actor, &Layout, &mut PolicyHeader),
    sent: u64,
    mailbox: &Mailbox,
    progress: &StepStatus,
    termination: Termination,
) -> Result<Resume, RemoteError> {
    let lost = |cause, outcome: String| RemoteError::EnvServerLost {
        problem: o.problem.clone(),
        run: o.run.to_string(),
        cause: Box::new(cause),
        outcome,
    };
    if o.env_wait == Some(Duration::ZERO) {
        return Err(lost(
            cause,
            "not waiting for a restart (--env-wait-s 0)".into(),
        ));
    }
    warn!(
        "env-server for {} in run {} gone; waiting for it to restart (actor {}, {sent} \
         transitions sent; {cause})",
        o.problem, o.run, o.actor_id
    );
    progress.set_env(EnvState::Waiting);
    let rejoined = env.rejoin(
        o.env_wait,
        RECONNECT_SLICE,
        || {
            if termination.requested() || mailbox.stopped().is_some() {
                return Ok(false);
            }
            if let Some(update) = mailbox.take()
                && !swap_in(actor, layout, current, &update, progress)?
            {
                info!(
                    "actor {}: training ended while the env-server was gone",
                    o.actor_id
                );
                return Ok(false);
            }
            Ok(true)
        },
        // Woken for a stop or the final policy.
        |rest| matches!(mailbox.wait_for(Some(rest), |_| false), Wake::TimedOut),
    )?;
    match rejoined {
        Rejoin::Back {
            server_instance,
            after,
        } => {
            info!(
                "env-server for {} in run {} back after {:.1} s (server instance \
                 {server_instance:#018x}); actor {} starts a fresh episode",
                o.problem,
                o.run,
                after.as_secs_f64(),
                o.actor_id
            );
            progress.restarts.fetch_add(1, Ordering::Relaxed);
            progress.set_env(EnvState::Connected);
            Ok(Resume::Resumed)
        }
        Rejoin::GaveUp => Err(lost(
            cause,
            format!(
                "no env-server came back within {:?} (--env-wait-s)",
                o.env_wait.unwrap_or_default()
            ),
        )),
        Rejoin::Stopped => Ok(Resume::Ended),
    }
}
