//! The distributed runtime's messages: transitions from actors to the learner, and the
//! policy broadcast from the learner to actors.
//!
//! | service | pattern | payload |
//! |---|---|---|
//! | `lcrl/R/transitions` | publish-subscribe, no overflow, retry until delivered | [`TransitionMsg`] |
//! | `lcrl/R/transitions-ready` | event | actors → learner, after each send |
//! | `lcrl/R/policy` | publish-subscribe, history 1, overflow | `[f32]` with [`PolicyHeader`] |
//! | `lcrl/R/policy-ready` | event | learner → actors, after each publication |
//! | `lcrl/R/register` | request-response | [`crate::register::RegisterRequest`] → [`crate::register::RegisterResponse`] |
//!
//! These messages carry [`RUNTIME_VERSION`], the version of this runtime protocol between
//! lcrl's own processes, apart from the env-server protocol's [`crate::PROTOCOL_VERSION`] (which a
//! lab's server implements): a change here does not touch a lab's server.
//!
//! Transitions are never dropped: the service has overflow disabled and every actor's
//! publisher retries until delivered, so a slow learner slows its actors. Policies are
//! latest-value: an actor only ever wants the newest, so overflow may drop older ones, and
//! history 1 hands the current policy to an actor that joins late.
//!
//! The policy header also carries what an actor needs to be the serial mode's actor: the
//! network layout (sizes and activations), the exploration schedule, the number of
//! preference weights to draw, and the base seeds of the actor's and its env's random
//! streams. An actor with id `k` uses [`per_actor_seed`]`(base, k)`, which is `base` itself
//! for actor 0, so a one-actor run draws exactly the serial run's numbers.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use lcrl_nn::{Activation, Layout};

use crate::layout::{MAX_DIM, MAX_OBJECTIVES, MAX_OBSERVABLES};
use crate::run::{RunId, service_name};

type Ipc = ipc::Service;

/// Version of the runtime protocol (transitions, policies, registration). Bump it whenever
/// one of their layouts or meanings changes (2: transitions carry the registration token,
/// and actors register; 3: the policy header carries the steps the run still wants, so
/// actors stop at its step budget; 4: that budget is granted per actor, as a sequence number
/// to stop at; 5: the run's settings come once, with the registration, not in every policy
/// header; 6: the settings carry the exploration's decades, in what was padding). Version 1
/// was the env-server protocol's number, used for both.
pub const RUNTIME_VERSION: u32 = 6;

/// Most layers of a policy network the header can describe.
pub const MAX_LAYERS: usize = 8;
/// Most actors (publishers of transitions, subscribers of the policy) in one run.
pub const MAX_ACTORS: usize = 64;
/// Subscriber buffer of the learner's transition subscriber, per actor: how far an actor
/// may run ahead of the learner (the learner's intake can hold as many again). 128 and 256
/// moved about a million transitions per second alike (`cargo bench -p lcrl-proto --bench
/// transport`); the smaller one keeps actors closer to the current policy.
pub const TRANSITION_BUFFER: usize = 128;

/// Activation codes of [`PolicyHeader::activations`].
pub const ACTIVATION_IDENTITY: u32 = 0;
pub const ACTIVATION_RELU: u32 = 1;
pub const ACTIVATION_TANH: u32 = 2;

/// Errors of the runtime's services.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Proto(#[from] crate::ProtoError),
    #[error("iceoryx2 failed {during}: {reason}")]
    Ipc { during: String, reason: String },
    #[error("{what}: {got} values, at most {max} fit")]
    TooLarge {
        what: &'static str,
        got: usize,
        max: usize,
    },
    #[error("malformed {what}: {reason}")]
    Malformed { what: &'static str, reason: String },
}

fn ipc(during: impl Into<String>, e: impl std::fmt::Debug) -> RuntimeError {
    RuntimeError::Ipc {
        during: during.into(),
        reason: format!("{e:?}"),
    }
}

/// One transition `(s, a, r, s', d, o)` and the episode's preference weights α, with the
/// actor's id, the actor process's incarnation and its sequence number (1, 2, … per
/// incarnation) so the learner can see a gap or a duplicate, and tell an actor restarted
/// under the same id (a new incarnation, counting from 1 again) from a replay of old
/// sequence numbers. Values are `f32`, the replay buffer's type; only the first `*_len`
/// entries of each array are meaningful.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lcrl::Transition")]
pub struct TransitionMsg {
    pub actor_id: u64,
    /// Which start of the actor process sent it ([`incarnation`]): unique per start, and
    /// larger for a later start on the same clock.
    pub incarnation: u64,
    pub sequence: u64,
    /// The token the learner gave this actor id and incarnation when it registered
    /// ([`crate::register`]): a transition without the right one is refused.
    pub token: u64,
    pub protocol_version: u32,
    pub obs_len: u32,
    pub action_len: u32,
    pub reward_len: u32,
    pub observables_len: u32,
    pub alpha_len: u32,
    /// 1.0 when the next state is terminal, else 0.0.
    pub done: f32,
    pub _pad: u32,
    pub obs: [f32; MAX_DIM],
    pub action: [f32; MAX_DIM],
    pub next_obs: [f32; MAX_DIM],
    pub reward: [f32; MAX_OBJECTIVES],
    pub observables: [f32; MAX_OBSERVABLES],
    pub alpha: [f32; MAX_OBJECTIVES],
}

/// One transition, borrowed: the fields of a [`TransitionMsg`], and what an actor hands its
/// adder and the learner its replay buffer. Actions are in the policy's normalised units
/// `[−1, 1]`.
#[derive(Debug, Clone, Copy)]
pub struct TransitionView<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: &'a [f32],
    pub next_obs: &'a [f32],
    /// 1.0 when the next state is terminal (no bootstrapping from it), else 0.0.
    pub done: f32,
    pub observables: &'a [f32],
    /// Preference weights of the episode (empty for single-objective agents).
    pub alpha: &'a [f32],
}

