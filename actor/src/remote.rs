//! The actor's side of the distributed runtime: an env-server behind the [`Env`] trait (so
//! [`crate::Actor::step`] runs unchanged), an [`Adder`] that publishes transitions to the
//! learner, and the policy received from the learner.

use std::cell::RefCell;
use std::time::{Duration, Instant};

use lcrl_nn::{Layout, Mlp};
use lcrl_physics::{BandConstraint, Env, EnvError, EnvSpec, Step};
use lcrl_proto::iceoryx2::port::publisher::Publisher;
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections;
use lcrl_proto::iceoryx2::prelude::ipc;
use lcrl_proto::ramp::{RampPlan, largest_change};
use lcrl_proto::register::RegisterError;
use lcrl_proto::runtime::{
    PolicyHeader, RuntimeError, TransitionMsg, TransitionSample, loan_transition, per_actor_seed,
};
use lcrl_proto::{ClientError, EnvClient, RunId, SpecInfo};

use crate::{Adder, TransitionView};

thread_local! {
    // iceoryx2 ports are not `Send`, but `Env` must be: the client lives in the thread that
    // connected it, and a `RemoteEnv` moved to another thread finds none there.
    static CLIENT: RefCell<Option<EnvClient>> = const { RefCell::new(None) };
}

#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Registration(#[from] RegisterError),
    #[error("{0}")]
    Mismatch(String),
    #[error("no policy from the learner of run {run} within {waited:?}")]
    NoLearner { run: String, waited: Duration },
    #[error("env-server for {problem} in run {run} gone ({cause}); {outcome}")]
    EnvServerLost {
        problem: String,
        run: String,
        #[source]
        cause: Box<ClientError>,
        /// What the actor did about it: did not wait, or waited how long.
        outcome: String,
    },
    #[error(
        "actor {actor_id}: the env-server refused {count} requests in a row \
         (--max-consecutive-refusals); the last: {last}"
    )]
    Refusals {
        actor_id: u64,
        count: u32,
        #[source]
        last: Box<ClientError>,
    },
    #[error(
        "actor {actor_id}: the machine answered MachineFault {count} times in a row for \
         {seconds:.1} s, longer than --env-wait-s; the last: {last}"
    )]
    MachineFaults {
        actor_id: u64,
        count: u32,
        seconds: f64,
        #[source]
        last: Box<ClientError>,
    },
    #[error("interrupted")]
    Interrupted,
    #[error("the env-server connection is not on this thread")]
    WrongThread,
    #[error("the actor's {what} failed: {reason}")]
    Process { what: &'static str, reason: String },
}

impl RemoteError {
    /// A mismatch between the processes of a run (policy layout, env spec, protocol) or bad
    /// input: retrying cannot help (the actor's exit status 2).
    pub fn is_mismatch(&self) -> bool {
        match self {
            Self::Mismatch(_) => true,
            Self::Client(e) => matches!(
                e,
                ClientError::Protocol { .. }
                    | ClientError::VersionMismatch { .. }
                    | ClientError::Proto(_)
            ),
            Self::Runtime(e) => matches!(
                e,
                RuntimeError::Proto(_)
                    | RuntimeError::TooLarge { .. }
                    | RuntimeError::Malformed { .. }
            ),
            // Another live actor holds the id, or the learner speaks another version.
            Self::Registration(e) => matches!(
                e,
                RegisterError::Refused { .. } | RegisterError::Protocol { .. }
            ),
            _ => false,
        }
    }
}

/// How long an actor waits after the `faults`-th `MachineFault` in a row (1-based) before
/// it resets again: 0.1 s, doubling with each, at most 2 s (a trip recovering takes time).
pub fn fault_pause(faults: u32) -> Duration {
    Duration::from_millis(100)
        .saturating_mul(1 << faults.saturating_sub(1).min(5))
        .min(Duration::from_secs(2))
}

/// Whether `error` means the env-server went away (killed, restarting, not answering in
/// time, its shared memory gone) rather than that it disagrees with this actor.
pub fn server_lost(error: &ClientError) -> bool {
    matches!(
        error,
        ClientError::Timeout { .. }
            | ClientError::Disconnected { .. }
            | ClientError::NoServer { .. }
            | ClientError::Ipc { .. }
    )
}