fn put(
    what: &'static str,
    dst: &mut [f32],
    src: &[f32],
    len: &mut u32,
) -> Result<(), RuntimeError> {
    if src.len() > dst.len() {
        return Err(RuntimeError::TooLarge {
            what,
            got: src.len(),
            max: dst.len(),
        });
    }
    dst[..src.len()].copy_from_slice(src);
    *len = src.len() as u32;
    Ok(())
}

fn get<'a>(what: &'static str, src: &'a [f32], len: u32) -> Result<&'a [f32], RuntimeError> {
    src.get(..len as usize)
        .ok_or_else(|| RuntimeError::Malformed {
            what: "transition",
            reason: format!("{what} length {len} exceeds its capacity {}", src.len()),
        })
}

impl TransitionMsg {
    /// Fill `self` (e.g. a loaned sample) with `t`; refuses fields beyond the capacities.
    /// `incarnation` and `token` are left as they are: they are the sender's, set once (0 in
    /// [`Self::zeroed`]).
    pub fn fill(
        &mut self,
        actor_id: u64,
        sequence: u64,
        t: &TransitionView<'_>,
    ) -> Result<(), RuntimeError> {
        self.actor_id = actor_id;
        self.sequence = sequence;
        self.protocol_version = RUNTIME_VERSION;
        self.done = t.done;
        self._pad = 0;
        put("obs", &mut self.obs, t.obs, &mut self.obs_len)?;
        put("action", &mut self.action, t.action, &mut self.action_len)?;
        // next_obs has the obs length by construction; a different one is refused.
        if t.next_obs.len() != t.obs.len() {
            return Err(RuntimeError::Malformed {
                what: "transition",
                reason: format!(
                    "next_obs has {} values, obs {}",
                    t.next_obs.len(),
                    t.obs.len()
                ),
            });
        }
        self.next_obs[..t.next_obs.len()].copy_from_slice(t.next_obs);
        put("reward", &mut self.reward, t.reward, &mut self.reward_len)?;
        put(
            "observables",
            &mut self.observables,
            t.observables,
            &mut self.observables_len,
        )?;
        put("alpha", &mut self.alpha, t.alpha, &mut self.alpha_len)
    }

    /// The valid fields; refuses lengths beyond the capacities (a malformed peer).
    pub fn view(&self) -> Result<TransitionView<'_>, RuntimeError> {
        Ok(TransitionView {
            obs: get("obs", &self.obs, self.obs_len)?,
            action: get("action", &self.action, self.action_len)?,
            reward: get("reward", &self.reward, self.reward_len)?,
            next_obs: get("next_obs", &self.next_obs, self.obs_len)?,
            done: self.done,
            observables: get("observables", &self.observables, self.observables_len)?,
            alpha: get("alpha", &self.alpha, self.alpha_len)?,
        })
    }
}

/// Most decades an action's exploration σ may be drawn over: below 10⁻⁸ of σ the noise is
/// under an f32 action's resolution anyway.
pub const MAX_EXPLORATION_DECADES: f32 = 8.0;

/// Whether `decades` is an exploration spread a learner may configure and an actor accepts:
/// in `[0, MAX_EXPLORATION_DECADES]` (NaN is not).
pub fn exploration_decades_valid(decades: f32) -> bool {
    (0.0..=MAX_EXPLORATION_DECADES).contains(&decades)
}

/// What every actor of a run is told once, with its registration
/// ([`crate::register::RegisterResponse`]), rather than with every policy: the run's base
/// seeds and its exploration schedule, which do not change while it trains.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("lcrl::RunSettings")]
pub struct RunSettings {
    /// Base seeds of actors' exploration streams and of their environments' streams.
    pub actor_seed: u64,
    pub env_seed: u64,
    /// Exploration: uniform actions for `warmup` steps, then Gaussian σ decayed ×`decay`
    /// every `decay_every` steps, each action's σ drawn over `decades` decades below it
    /// (0: none).
    pub warmup: u64,
    pub decay_every: u64,
    pub sigma: f32,
    pub decay: f32,
    /// Preference weights α to draw per episode (0 or 1: none).
    pub preferences: u32,
    pub decades: f32,
}

impl RunSettings {
    /// Refuses settings no learner sends (they come from another process): σ, the decay or
    /// the decades not finite or negative (or over [`MAX_EXPLORATION_DECADES`]), more
    /// preference weights than a reward has objectives.
    pub fn check(&self) -> Result<(), RuntimeError> {
        let malformed = |reason: String| RuntimeError::Malformed {
            what: "run settings",
            reason,
        };
        if !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(malformed(format!("exploration sigma {}", self.sigma)));
        }
        if !(self.decay.is_finite() && self.decay >= 0.0) {
            return Err(malformed(format!("exploration decay {}", self.decay)));
        }
        if !exploration_decades_valid(self.decades) {
            return Err(malformed(format!("exploration decades {}", self.decades)));
        }
        if self.preferences as usize > MAX_OBJECTIVES {
            return Err(malformed(format!(
                "{} preference weights, at most {MAX_OBJECTIVES}",
                self.preferences
            )));
        }
        Ok(())
    }
}

/// One actor's share of the run's step budget: the incarnation `incarnation` of actor
/// `actor_id` may send transitions up to sequence number `until` (its first is 1).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("lcrl::StepGrant")]
pub struct StepGrant {
    pub actor_id: u64,
    pub incarnation: u64,
    pub until: u64,
}

/// How far an actor may step after reading a policy header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepLimit {
    /// No budget: step until the final policy.
    Unlimited,
    /// Until the actor's transitions reach this sequence number. Counted from the actor's
    /// own sequence numbers, so steps it took after the learner's count (transitions on
    /// their way) are inside the grant rather than on top of it.
    Until(u64),
    /// This many steps from now: for an actor the learner cannot place yet (not listed).
    Steps(u64),
}

/// The user header of a policy publication; the payload is the policy's `param_count`
/// parameters (`f32`, in the network's own order).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lcrl::PolicyHeader")]
pub struct PolicyHeader {
    /// Updates the learner had made when it published these weights.
    pub version: u64,
    /// The sequence numbers the learner had accounted for when it published these weights:
    /// each actor's last accepted sequence number (of its current incarnation; inserted,
    /// refused or lost ones alike), summed over actors. Without gaps, refusals, duplicates
    /// or restarts it is the number of transitions inserted. A lockstep actor whose n-th
    /// transition went out waits for weights with `transitions ≥ n`, which its own term of
    /// the sum guarantees once the learner took it. A resumed learner's first publication
    /// carries `u64::MAX`: what actors sent its killed predecessor after the checkpoint is
    /// lost, and an actor waiting for weights accounting for it must go on.
    pub transitions: u64,
    /// `Layout::hash` of the network (FNV-1a of its text form): an actor refuses weights
    /// of another layout.
    pub layout_hash: u64,
    pub param_count: u64,
    /// The step budget's grants, one per live actor the learner can place, in
    /// `grants[..grant_count]`: together with the transitions the learner holds they never
    /// exceed the run's steps, so the actors stop at its budget instead of stepping on into
    /// the learner's buffers (steps a real machine would pay for and no one uses).
    pub grants: [StepGrant; MAX_ACTORS],
    pub protocol_version: u32,
    /// 1 when training is over: actors exit.
    pub final_flag: u32,
    /// Layers of the network; `sizes[..=layers]` and `activations[..layers]` are valid.
    pub layers: u32,
    pub sizes: [u32; MAX_LAYERS + 1],
    pub activations: [u32; MAX_LAYERS],
    /// 1: the grants apply; 0: no step budget.
    pub budget: u32,
    pub grant_count: u32,
    /// Steps an actor not in the grants may take after this header (0 or 1): enough for
    /// the learner to hear from an actor it cannot place (one that registered with a
    /// learner it replaced), too few to overrun the budget.
    pub unlisted_steps: u32,
    pub _pad: u32,
}

impl Default for PolicyHeader {
    fn default() -> Self {
        Self {
            version: 0,
            transitions: 0,
            layout_hash: 0,
            param_count: 0,
            grants: [StepGrant::default(); MAX_ACTORS],
            protocol_version: 0,
            final_flag: 0,
            layers: 0,
            sizes: [0; MAX_LAYERS + 1],
            activations: [0; MAX_LAYERS],
            budget: 0,
            grant_count: 0,
            unlisted_steps: 0,
            _pad: 0,
        }
    }
}

impl PolicyHeader {
    /// Describe `layout` in the header: sizes, activation codes, layout hash and parameter
    /// count.
    pub fn set_layout(&mut self, layout: &Layout) -> Result<(), RuntimeError> {
        let layers = layout.activations().len();
        if layers > MAX_LAYERS {
            return Err(RuntimeError::TooLarge {
                what: "policy layers",
                got: layers,
                max: MAX_LAYERS,
            });
        }
        self.layers = layers as u32;
        for (slot, &s) in self.sizes.iter_mut().zip(layout.sizes()) {
            *slot = s as u32;
        }
        for (slot, &a) in self.activations.iter_mut().zip(layout.activations()) {
            *slot = match a {
                Activation::Identity => ACTIVATION_IDENTITY,
                Activation::Relu => ACTIVATION_RELU,
                Activation::Tanh => ACTIVATION_TANH,
            };
        }
        self.layout_hash = layout.hash();
        self.param_count = layout.param_count() as u64;
        Ok(())
    }

    /// The network layout the header describes (another process's: every field checked).
    pub fn layout(&self) -> Result<Layout, RuntimeError> {
        let malformed = |reason: String| RuntimeError::Malformed {
            what: "policy header",
            reason,
        };
        let layers = self.layers as usize;
        if layers == 0 || layers > MAX_LAYERS {
            return Err(malformed(format!(
                "{layers} layers (1 to {MAX_LAYERS} supported)"
            )));
        }
        let sizes = self.sizes[..=layers].iter().map(|&s| s as usize).collect();
        let activations = self.activations[..layers]
            .iter()
            .map(|&a| match a {
                ACTIVATION_IDENTITY => Ok(Activation::Identity),
                ACTIVATION_RELU => Ok(Activation::Relu),
                ACTIVATION_TANH => Ok(Activation::Tanh),
                other => Err(malformed(format!("unknown activation code {other}"))),
            })
            .collect::<Result<Vec<_>, _>>()?;
        Layout::new(sizes, activations).map_err(|e| malformed(format!("layout: {e}")))
    }

    /// The grants this header carries (a `grant_count` beyond the table is read as full).
    pub fn grants(&self) -> &[StepGrant] {
        &self.grants[..(self.grant_count as usize).min(MAX_ACTORS)]
    }

    /// How far incarnation `incarnation` of actor `actor_id` may step after this header.
    pub fn step_limit(&self, actor_id: u64, incarnation: u64) -> StepLimit {
        if self.budget == 0 {
            return StepLimit::Unlimited;
        }
        match self
            .grants()
            .iter()
            .find(|g| g.actor_id == actor_id && g.incarnation == incarnation)
        {
            Some(g) => StepLimit::Until(g.until),
            None => StepLimit::Steps(u64::from(self.unlisted_steps.min(1))),
        }
    }
}