/// The env-server client's error behind `error`, when `error` is a [`RemoteEnv`]'s failed
/// round trip ([`EnvError::Remote`] holding a [`ClientError`]): what the caller matches on
/// (a lost server, a refusal and its status, a reply that broke the protocol).
pub fn client_error(error: &EnvError) -> Option<&ClientError> {
    match error {
        EnvError::Remote(source) => source.downcast_ref(),
        _ => None,
    }
}

/// [`client_error`], owned: `Ok` with the client's error, or `error` itself when it is not
/// one (a local check, or a remote failure of another kind: [`RemoteError::WrongThread`]).
pub fn into_client_error(error: EnvError) -> Result<ClientError, EnvError> {
    match error {
        EnvError::Remote(source) => source
            .downcast::<ClientError>()
            .map(|e| *e)
            .map_err(EnvError::Remote),
        other => Err(other),
    }
}

/// How a [`RemoteEnv::rejoin`] ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejoin {
    /// A server with the same spec is back (its instance number), `after` this long.
    Back {
        server_instance: u64,
        after: Duration,
    },
    /// The wait's limit passed.
    GaveUp,
    /// The caller's `keep_waiting` or `pause` said stop.
    Stopped,
}

/// One env-server machine, as an [`Env`]. The first reset without a seed reseeds the
/// server's machine with `first_seed`, so its draws are those of a local environment built
/// with that seed (the serial mode's). After the server was lost, [`RemoteEnv::reconnect`]
/// joins its successor, and the next reset reseeds with a seed of the restart's own.
///
/// A failed round trip is [`EnvError::Remote`] with the connection's [`ClientError`] in it
/// ([`client_error`] gets it back). After a failed reset no episode runs: a step before the
/// next successful reset is [`EnvError::NotReset`], and nothing is sent.
///
/// On a protected machine (the server advertises a change or rate limit, or an energy
/// interlock) whose state is its setting (CEBAF), the env moves it as an operator would:
/// - a reset starts the episode where the machine stands (a read, then `reset_to` that
///   setting; the seed is not used), and `reset_to` ramps there first;
/// - a step ramps from the setting now to the action ([`lcrl_proto::ramp`]): every intermediate
///   setting is a step the server applies and measures, and the last one is the step
///   returned. The intermediate steps are kept for the caller ([`RemoteEnv::ramp_steps`]).
///
/// A ramp stops at the first refusal or fault, which is returned: the machine is then at
/// the last setting the server applied, or back at its last safe one.
pub struct RemoteEnv {
    spec: EnvSpec,
    /// The spec as the server published it, to compare a restarted server's with.
    info: SpecInfo,
    run: RunId,
    problem: String,
    actor_id: u64,
    /// How long one round trip may take.
    round_trip: Duration,
    base_seed: u64,
    /// Reconnections so far.
    reconnects: u64,
    first_seed: Option<u64>,
    /// The last reset (or reset_to) failed: there is no episode to step.
    reset_failed: bool,
    /// `Some` on a protected machine with settings: how this env moves it.
    ramp: Option<RampPlan>,
    /// The setting the server last applied (on a protected machine), and when we heard.
    setting: Option<(Vec<f64>, Instant)>,
    /// The intermediate steps of the last step's ramp: the setting sent and the step.
    ramp_steps: Vec<(Vec<f64>, Step)>,
    /// Settings the server applied by steps, ramps included.
    machine_steps: u64,
    /// Moves the energy interlock undid.
    interlock_trips: u64,
    /// A ramp the interlock stops after some way is the step's outcome (training), rather
    /// than its refusal ([`RemoteEnv::keep_stopped_ramps`]).
    keep_stopped: bool,
    /// The last step's ramp stopped at the interlock: the setting it reached instead.
    stopped_at: Option<Vec<f64>>,
}

/// How a client moves the machine `info` describes: `Some` when it is protected and its
/// state is its setting (the observation is then the setting, in action units).
fn ramp_plan(info: &SpecInfo) -> Option<RampPlan> {
    let p = &info.protection;
    let protected = p.max_step_change.is_some()
        || p.max_change_per_s.is_some()
        || p.energy_interlock_margin.is_some();
    let has_settings = info.state_dim == info.action_dim && info.obs_dim == info.action_dim;
    (protected && has_settings).then(|| RampPlan::of(p))
}