/// Spread a base seed over actors: actor 0 keeps `base` (so a one-actor run reproduces the
/// serial run); others get a SplitMix64 mix of it with their id.
pub fn per_actor_seed(base: u64, actor_id: u64) -> u64 {
    if actor_id == 0 {
        return base;
    }
    crate::seed::stream(base, actor_id)
}

/// Service names of a run's runtime: `lcrl/<run>/…`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RuntimeServiceNames {
    pub transitions: String,
    pub transitions_ready: String,
    pub policy: String,
    pub policy_ready: String,
    /// The LC agents' model of the constrained observable, for the actors' safety filter
    /// (bytes the learner encodes and the actor decodes; see [`SafetyModelHeader`]).
    pub safety_model: String,
    /// Request-response: actors register with the learner ([`crate::register`]).
    pub register: String,
}

impl RuntimeServiceNames {
    pub fn new(run: &RunId) -> Self {
        let base = format!("lcrl/{}", run.as_str());
        Self {
            transitions: format!("{base}/transitions"),
            transitions_ready: format!("{base}/transitions-ready"),
            policy: format!("{base}/policy"),
            policy_ready: format!("{base}/policy-ready"),
            safety_model: format!("{base}/safety-model"),
            register: format!("{base}/register"),
        }
    }
}

/// A node of the run, leaving signals to the process (see [`crate::Termination`]).
pub fn run_node(run: &RunId) -> Result<Node<Ipc>, RuntimeError> {
    Ok(run.create_node(NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled))?)
}

/// The transition service, opened or created with the same settings by learner and actors.
pub fn transition_service(
    node: &Node<Ipc>,
    names: &RuntimeServiceNames,
) -> Result<PubSubFactory<Ipc, TransitionMsg, ()>, RuntimeError> {
    node.service_builder(&service_name(&names.transitions)?)
        .publish_subscribe::<TransitionMsg>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(TRANSITION_BUFFER)
        .history_size(0)
        .max_publishers(MAX_ACTORS)
        .max_subscribers(2)
        .max_nodes(MAX_ACTORS + 4)
        .open_or_create()
        .map_err(|e| ipc(format!("opening {}", names.transitions), e))
}

/// The policy service (slices of `f32` with a [`PolicyHeader`]).
pub fn policy_service(
    node: &Node<Ipc>,
    names: &RuntimeServiceNames,
) -> Result<PubSubFactory<Ipc, [f32], PolicyHeader>, RuntimeError> {
    newest_value_service(node, &names.policy)
}

/// A service of latest values (the policy, the safety model): one publisher, every actor a
/// subscriber, the newest sample kept for late joiners and overwriting unread ones.
fn newest_value_service<T, H>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<PubSubFactory<Ipc, [T], H>, RuntimeError>
where
    T: std::fmt::Debug + ZeroCopySend + 'static,
    H: std::fmt::Debug + ZeroCopySend + 'static,
{
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[T]>()
        .user_header::<H>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .max_publishers(1)
        .max_subscribers(MAX_ACTORS)
        .max_nodes(MAX_ACTORS + 4)
        .open_or_create()
        .map_err(|e| ipc(format!("opening {name}"), e))
}

/// The user header of a safety-model publication; the payload is the model's bytes, whose
/// encoding belongs to the agents (`lcrl_agents::safety::SafetyModel`), not to this crate.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("lcrl::SafetyModelHeader")]
pub struct SafetyModelHeader {
    /// The learner's updates when it published the model (its policy's version).
    pub version: u64,
    pub protocol_version: u32,
    pub _pad: u32,
}

/// Payload capacity a safety-model publisher starts with; a larger model grows it.
const SAFETY_MODEL_INITIAL_BYTES: usize = 4096;

/// The safety-model service (bytes with a [`SafetyModelHeader`]): the newest model only.
pub fn safety_model_service(
    node: &Node<Ipc>,
    names: &RuntimeServiceNames,
) -> Result<PubSubFactory<Ipc, [u8], SafetyModelHeader>, RuntimeError> {
    newest_value_service(node, &names.safety_model)
}

/// The learner's safety-model publisher; its payload grows with the model.
pub fn safety_model_publisher(
    service: &PubSubFactory<Ipc, [u8], SafetyModelHeader>,
) -> Result<Publisher<Ipc, [u8], SafetyModelHeader>, RuntimeError> {
    service
        .publisher_builder()
        .initial_max_slice_len(SAFETY_MODEL_INITIAL_BYTES)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| ipc("creating the safety-model publisher", e))
}

/// An actor's safety-model subscriber, asking for the newest model (history 1).
pub fn safety_model_subscriber(
    service: &PubSubFactory<Ipc, [u8], SafetyModelHeader>,
) -> Result<Subscriber<Ipc, [u8], SafetyModelHeader>, RuntimeError> {
    newest_value_subscriber(service, "safety-model")
}

/// A subscriber to a service of latest values (the policy, the safety model) that asks for
/// the current one on joining (history 1).
fn newest_value_subscriber<T, H>(
    service: &PubSubFactory<Ipc, [T], H>,
    what: &str,
) -> Result<Subscriber<Ipc, [T], H>, RuntimeError>
where
    T: std::fmt::Debug + ZeroCopySend + 'static,
    H: std::fmt::Debug + ZeroCopySend + 'static,
{
    service
        .subscriber_builder()
        .history_request(1)
        .buffer_size(2)
        .create()
        .map_err(|e| ipc(format!("creating the {what} subscriber"), e))
}

/// Publish a model's `bytes` as of the learner's `version`.
pub fn publish_safety_model(
    publisher: &Publisher<Ipc, [u8], SafetyModelHeader>,
    version: u64,
    bytes: &[u8],
) -> Result<(), RuntimeError> {
    let mut sample = publisher
        .loan_slice_uninit(bytes.len())
        .map_err(|e| ipc("loaning a safety-model sample", e))?;
    *sample.user_header_mut() = SafetyModelHeader {
        version,
        protocol_version: RUNTIME_VERSION,
        _pad: 0,
    };
    sample
        .write_from_slice(bytes)
        .send()
        .map_err(|e| ipc("sending the safety model", e))?;
    Ok(())
}

fn event_service(
    node: &Node<Ipc>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, RuntimeError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_listeners(MAX_ACTORS)
        .max_notifiers(MAX_ACTORS)
        .max_nodes(MAX_ACTORS + 4)
        .open_or_create()
        .map_err(|e| ipc(format!("opening {name}"), e))
}

/// A notifier on an event service of the run.
pub fn notifier(node: &Node<Ipc>, name: &str) -> Result<Notifier<Ipc>, RuntimeError> {
    event_service(node, name)?
        .notifier_builder()
        .create()
        .map_err(|e| ipc(format!("creating a notifier on {name}"), e))
}

/// A listener on an event service of the run.
pub fn listener(node: &Node<Ipc>, name: &str) -> Result<Listener<Ipc>, RuntimeError> {
    event_service(node, name)?
        .listener_builder()
        .create()
        .map_err(|e| ipc(format!("creating a listener on {name}"), e))
}

/// A new incarnation number for this process: `CLOCK_REALTIME` nanoseconds with the low 16
/// bits replaced by the process id's. Unique per start (two starts of one actor id are
/// milliseconds apart, and processes started within the same 65 µs have different pids),
/// and ordered by start time, so the learner can tell a late transition of an earlier
/// incarnation from one of a later.
pub fn incarnation() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    (nanos & !0xFFFF) | (u64::from(std::process::id()) & 0xFFFF)
}

/// Whether a failed transition send may simply be retried: a signal (SIGSTOP/SIGCONT, a
/// job-control stop, any handled signal) interrupted iceoryx2's wait for room in the
/// learner's buffer, which it reports as `InternalError` (EINTR in its adaptive wait). With
/// the one learner subscriber the transition was not delivered, so retrying loses nothing;
/// a second subscriber that did get it sees a duplicate and drops it.
pub fn send_retryable(e: &iceoryx2::port::SendError) -> bool {
    matches!(e, iceoryx2::port::SendError::InternalError)
}

/// Sends in a row that may fail as [`send_retryable`] before the sender gives up. One
/// signal cuts one wait short; a thousand in a row without a delivery between them is not
/// job control but a fault that iceoryx2 happens to report the same way, and retrying it
/// forever would hide it.
pub const MAX_INTERRUPTED_SENDS_IN_A_ROW: u32 = 1000;

/// Counts transition sends cut short in a row, to tell a signal from a lasting fault.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Interruptions {
    in_a_row: u32,
}

impl Interruptions {
    /// A send failed with `e`: whether to keep the transition and retry it ([`send_retryable`]
    /// and fewer than [`MAX_INTERRUPTED_SENDS_IN_A_ROW`] such failures since the last
    /// delivery).
    pub fn retry_after(&mut self, e: &iceoryx2::port::SendError) -> bool {
        if !send_retryable(e) || self.in_a_row >= MAX_INTERRUPTED_SENDS_IN_A_ROW {
            return false;
        }
        self.in_a_row += 1;
        true
    }

    /// A send was delivered: the next interruption is the first in a row.
    pub fn delivered(&mut self) {
        self.in_a_row = 0;
    }
}

/// How long a blocked transition publisher sleeps before it looks again.
fn backpressure_backoff(waited: Duration) -> Duration {
    (waited / 4).clamp(Duration::from_micros(20), Duration::from_millis(1))
}

/// An actor's transition publisher: retries until delivered, never drops.
///
/// A full learner buffer is the normal state of a run (the learner is the slow side), and
/// iceoryx2's own retry yields the CPU some ten thousand times before it sleeps: an actor
/// burned most of a core in `sched_yield` that way. The handler backs off instead, sleeping
/// a quarter of the time waited so far (20 µs to 1 ms), so a blocked actor costs little
/// and still resumes within about a millisecond of the learner draining its buffer.
/// After some 10 000 retries iceoryx2's own wait sleeps in `clock_nanosleep`, which a
/// signal interrupts: the send then fails with an error [`send_retryable`] accepts, and
/// the caller keeps the transition and sends it again.
pub fn transition_publisher(
    service: &PubSubFactory<Ipc, TransitionMsg, ()>,
) -> Result<Publisher<Ipc, TransitionMsg, ()>, RuntimeError> {
    service
        .publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(|info: &iceoryx2::port::BackpressureInfo| {
            std::thread::sleep(backpressure_backoff(info.elapsed_time));
            iceoryx2::port::BackpressureAction::Retry
        })
        .max_loaned_samples(2)
        .create()
        .map_err(|e| ipc("creating the transition publisher", e))
}

/// The learner's transition subscriber.
pub fn transition_subscriber(
    service: &PubSubFactory<Ipc, TransitionMsg, ()>,
) -> Result<Subscriber<Ipc, TransitionMsg, ()>, RuntimeError> {
    service
        .subscriber_builder()
        .buffer_size(TRANSITION_BUFFER)
        .create()
        .map_err(|e| ipc("creating the transition subscriber", e))
}

/// An actor's policy subscriber, asking for the current policy (history 1).
pub fn policy_subscriber(
    service: &PubSubFactory<Ipc, [f32], PolicyHeader>,
) -> Result<Subscriber<Ipc, [f32], PolicyHeader>, RuntimeError> {
    newest_value_subscriber(service, "policy")
}

/// The learner's policy publisher for `param_count` parameters.
pub fn policy_publisher(
    service: &PubSubFactory<Ipc, [f32], PolicyHeader>,
    param_count: usize,
) -> Result<Publisher<Ipc, [f32], PolicyHeader>, RuntimeError> {
    service
        .publisher_builder()
        .initial_max_slice_len(param_count.max(1))
        .create()
        .map_err(|e| ipc("creating the policy publisher", e))
}