fn spec_from_info(info: &SpecInfo) -> EnvSpec {
    EnvSpec {
        problem: info.problem.clone(),
        obs_dim: info.obs_dim,
        action_dim: info.action_dim,
        observable_names: info.observable_names.clone(),
        objective_names: info.objective_names.clone(),
        action_low: info.action_low.clone(),
        action_high: info.action_high.clone(),
        episode_len: info.episode_len,
        constraint: BandConstraint {
            observable: info.constraint.observable,
            lower: info.constraint.lower,
            upper: info.constraint.upper,
            weight: info.constraint.weight,
        },
        table_hash: info.table_hash,
    }
}

impl RemoteEnv {
    /// Connect on this thread (one remote env per thread), waiting up to `timeout` for the
    /// server; `timeout` also bounds each round trip.
    pub fn connect(
        run: &RunId,
        problem: &str,
        actor_id: u64,
        timeout: Duration,
        first_seed: u64,
    ) -> Result<Self, RemoteError> {
        let client = EnvClient::connect(run, problem, actor_id, timeout)?;
        let info = client.spec().clone();
        CLIENT.with(|c| *c.borrow_mut() = Some(client));
        Ok(Self {
            spec: spec_from_info(&info),
            run: run.clone(),
            problem: problem.to_string(),
            actor_id,
            round_trip: timeout,
            base_seed: first_seed,
            reconnects: 0,
            first_seed: Some(first_seed),
            reset_failed: false,
            ramp: ramp_plan(&info),
            setting: None,
            ramp_steps: Vec::new(),
            machine_steps: 0,
            interlock_trips: 0,
            keep_stopped: false,
            stopped_at: None,
            info,
        })
    }

    /// Read the machine without moving it: the observation now (CEBAF: the setting) and the
    /// observables measured there.
    pub fn read(&mut self) -> Result<lcrl_proto::Reply, EnvError> {
        Self::with_client(|c| c.read())
    }

    /// A step whose ramp the energy interlock stopped after it made some way succeeds with
    /// the last setting reached, measured in band, as its outcome ([`Env::applied_action`]
    /// says which): a training actor's transition is then the move the machine made. Off
    /// by default: a deployment reports the refusal.
    pub fn keep_stopped_ramps(&mut self) {
        self.keep_stopped = true;
    }

    /// Send every move as asked, never ramped: for a client that plans its own moves (the
    /// server still refuses any that breaks its limits).
    pub fn plan_own_moves(&mut self) {
        self.ramp = None;
    }

    /// Moves of this env that the energy interlock undid (kept or not).
    pub fn interlock_trips(&self) -> u64 {
        self.interlock_trips
    }

    /// Settings the server applied by steps so far, every ramp's steps included.
    pub fn machine_steps(&self) -> u64 {
        self.machine_steps
    }

    /// One step to `to`, after the pause the rate limit asks for since the last setting.
    fn apply(&mut self, plan: RampPlan, to: &[f64], out: &mut Step) -> Result<(), EnvError> {
        if let Some((at, when)) = &self.setting {
            let wait = plan
                .pause_before(largest_change(at, to))
                .saturating_sub(when.elapsed());
            std::thread::sleep(wait);
        }
        Self::with_client(|c| c.step_reply(to).map(|reply| fill_step(out, reply)))?;
        self.machine_steps += 1;
        self.setting = Some((out.next_obs.clone(), Instant::now()));
        Ok(())
    }

    /// Ramp the machine from its setting to `to`; the last step's outcome in `out`.
    fn ramp_to(&mut self, plan: RampPlan, to: &[f64], out: &mut Step) -> Result<(), EnvError> {
        self.ramp_steps.clear();
        self.stopped_at = None;
        let from = match &self.setting {
            Some((at, _)) => at.clone(),
            None => return Err(EnvError::NotReset),
        };
        let mut waypoints = plan.waypoints(&from, to).map_err(EnvError::remote)?;
        let last = waypoints.pop().unwrap_or_else(|| to.to_vec());
        for point in waypoints {
            let mut step = Step::empty();
            self.apply(plan, &point, &mut step)?;
            self.ramp_steps.push((point, step));
        }
        self.apply(plan, &last, out)
    }