/// Publish `params` with `header` (its `param_count` and protocol version are set here).
/// Weights with a NaN or an infinity are refused, never sent: an actor would act on them.
pub fn publish_policy(
    publisher: &Publisher<Ipc, [f32], PolicyHeader>,
    header: &PolicyHeader,
    params: &[f32],
) -> Result<(), RuntimeError> {
    check_finite_policy(params)?;
    let mut sample = publisher
        .loan_slice_uninit(params.len())
        .map_err(|e| ipc("loaning a policy sample", e))?;
    *sample.user_header_mut() = PolicyHeader {
        param_count: params.len() as u64,
        protocol_version: RUNTIME_VERSION,
        ..*header
    };
    sample
        .write_from_slice(params)
        .send()
        .map_err(|e| ipc("sending the policy", e))?;
    Ok(())
}

/// Refuse policy weights that hold a NaN or an infinity, naming the first.
pub fn check_finite_policy(params: &[f32]) -> Result<(), RuntimeError> {
    match params.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(RuntimeError::Malformed {
            what: "policy weights",
            reason: format!(
                "parameter {i} of {} is {} (training diverged; weights that are not finite \
                 are never published)",
                params.len(),
                params[i]
            ),
        }),
    }
}

/// A transition sample loaned from the publisher's shared memory, filled and ready to send.
pub type TransitionSample = SampleMut<Ipc, TransitionMsg, ()>;

/// Loan a sample from `publisher` and let `write` fill the message in place, in shared
/// memory: the transition is written once, where the learner reads it, with no message on
/// the stack or heap in between. The message starts zeroed (nothing of an earlier sample
/// shows in the unused capacity); a failed `write` returns the sample to the publisher.
pub fn loan_transition(
    publisher: &Publisher<Ipc, TransitionMsg, ()>,
    write: impl FnOnce(&mut TransitionMsg) -> Result<(), RuntimeError>,
) -> Result<TransitionSample, RuntimeError> {
    let mut sample = publisher
        .loan_uninit()
        .map_err(|e| ipc("loaning a transition sample", e))?;
    write(sample.payload_mut().write(TransitionMsg::zeroed()))?;
    // SAFETY: the payload was initialised by the `write` of a whole message just above.
    Ok(unsafe { sample.assume_init() })
}

/// Publish one transition (blocks while the learner's buffer is full), filled in place in
/// a loaned sample ([`loan_transition`]). Returns how many subscribers received it: 0
/// means no learner is connected and nothing was delivered.
pub fn publish_transition(
    publisher: &Publisher<Ipc, TransitionMsg, ()>,
    actor_id: u64,
    sequence: u64,
    t: &TransitionView<'_>,
) -> Result<usize, RuntimeError> {
    loan_transition(publisher, |msg| msg.fill(actor_id, sequence, t))?
        .send()
        .map_err(|e| ipc("sending a transition", e))
}