    /// Start an episode where the machine stands (protected machines): read its setting,
    /// then a `reset_to` there, which moves nothing.
    /// A machine that was never set (a fresh simulated one without an operating setting)
    /// has nothing to read: its first start is a reset, which the server checks as ever.
    fn reset_in_place(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        let obs = match Self::with_client(|c| c.read()) {
            Ok(here) => Self::with_client(|c| c.reset_to(&here.obs))?.obs,
            Err(e) if never_set(&e) => Self::with_client(|c| c.reset(seed))?.obs,
            Err(e) => return Err(e),
        };
        self.setting = Some((obs.clone(), Instant::now()));
        Ok(obs)
    }

    /// The spec the server published (with its instance number).
    pub fn info(&self) -> &SpecInfo {
        &self.info
    }

    /// One attempt, of up to `timeout`, to join the env-server again after it was lost:
    /// `Ok(None)` while none has published its spec. A server whose spec differs from the
    /// one this actor started with (anything but its instance number and protection
    /// settings) is refused as a mismatch naming both. On success the next reset starts a
    /// fresh episode with a seed of this reconnection's own (derived from the first seed),
    /// so restarts are reproducible and do not replay the first start states.
    pub fn reconnect(&mut self, timeout: Duration) -> Result<Option<&SpecInfo>, RemoteError> {
        Self::disconnect();
        let mut client = match EnvClient::connect(&self.run, &self.problem, self.actor_id, timeout)
        {
            Ok(client) => client,
            Err(e) if server_lost(&e) => return Ok(None),
            Err(e) => return Err(e.into()),
        };
        client.set_timeout(self.round_trip);
        let new = client.spec().clone();
        let before = format!(
            "env-server {} of run {} before it was lost (instance {:#018x})",
            self.problem, self.run, self.info.server_instance
        );
        let after = format!(
            "the env-server now serving it (instance {:#018x})",
            new.server_instance
        );
        self.info
            .check_matches(&before, &new, &after)
            .map_err(|e| RemoteError::Mismatch(e.to_string()))?;
        CLIENT.with(|c| *c.borrow_mut() = Some(client));
        self.reconnects += 1;
        self.first_seed = Some(per_actor_seed(self.base_seed, self.reconnects));
        self.ramp = ramp_plan(&new);
        // Where the machine is now is for the successor to say, at the next reset.
        self.setting = None;
        self.info = new;
        Ok(Some(&self.info))
    }

    /// Wait for a lost env-server to come back, in attempts of at most `slice`
    /// ([`Self::reconnect`]) for at most `limit` (`None`: without limit). Before each attempt
    /// `keep_waiting()` says whether to go on; an attempt that gave up early is followed by
    /// `pause(rest)` for the rest of its slice, so the wait never spins (false: stop
    /// waiting). The caller decides what a stop and a timeout mean.
    pub fn rejoin(
        &mut self,
        limit: Option<Duration>,
        slice: Duration,
        mut keep_waiting: impl FnMut() -> Result<bool, RemoteError>,
        mut pause: impl FnMut(Duration) -> bool,
    ) -> Result<Rejoin, RemoteError> {
        let since = Instant::now();
        loop {
            if !keep_waiting()? {
                return Ok(Rejoin::Stopped);
            }
            let waited = since.elapsed();
            let mut this_slice = slice;
            if let Some(limit) = limit {
                if waited >= limit {
                    return Ok(Rejoin::GaveUp);
                }
                this_slice = this_slice.min(limit - waited);
            }
            let attempt = Instant::now();
            if let Some(spec) = self.reconnect(this_slice)? {
                return Ok(Rejoin::Back {
                    server_instance: spec.server_instance,
                    after: since.elapsed(),
                });
            }
            let rest = this_slice.saturating_sub(attempt.elapsed());
            if !rest.is_zero() && !pause(rest) {
                return Ok(Rejoin::Stopped);
            }
        }
    }

    /// Run `f` on this thread's connection: its failure as [`EnvError::Remote`], with the
    /// [`ClientError`] in it; no connection here is [`RemoteError::WrongThread`], also remote.
    fn with_client<T>(
        f: impl FnOnce(&mut EnvClient) -> Result<T, ClientError>,
    ) -> Result<T, EnvError> {
        match CLIENT.with(|c| c.borrow_mut().as_mut().map(f)) {
            Some(Ok(v)) => Ok(v),
            Some(Err(e)) => Err(EnvError::remote(e)),
            None => Err(EnvError::remote(RemoteError::WrongThread)),
        }
    }