impl TransitionMsg {
    pub fn zeroed() -> Self {
        Self {
            actor_id: 0,
            incarnation: 0,
            sequence: 0,
            token: 0,
            protocol_version: RUNTIME_VERSION,
            obs_len: 0,
            action_len: 0,
            reward_len: 0,
            observables_len: 0,
            alpha_len: 0,
            done: 0.0,
            _pad: 0,
            obs: [0.0; MAX_DIM],
            action: [0.0; MAX_DIM],
            next_obs: [0.0; MAX_DIM],
            reward: [0.0; MAX_OBJECTIVES],
            observables: [0.0; MAX_OBSERVABLES],
            alpha: [0.0; MAX_OBJECTIVES],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interrupted_sends_are_retried_until_too_many_come_in_a_row() {
        use iceoryx2::port::SendError;
        let mut interruptions = Interruptions::default();
        for _ in 0..3 {
            for _ in 0..MAX_INTERRUPTED_SENDS_IN_A_ROW {
                assert!(interruptions.retry_after(&SendError::InternalError));
            }
            // A delivery in between: the next signal starts a new row.
            interruptions.delivered();
        }
        for _ in 0..MAX_INTERRUPTED_SENDS_IN_A_ROW {
            assert!(interruptions.retry_after(&SendError::InternalError));
        }
        assert!(!interruptions.retry_after(&SendError::InternalError));
        assert!(!interruptions.retry_after(&SendError::InternalError));
        // Other errors are never retried.
        let mut fresh = Interruptions::default();
        assert!(!fresh.retry_after(&SendError::ConnectionBrokenSinceSenderNoLongerExists));
    }

    fn thread_cpu_time() -> Duration {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: a valid timespec to fill, and a clock every Linux has.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
        assert_eq!(rc, 0);
        Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
    }

    /// An actor blocked on a full learner buffer sleeps rather than spins, and its
    /// transition goes through once the learner takes one: nothing is dropped.
    #[test]
    fn a_publisher_blocked_on_a_full_buffer_waits_without_spinning_and_delivers() {
        let run = RunId::new(&format!("bp{}", std::process::id())).expect("run id");
        // Released on every exit path, a failed assertion included.
        struct Release(RunId);
        impl Drop for Release {
            fn drop(&mut self) {
                let _ = self.0.release();
            }
        }
        let _release = Release(run.clone());
        let names = RuntimeServiceNames::new(&run);
        let node = run_node(&run).expect("node");
        let service = transition_service(&node, &names).expect("service");
        let subscriber = transition_subscriber(&service).expect("subscriber");
        let view = TransitionView {
            obs: &[1.0],
            action: &[0.5],
            reward: &[-1.0],
            next_obs: &[2.0],
            done: 0.0,
            observables: &[],
            alpha: &[],
        };
        let blocked = Duration::from_millis(400);
        let (filled_tx, filled) = std::sync::mpsc::channel();
        let (connected_tx, connected) = std::sync::mpsc::channel::<()>();
        // The actor keeps its publisher until the learner has read everything: a dropped
        // publisher takes its undelivered samples with it.
        let (drained_tx, drained) = std::sync::mpsc::channel::<()>();
        let actor = {
            let run = run.clone();
            std::thread::spawn(move || {
                let names = RuntimeServiceNames::new(&run);
                let node = run_node(&run).expect("node");
                let service = transition_service(&node, &names).expect("service");
                let publisher = transition_publisher(&service).expect("publisher");
                // Wait until the publisher sees the learner's subscriber.
                let deadline = std::time::Instant::now() + Duration::from_secs(5);
                while service.dynamic_config().number_of_subscribers() == 0 {
                    assert!(std::time::Instant::now() < deadline, "no subscriber");
                    std::thread::sleep(Duration::from_millis(1));
                }
                let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
                    &publisher,
                );
                // The learner's side connects too (its receive loop does this in a run).
                filled_tx.send(()).expect("tell the learner");
                connected
                    .recv_timeout(Duration::from_secs(10))
                    .expect("the learner connected");
                for sequence in 1..=TRANSITION_BUFFER as u64 {
                    let delivered = publish_transition(&publisher, 0, sequence, &view);
                    assert_eq!(delivered.expect("fill"), 1);
                }
                filled_tx.send(()).expect("tell the learner");
                // The buffer is full: this send blocks until the learner takes one.
                let (cpu, wall) = (thread_cpu_time(), std::time::Instant::now());
                let delivered =
                    publish_transition(&publisher, 0, TRANSITION_BUFFER as u64 + 1, &view)
                        .expect("blocked send");
                let result = (delivered, thread_cpu_time() - cpu, wall.elapsed());
                filled_tx.send(()).expect("tell the learner");
                let _ = drained.recv_timeout(Duration::from_secs(10));
                result
            })
        };
        filled
            .recv_timeout(Duration::from_secs(10))
            .expect("the actor's publisher exists");
        assert!(subscriber.receive().expect("receive").is_none());
        connected_tx.send(()).expect("tell the actor");
        // Let the actor fill the buffer and block, then take one transition.
        filled
            .recv_timeout(Duration::from_secs(10))
            .expect("the actor filled the buffer");
        std::thread::sleep(blocked);
        let first = subscriber
            .receive()
            .expect("receive")
            .map(|s| s.payload().sequence);
        filled
            .recv_timeout(Duration::from_secs(10))
            .expect("the blocked send returned");
        let mut sequences = Vec::new();
        while let Some(sample) = subscriber.receive().expect("receive") {
            sequences.push(sample.payload().sequence);
        }
        drained_tx.send(()).expect("tell the actor");
        let (delivered, cpu, wall) = actor.join().expect("actor thread");
        let expected: Vec<u64> = (2..=TRANSITION_BUFFER as u64 + 1).collect();
        assert_eq!(sequences, expected);
        assert_eq!(first, Some(1));
        assert_eq!(delivered, 1, "the blocked transition reached the learner");
        assert!(wall >= blocked / 2, "the send did not block ({wall:?})");
        // Spinning costs about one CPU second per second blocked; backing off, a few ms.
        assert!(
            cpu.as_secs_f64() < 0.2 * wall.as_secs_f64(),
            "blocked for {wall:?} using {cpu:?} of CPU"
        );
        drop((subscriber, service, node));
    }

    #[test]
    fn an_actor_reads_its_own_grant() {
        let mut h = PolicyHeader::default();
        assert_eq!(h.step_limit(1, 7), StepLimit::Unlimited);
        h.budget = 1;
        h.grants[0] = StepGrant {
            actor_id: 1,
            incarnation: 7,
            until: 40,
        };
        h.grants[1] = StepGrant {
            actor_id: 2,
            incarnation: 9,
            until: 12,
        };
        h.grant_count = 2;
        assert_eq!(h.step_limit(1, 7), StepLimit::Until(40));
        assert_eq!(h.step_limit(2, 9), StepLimit::Until(12));
        // Another incarnation of a listed id (a restart the learner has not seen) is not it.
        assert_eq!(h.step_limit(1, 8), StepLimit::Steps(0));
        h.unlisted_steps = 5;
        assert_eq!(h.step_limit(3, 1), StepLimit::Steps(1));
        // A count past the table (a malformed header) reads the whole table, no further.
        h.grant_count = u32::MAX;
        assert_eq!(h.grants().len(), MAX_ACTORS);
        assert_eq!(h.step_limit(2, 9), StepLimit::Until(12));
    }

    #[test]
    fn layouts_have_no_implicit_padding() {
        let t = std::mem::size_of::<TransitionMsg>();
        assert_eq!(
            t,
            8 * 4 + 4 * 8 + 4 * (3 * MAX_DIM + 2 * MAX_OBJECTIVES + MAX_OBSERVABLES)
        );
        let h = std::mem::size_of::<PolicyHeader>();
        assert_eq!(
            h,
            8 * 4 + 3 * 8 * MAX_ACTORS + 4 * 3 + 4 * (2 * MAX_LAYERS + 1) + 4 * 4
        );
        assert_eq!(std::mem::size_of::<RunSettings>(), 8 * 4 + 4 * 4);
    }

    #[test]
    fn a_transition_round_trips_and_oversize_fields_are_refused() {
        let (obs, action, next) = ([1.0, 2.0, 3.0], [0.5, -0.5], [4.0, 5.0, 6.0]);
        let view = TransitionView {
            obs: &obs,
            action: &action,
            reward: &[-1.5],
            next_obs: &next,
            done: 1.0,
            observables: &[1.0, 2.0, 3.0],
            alpha: &[],
        };
        let mut msg = TransitionMsg::zeroed();
        msg.fill(7, 42, &view).unwrap();
        let back = msg.view().unwrap();
        assert_eq!((msg.actor_id, msg.sequence), (7, 42));
        assert_eq!(back.obs, obs);
        assert_eq!(back.next_obs, next);
        assert_eq!(back.action, action);
        assert_eq!(back.reward, [-1.5]);
        assert_eq!(back.done, 1.0);
        let big = vec![0.0; MAX_DIM + 1];
        let too_big = TransitionView {
            obs: &big,
            next_obs: &big,
            ..view
        };
        assert!(msg.fill(0, 1, &too_big).is_err());
        msg.obs_len = MAX_DIM as u32 + 1;
        assert!(msg.view().is_err());
    }

    #[test]
    fn incarnations_differ_per_start_and_grow_with_time() {
        let first = incarnation();
        std::thread::sleep(Duration::from_millis(1));
        let second = incarnation();
        assert!(second > first, "{first:#x} then {second:#x}");
        assert_eq!(first & 0xFFFF, u64::from(std::process::id()) & 0xFFFF);
        let mut msg = TransitionMsg::zeroed();
        msg.incarnation = first;
        let view = TransitionView {
            obs: &[1.0],
            action: &[0.0],
            reward: &[0.0],
            next_obs: &[1.0],
            done: 0.0,
            observables: &[],
            alpha: &[],
        };
        msg.fill(3, 9, &view).unwrap();
        assert_eq!((msg.actor_id, msg.incarnation, msg.sequence), (3, first, 9));
    }

    #[test]
    fn actor_zero_keeps_the_base_seed_and_others_differ() {
        assert_eq!(per_actor_seed(123, 0), 123);
        let seeds: std::collections::HashSet<u64> =
            (0..100).map(|k| per_actor_seed(123, k)).collect();
        assert_eq!(seeds.len(), 100);
    }

    #[test]
    fn weights_and_transitions_cross_a_node() {
        let run = RunId::new(&format!("rt{}", std::process::id())).unwrap();
        {
            let names = RuntimeServiceNames::new(&run);
            let node = run_node(&run).unwrap();
            let policy = policy_service(&node, &names).unwrap();
            let publisher = policy_publisher(&policy, 4).unwrap();
            let header = PolicyHeader {
                version: 3,
                layout_hash: 99,
                ..Default::default()
            };
            publish_policy(&publisher, &header, &[1.0, 2.0, 3.0, 4.0]).unwrap();
            // A late subscriber gets the last policy from the history.
            let subscriber = policy_subscriber(&policy).unwrap();
            use iceoryx2::port::update_connections::UpdateConnections;
            publisher.update_connections().unwrap();
            let sample = subscriber.receive().unwrap().expect("history sample");
            assert_eq!(sample.user_header().version, 3);
            assert_eq!(sample.user_header().param_count, 4);
            assert_eq!(sample.payload(), &[1.0, 2.0, 3.0, 4.0]);
            drop(sample);
            // Weights that are not finite never go out: the subscriber sees nothing new.
            for bad in [f32::NAN, f32::INFINITY] {
                let next = PolicyHeader {
                    version: 4,
                    ..header
                };
                let refused = publish_policy(&publisher, &next, &[1.0, bad, 3.0, 4.0]);
                match refused {
                    Err(RuntimeError::Malformed { reason, .. }) => {
                        assert!(reason.contains("parameter 1 of 4"), "{reason}")
                    }
                    other => panic!("{bad} weights were not refused: {other:?}"),
                }
                assert!(subscriber.receive().unwrap().is_none());
            }

            let transitions = transition_service(&node, &names).unwrap();
            let sub = transition_subscriber(&transitions).unwrap();
            let publ = transition_publisher(&transitions).unwrap();
            let view = TransitionView {
                obs: &[1.0],
                action: &[0.1],
                reward: &[2.0],
                next_obs: &[3.0],
                done: 0.0,
                observables: &[],
                alpha: &[],
            };
            for seq in 1..=300 {
                publish_transition(&publ, 5, seq, &view).unwrap();
                let got = sub.receive().unwrap().expect("a transition");
                assert_eq!(got.payload().sequence, seq);
            }
        }
        assert_eq!(run.release().unwrap(), 0);
        assert!(
            run.leftover_files().is_empty(),
            "{:?}",
            run.leftover_files()
        );
    }

    #[test]
    fn a_late_subscriber_gets_the_newest_safety_model_of_any_size() {
        let run = RunId::new(&format!("sm{}", std::process::id())).unwrap();
        {
            let names = RuntimeServiceNames::new(&run);
            let node = run_node(&run).unwrap();
            let service = safety_model_service(&node, &names).unwrap();
            let publisher = safety_model_publisher(&service).unwrap();
            publish_safety_model(&publisher, 1, &[7; 10]).unwrap();
            // Larger than the initial payload: the publisher grows it.
            let big: Vec<u8> = (0..3 * SAFETY_MODEL_INITIAL_BYTES)
                .map(|i| i as u8)
                .collect();
            publish_safety_model(&publisher, 2, &big).unwrap();
            let subscriber = safety_model_subscriber(&service).unwrap();
            use iceoryx2::port::update_connections::UpdateConnections;
            publisher.update_connections().unwrap();
            let sample = subscriber.receive().unwrap().expect("history sample");
            assert_eq!(sample.user_header().version, 2);
            assert_eq!(sample.user_header().protocol_version, RUNTIME_VERSION);
            assert_eq!(sample.payload(), &big[..]);
            assert!(subscriber.receive().unwrap().is_none());
        }
        assert_eq!(run.release().unwrap(), 0);
        assert!(
            run.leftover_files().is_empty(),
            "{:?}",
            run.leftover_files()
        );
    }
}