    /// Drop this thread's connection (before the process releases its run).
    pub fn disconnect() {
        CLIENT.with(|c| *c.borrow_mut() = None);
    }
}

impl Env for RemoteEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        let mut obs = Vec::new();
        self.reset_into(seed, &mut obs)?;
        Ok(obs)
    }

    fn reset_into(&mut self, seed: Option<u64>, obs: &mut Vec<f64>) -> Result<(), EnvError> {
        let seed = seed.or(self.first_seed);
        self.first_seed = None;
        obs.clear();
        let result = if self.ramp.is_some() {
            self.reset_in_place(seed)
                .map(|here| obs.extend_from_slice(&here))
        } else {
            Self::with_client(|c| c.reset_reply(seed).map(|r| obs.extend_from_slice(&r.obs)))
        };
        self.reset_failed = result.is_err();
        result
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
        let result = match self.ramp {
            // Walk there within an episode that starts where the machine is, then start
            // the asked-for one there (a move of nothing).
            Some(plan) => self.reset_in_place(None).and_then(|_| {
                self.ramp_to(plan, state, &mut Step::empty())?;
                Self::with_client(|c| c.reset_to(state)).map(|r| r.obs)
            }),
            None => Self::with_client(|c| c.reset_to(state)).map(|r| r.obs),
        };
        self.reset_failed = result.is_err();
        result
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let mut step = Step::empty();
        self.step_into(action, &mut step)?;
        Ok(step)
    }

    /// The reply is decoded in the client's own buffers and copied into `out`'s: no
    /// allocation once both have grown to the server's lengths.
    fn step_into(&mut self, action: &[f64], out: &mut Step) -> Result<(), EnvError> {
        // After a failed reset there is no episode to step (the server may still run the
        // previous one): refused here, nothing sent.
        if self.reset_failed {
            return Err(EnvError::NotReset);
        }
        if let Some(plan) = self.ramp {
            let ramped = self.ramp_to(plan, action, out);
            if let Err(e) = &ramped
                && tripped(e)
            {
                self.interlock_trips += 1;
            }
            // The interlock stopped the ramp on the way out of the band after it made some
            // way: the last setting reached, measured in band, is the step's outcome
            // (`applied_action`), so the move still teaches something. The server put the
            // machine back at its last safe setting; the episode is over either way.
            if let Err(e) = &ramped
                && self.keep_stopped
                && tripped(e)
            {
                let (reached, step) = match self.ramp_steps.pop() {
                    Some(last) => last,
                    // Not one step of the way: the move is to where the machine was put
                    // back, measured there, so that a policy aiming out of the band still
                    // gets a transition, and learns, instead of tripping for ever.
                    None => {
                        let here = self.reset_in_place(None)?;
                        let mut step = Step::empty();
                        self.apply(plan, &here, &mut step)?;
                        (here, step)
                    }
                };
                *out = step;
                out.terminated = true;
                self.stopped_at = Some(reached);
                return Ok(());
            }
            return ramped;
        }
        Self::with_client(|c| c.step_reply(action).map(|reply| fill_step(out, reply)))?;
        self.machine_steps += 1;
        Ok(())
    }

    fn applied_action(&self) -> Option<&[f64]> {
        self.stopped_at.as_deref()
    }

    /// The intermediate steps of the last step's ramp (empty without protection or for a
    /// move within the limit), each with the setting it applied.
    fn ramp_steps(&self) -> &[(Vec<f64>, Step)] {
        &self.ramp_steps
    }
}

/// Whether a step was undone by the energy interlock.
fn tripped(e: &EnvError) -> bool {
    matches!(
        client_error(e),
        Some(ClientError::Refused {
            status: lcrl_proto::Status::InterlockTripped,
            ..
        })
    )
}

/// Whether a read was refused because the machine has no setting yet (never reset).
fn never_set(e: &EnvError) -> bool {
    matches!(
        client_error(e),
        Some(ClientError::Refused {
            status: lcrl_proto::Status::NotReset,
            ..
        })
    )
}

/// Copy a step's reply into `out`'s buffers (no allocation once they have grown).
fn fill_step(out: &mut Step, reply: &lcrl_proto::Reply) {
    let refill = |dst: &mut Vec<f64>, src: &[f64]| {
        dst.clear();
        dst.extend_from_slice(src);
    };
    refill(&mut out.next_obs, &reply.obs);
    refill(&mut out.reward, &reply.reward);
    refill(&mut out.observables, &reply.observables);
    out.constraint = reply.constraint;
    out.terminated = reply.terminated;
    out.truncated = reply.truncated;
}

/// Publishes each transition with the actor's id, this process's incarnation, its
/// registration token and the next sequence number, written in place into a sample loaned
/// from the publisher's shared memory. A transition that reached no learner (none
/// connected: not yet, restarting, or finished), or whose send a signal interrupted
/// ([`lcrl_proto::runtime::Interruptions`]: up to a thousand times in a row), is kept as
/// pending; the caller retries it with [`PublishAdder::retry_pending`] before stepping again,
/// so nothing is lost and nothing is sent twice.
pub struct PublishAdder {
    publisher: Publisher<ipc::Service, TransitionMsg, ()>,
    notifier: lcrl_proto::iceoryx2::port::notifier::Notifier<ipc::Service>,
    actor_id: u64,
    incarnation: u64,
    token: u64,
    /// Sequence number of the last transition delivered (the first is 1).
    pub sent: u64,
    /// The transition waiting for a learner, when `has_pending`. iceoryx2's `send` consumes
    /// the loaned sample whatever it returns (an undelivered one goes back to the
    /// publisher's pool), so a pending transition cannot stay loaned: its data waits here,
    /// allocated once, and each retry loans a fresh sample and copies it in.
    pending: Box<TransitionMsg>,
    has_pending: bool,
    /// Sends cut short by a signal so far (each retried).
    pub interrupted: u64,
    /// The same, in a row: too many without a delivery is a fault, not a signal.
    interruptions: lcrl_proto::runtime::Interruptions,
}

impl PublishAdder {
    pub fn new(
        publisher: Publisher<ipc::Service, TransitionMsg, ()>,
        notifier: lcrl_proto::iceoryx2::port::notifier::Notifier<ipc::Service>,
        actor_id: u64,
        incarnation: u64,
        token: u64,
    ) -> Self {
        Self {
            publisher,
            notifier,
            actor_id,
            incarnation,
            token,
            sent: 0,
            pending: Box::new(TransitionMsg::zeroed()),
            has_pending: false,
            interrupted: 0,
            interruptions: Default::default(),
        }
    }

    /// True while a transition waits for a learner.
    pub fn has_pending(&self) -> bool {
        self.has_pending
    }

    /// Send the pending transition again; true once it was delivered (or none waited).
    pub fn retry_pending(&mut self) -> Result<bool, RemoteError> {
        if !self.has_pending {
            return Ok(true);
        }
        let _ = self.publisher.update_connections();
        let pending = &*self.pending;
        let sample = loan_transition(&self.publisher, |msg| {
            *msg = *pending;
            Ok(())
        })?;
        // `deliver` marks it pending again if this send fails too; the data stays in
        // `pending` either way, so there is nothing to keep.
        self.has_pending = false;
        let sequence = self.pending.sequence;
        self.deliver(sample, sequence, |_| {})
    }

    /// Send a filled sample. Undelivered, it is gone (see `pending`): `keep` then writes
    /// the transition into `pending` for the retries.
    fn deliver(
        &mut self,
        sample: TransitionSample,
        sequence: u64,
        keep: impl FnOnce(&mut TransitionMsg),
    ) -> Result<bool, RemoteError> {
        // Blocks (retrying) while the learner's buffer is full.
        let receivers = match sample.send() {
            Ok(n) => n,
            Err(e) if self.interruptions.retry_after(&e) => {
                // A signal cut the wait for room short: the transition did not go out.
                self.interrupted += 1;
                tracing::debug!(
                    actor = self.actor_id,
                    sequence,
                    "transition send interrupted ({e:?}); retrying"
                );
                keep(&mut self.pending);
                self.has_pending = true;
                return Ok(false);
            }
            Err(e) => {
                let reason = if lcrl_proto::runtime::send_retryable(&e) {
                    format!(
                        "{e:?}, {} times in a row",
                        lcrl_proto::runtime::MAX_INTERRUPTED_SENDS_IN_A_ROW + 1
                    )
                } else {
                    format!("{e:?}")
                };
                return Err(RuntimeError::Ipc {
                    during: "sending a transition".into(),
                    reason,
                }
                .into());
            }
        };
        if receivers == 0 {
            keep(&mut self.pending);
            self.has_pending = true;
            return Ok(false);
        }
        self.sent = sequence;
        self.interruptions.delivered();
        // A missed wake-up only delays the learner to its next wait slice.
        let _ = self.notifier.notify();
        Ok(true)
    }
}

/// Write `t` into `msg` as the transition number `sequence` of the sender `ids` (actor id,
/// incarnation, token).
fn write_transition(
    msg: &mut TransitionMsg,
    (actor_id, incarnation, token): (u64, u64, u64),
    sequence: u64,
    t: &TransitionView<'_>,
) -> Result<(), RuntimeError> {
    msg.incarnation = incarnation;
    msg.token = token;
    msg.fill(actor_id, sequence, t)
}

impl Adder for PublishAdder {
    type Error = RemoteError;
    fn add(&mut self, t: &TransitionView<'_>) -> Result<(), RemoteError> {
        let ids = (self.actor_id, self.incarnation, self.token);
        let sequence = self.sent + 1;
        let sample = loan_transition(&self.publisher, |msg| {
            write_transition(msg, ids, sequence, t)
        })?;
        self.deliver(sample, sequence, |msg| {
            // The same `t` filled the sample without error just above.
            let _ = write_transition(msg, ids, sequence, t);
        })?;
        Ok(())
    }
}

/// A policy publication, copied out of shared memory.
#[derive(Debug, Clone)]
pub struct PolicyUpdate {
    pub header: PolicyHeader,
    pub params: Vec<f32>,
}

impl PolicyUpdate {
    pub fn is_final(&self) -> bool {
        self.header.final_flag != 0
    }

    /// The network layout the header describes.
    pub fn layout(&self) -> Result<Layout, RemoteError> {
        self.header
            .layout()
            .map_err(|e| RemoteError::Mismatch(e.to_string()))
    }

    /// Build the policy, refusing weights whose layout hash is not the layout's.
    pub fn policy(&self) -> Result<Mlp, RemoteError> {
        let layout = self.layout()?;
        check_hash(&layout, &self.header)?;
        Mlp::from_params(layout, &self.params)
            .map_err(|e| RemoteError::Mismatch(format!("policy weights: {e}")))
    }
}

/// Refuse a header whose layout hash is not `layout`'s, naming both.
pub fn check_hash(layout: &Layout, header: &PolicyHeader) -> Result<(), RemoteError> {
    if layout.hash() != header.layout_hash {
        return Err(RemoteError::Mismatch(format!(
            "policy layout mismatch: this actor's network ({layout}) has layout hash {:#018x}, \
             the learner's weights carry {:#018x}",
            layout.hash(),
            header.layout_hash
        )));
    }
    Ok(())
}

/// The newest policy waiting on `subscriber` (older ones are skipped), if any.
pub fn latest_policy(
    subscriber: &lcrl_proto::iceoryx2::port::subscriber::Subscriber<
        ipc::Service,
        [f32],
        PolicyHeader,
    >,
) -> Result<Option<PolicyUpdate>, RemoteError> {
    let mut latest = None;
    loop {
        match subscriber.receive() {
            Ok(Some(sample)) => {
                latest = Some(PolicyUpdate {
                    header: *sample.user_header(),
                    params: sample.payload().to_vec(),
                });
            }
            Ok(None) => return Ok(latest),
            Err(e) => {
                return Err(RemoteError::Runtime(RuntimeError::Ipc {
                    during: "receiving the policy".into(),
                    reason: format!("{e:?}"),
                }));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pause_after_machine_faults_doubles_up_to_two_seconds() {
        let ms = |n| fault_pause(n).as_millis();
        assert_eq!((ms(1), ms(2), ms(3), ms(5)), (100, 200, 400, 1600));
        assert_eq!((ms(6), ms(7), ms(u32::MAX)), (2000, 2000, 2000));
        assert_eq!(ms(0), 100);
    }
}
