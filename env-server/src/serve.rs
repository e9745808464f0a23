//! `env-server serve`: one process serving reset and step of one problem to any number of
//! actors over iceoryx2, with machine protection ahead of the simulator.
//!
//! [`EnvService`] is the whole request logic without IPC (one machine per actor, protection,
//! watchdog, counters), so it can be tested and benchmarked in-process; [`serve`] wraps it
//! in the iceoryx2 services of `lcrl-proto` and a `WaitSet` loop that ends on SIGINT/SIGTERM.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use lcrl_physics::{Env, EnvError, Objective};
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections;
use lcrl_proto::iceoryx2::prelude::*;
use lcrl_proto::iceoryx2::service::port_factory::server::ServerCreateError;
use lcrl_proto::run::service_name;
use lcrl_proto::{
    Band, EnvRequest, EnvResponse, EnvServiceNames, EnvSpecMsg, EnvStatusMsg, Envelope,
    MAX_OBJECTIVES, MAX_OBSERVABLES, PROTOCOL_VERSION, ProtectionInfo, ProtoError, RequestKind,
    RunId, SpecInfo, Status, StatusInfo, Termination,
};
use tracing::{debug, error, info, warn};

use crate::protection::{
    DEFAULT_TOLERANCE, Fault, Protection, ProtectionError, SafeSettings, check_measurement,
};
use crate::simulator::{Simulator, SimulatorError};

/// Longest sleep of the server loop: bounds the latency for clients that do not notify
/// `request-ready` (a plain Python client) and the watchdog's lateness.
pub const TICK: Duration = Duration::from_millis(5);
/// Counters are republished at least this often even when unchanged (uptime moves).
pub const STATUS_PERIOD: Duration = Duration::from_secs(1);
/// A machine idle this long may be dropped to make room for a new actor.
pub const ACTOR_IDLE_EVICTION: Duration = Duration::from_secs(60);
/// Clients and subscribers one server accepts (iceoryx2 allocates for this many).
pub const MAX_CLIENTS: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Simulator(#[from] SimulatorError),
    #[error(transparent)]
    Proto(#[from] ProtoError),
    #[error("machine protection: {0}")]
    Protection(#[from] ProtectionError),
    #[error("iceoryx2 failed {during}: {reason}")]
    Ipc { during: String, reason: String },
    #[error("another env-server already serves problem {problem} in run {run}")]
    AlreadyServed { problem: String, run: String },
    #[error("{0}")]
    BadOption(String),
}

fn ipc(during: impl Into<String>, error: impl std::fmt::Debug) -> ServeError {
    ServeError::Ipc {
        during: during.into(),
        reason: format!("{error:?}"),
    }
}

/// Options of `env-server serve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Problem to serve: 8d, 16d, 32d, north-linac or pendulum.
    #[arg(long)]
    pub problem: String,
    /// Cavity table (CSV) instead of the shipped one; CEBAF problems only.
    #[arg(long)]
    pub table: Option<PathBuf>,
    /// heat, trip, multi or vector (CEBAF; default heat), reward (Pendulum, the default).
    #[arg(long, value_parser = parse_objective)]
    pub objective: Option<Objective>,
    /// Run id: [A-Za-z0-9_-], at most 16 characters; names this run's iceoryx2 files.
    #[arg(long)]
    pub run_id: String,
    /// Refuse a step or reset moving any action component further than this from its
    /// current setting.
    #[arg(long, alias = "max-delta", allow_negative_numbers = true)]
    pub max_step_change: Option<f64>,
    /// Refuse a step or reset changing any action component faster than this many action
    /// units per second, counted from when the current setting was applied.
    #[arg(long, value_name = "RATE", allow_negative_numbers = true)]
    pub max_change_per_s: Option<f64>,
    /// Energy interlock: a step or reset whose constrained observable (CEBAF: the energy)
    /// lies more than MARGIN outside the band is answered InterlockTripped and the last safe
    /// settings are restored; without a value, MARGIN is 0.
    #[arg(long, value_name = "MARGIN", num_args = 0..=1, default_missing_value = "0",
          allow_negative_numbers = true)]
    pub energy_interlock: Option<f64>,
    /// After this many milliseconds of silence from an actor, return its machine to its last
    /// safe settings.
    #[arg(long)]
    pub watchdog_ms: Option<u64>,
    /// Seed of the actors' environments (each actor's generator is derived from it and its id).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Actions this far outside a bound are clamped onto it; further, refused.
    #[arg(long, default_value_t = DEFAULT_TOLERANCE)]
    pub action_tolerance: f64,
    /// Most actors the server keeps a machine for (at least 1: with 0 no actor could ever
    /// open a session).
    #[arg(long, default_value_t = 1024,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub max_actors: usize,
    /// When the server stops, write what it did here as JSON: steps and resets applied,
    /// refusals by reason, interlock trips, the largest change applied in one move.
    #[arg(long, value_name = "FILE")]
    pub stats_file: Option<PathBuf>,
}

pub fn parse_objective(s: &str) -> Result<Objective, String> {
    [
        Objective::Heat,
        Objective::Trip,
        Objective::Multi,
        Objective::Vector,
        Objective::Reward,
    ]
    .into_iter()
    .find(|o| o.name() == s)
    .ok_or_else(|| format!("unknown objective {s:?}; one of heat, trip, multi, vector, reward"))
}

/// Settings of an [`EnvService`].
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceConfig {
    pub seed: u64,
    pub action_tolerance: f64,
    pub max_step_change: Option<f64>,
    pub max_change_per_s: Option<f64>,
    /// The energy interlock's margin outside the band; `None`: off.
    pub energy_interlock: Option<f64>,
    pub watchdog: Option<Duration>,
    pub max_actors: usize,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            action_tolerance: DEFAULT_TOLERANCE,
            max_step_change: None,
            max_change_per_s: None,
            energy_interlock: None,
            watchdog: None,
            max_actors: 1024,
        }
    }
}

/// One actor's machine.
struct Machine {
    env: Box<dyn Env>,
    /// The episode of the actor's last accepted reset.
    episode: Option<u64>,
    last_sequence: u64,
    /// Current setting in action units: the change limit's reference.
    setting: Option<Vec<f64>>,
    /// When `setting` was applied: the rate limit's reference.
    applied_at: Instant,
    guard: SafeSettings,
    /// The watchdog restored the machine since the last reset: the episode is void.
    voided: bool,
    /// The client this actor id's machine belongs to (its first), while its node lives.
    owner: Option<Origin>,
    /// The observation now (what a read answers); `None` before the first reset.
    obs: Option<Vec<f64>>,
}

impl Machine {
    /// Give the machine to the client at `origin` unless another client owns it and
    /// `node_alive` says that one still lives: then the refusal's reason.
    fn claim(
        &mut self,
        actor: u64,
        origin: Origin,
        node_alive: &mut dyn FnMut(u128) -> bool,
    ) -> Result<(), String> {
        match self.owner {
            None => self.owner = Some(origin),
            Some(owner) if owner.client == origin.client => {}
            Some(owner) => {
                // Node 0 is "not given": such an owner cannot be told alive, so it keeps
                // nothing.
                if owner.node != 0 && node_alive(owner.node) {
                    return Err(format!(
                        "actor id {actor} belongs to another client, which is still alive; \
                         nothing applied (give every actor its own id)"
                    ));
                }
                // The owner is gone (a restarted actor takes its id back): a new session,
                // which must reset first.
                info!(
                    actor,
                    "the actor's previous client is gone; its machine passes to the new one"
                );
                self.owner = Some(origin);
                self.episode = None;
                self.last_sequence = 0;
            }
        }
        Ok(())
    }
}

/// Who sent a request: the iceoryx2 client port (set by iceoryx2, so a client cannot claim
/// another's) and the node id the client declares in `EnvRequest::client_node`, which
/// tells whether it is still alive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    pub client: u128,
    pub node: u128,
}

impl Origin {
    /// Every in-process request (tests, benchmarks): one client.
    pub const LOCAL: Origin = Origin { client: 0, node: 0 };

    /// The origin of a request received from client port `client`.
    pub fn of(client: u128, request: &EnvRequest) -> Self {
        let [low, high] = request.client_node;
        Self {
            client,
            node: u128::from(high) << 64 | u128::from(low),
        }
    }
}

/// Put `machine` back at `state` (a restore by the protection itself: the watchdog, or a
/// step whose measurement was a fault). Not subject to the change and rate limits: it is
/// the move to settings known to be safe.
fn put_back(
    machine: &mut Machine,
    simulator: &Simulator,
    state: &[f64],
    now: Instant,
) -> Result<(), EnvError> {
    let obs = machine.env.reset_to(state)?;
    machine.setting = simulator.setting_after_reset(&obs);
    machine.applied_at = now;
    machine.obs = Some(obs);
    Ok(())
}

/// After a fault: put `machine` back at its last safe settings; what happened, for the
/// refusal's message.
fn restore_safe(machine: &mut Machine, simulator: &Simulator, actor: u64, now: Instant) -> String {
    match machine.guard.safe_state().map(<[f64]>::to_vec) {
        Some(state) => match put_back(machine, simulator, &state, now) {
            Ok(()) => "the last safe settings are restored".to_string(),
            Err(e) => {
                error!(actor, "restoring the last safe settings failed: {e}");
                format!("restoring the last safe settings failed: {e}")
            }
        },
        None => "no safe settings are known to restore".to_string(),
    }
}

/// What an env-server did, for `--stats-file`: written once, when it stops.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ServeRecord {
    pub steps_applied: u64,
    pub resets_applied: u64,
    /// Refusals by status name (`change_limited`, `machine_fault`, …).
    pub refused: std::collections::BTreeMap<String, u64>,
    /// Moves (steps or resets) whose measurement tripped the energy interlock.
    pub interlock_trips: u64,
    /// The largest change of any action component in one move a client asked for and the
    /// server applied (restores by the protection itself are not counted), in action units.
    pub max_step_change_applied: f64,
}

/// The request logic of an env-server, without IPC.
pub struct EnvService {
    simulator: Simulator,
    protection: Protection,
    config: ServiceConfig,
    spec: SpecInfo,
    machines: HashMap<u64, Machine>,
    counters: StatusInfo,
    started: Instant,
    /// Where a protected simulator's machines stand before any client moves them.
    operating: Option<Vec<f64>>,
    tally: Tally,
}

/// What the moves so far did, beyond the published counters.
#[derive(Debug, Default)]
struct Tally {
    interlock_trips: u64,
    max_step_change_applied: f64,
}

impl Tally {
    fn moved(&mut self, from: Option<&[f64]>, to: &[f64]) {
        let change = from.map_or(0.0, |from| lcrl_proto::ramp::largest_change(from, to));
        self.max_step_change_applied = self.max_step_change_applied.max(change);
    }
}

/// A per-actor seed: the server's seed and the actor id mixed (splitmix64), so actors draw
/// different but reproducible start states.
fn actor_seed(seed: u64, actor_id: u64) -> u64 {
    lcrl_proto::seed::stream(seed, actor_id)
}

impl EnvService {
    /// Refuses a problem that does not fit the protocol or protection settings that cannot
    /// be enforced, before anything is served.
    pub fn new(
        simulator: Simulator,
        config: ServiceConfig,
        server_instance: u64,
    ) -> Result<Self, ServeError> {
        let env_spec = simulator.spec().clone();
        let protection = Protection::new(
            env_spec.action_low.clone(),
            env_spec.action_high.clone(),
            config.action_tolerance,
            config.max_step_change,
        )?
        .with_rate_limit(config.max_change_per_s)?;
        if let Some(margin) = config.energy_interlock
            && !(margin.is_finite() && margin >= 0.0)
        {
            return Err(ProtectionError::BadInterlockMargin(margin).into());
        }
        // A margin past every energy the machine can reach is advertised and does nothing.
        if let (Some(margin), Some((reach_low, reach_high))) =
            (config.energy_interlock, simulator.energy_range())
        {
            let band = env_spec.constraint;
            if band.lower - margin <= reach_low && band.upper + margin >= reach_high {
                return Err(ProtectionError::InterlockNeverTrips {
                    margin,
                    lower: band.lower,
                    upper: band.upper,
                    reach_low,
                    reach_high,
                }
                .into());
            }
        }
        if config.watchdog.is_some_and(|w| w.is_zero()) {
            return Err(ServeError::BadOption(
                "the watchdog silence must be positive".into(),
            ));
        }
        let spec = SpecInfo {
            protocol_version: PROTOCOL_VERSION,
            problem: env_spec.problem.clone(),
            objective: simulator.objective().name().to_string(),
            obs_dim: env_spec.obs_dim,
            action_dim: env_spec.action_dim,
            state_dim: simulator.state_dim(),
            observable_names: env_spec.observable_names.clone(),
            objective_names: env_spec.objective_names.clone(),
            action_low: env_spec.action_low.clone(),
            action_high: env_spec.action_high.clone(),
            episode_len: env_spec.episode_len,
            constraint: Band {
                observable: env_spec.constraint.observable,
                lower: env_spec.constraint.lower,
                upper: env_spec.constraint.upper,
                weight: env_spec.constraint.weight,
            },
            table_hash: env_spec.table_hash,
            server_instance,
            protection: ProtectionInfo {
                action_tolerance: config.action_tolerance,
                max_step_change: config.max_step_change,
                watchdog: config.watchdog,
                max_change_per_s: config.max_change_per_s,
                energy_interlock_margin: config.energy_interlock,
            },
        };
        // Refuses a problem larger than MAX_DIM (and names that do not fit) now.
        spec.encode()?;
        let counters = StatusInfo {
            server_instance,
            ..StatusInfo::default()
        };
        // A protected machine is one in operation: it is somewhere in band already, and no
        // client's first request may jump it from nowhere.
        let protected = protection.limits_moves() || config.energy_interlock.is_some();
        let operating = if protected {
            simulator.operating_state(config.seed)
        } else {
            None
        };
        Ok(Self {
            simulator,
            protection,
            config,
            spec,
            machines: HashMap::new(),
            counters,
            started: Instant::now(),
            operating,
            tally: Tally::default(),
        })
    }

    /// The record `--stats-file` writes.
    pub fn record(&self) -> ServeRecord {
        ServeRecord {
            steps_applied: self.counters.steps_served,
            resets_applied: self.counters.resets_served,
            refused: Status::ALL
                .iter()
                .filter(|s| **s != Status::Ok && self.counters.count(**s) > 0)
                .map(|s| (s.name().to_string(), self.counters.count(*s)))
                .collect(),
            interlock_trips: self.tally.interlock_trips,
            max_step_change_applied: self.tally.max_step_change_applied,
        }
    }

    pub fn spec(&self) -> &SpecInfo {
        &self.spec
    }

    pub fn status(&self, now: Instant) -> StatusInfo {
        StatusInfo {
            actors: self.machines.len(),
            uptime: now.saturating_duration_since(self.started),
            ..self.counters.clone()
        }
    }

    /// Answer one request from the one in-process client ([`Origin::LOCAL`]). Never panics
    /// on any request content.
    pub fn handle(&mut self, request: &EnvRequest, now: Instant) -> EnvResponse {
        self.handle_from(request, Origin::LOCAL, now, &mut |_| true)
    }

    /// Answer one request from `origin`; `node_alive(node)` says whether a machine's owner
    /// is still alive when another client asks for its actor id.
    pub fn handle_from(
        &mut self,
        request: &EnvRequest,
        origin: Origin,
        now: Instant,
        node_alive: &mut dyn FnMut(u128) -> bool,
    ) -> EnvResponse {
        let response = self.answer(request, origin, now, node_alive);
        let status = Status::from_code(response.status).unwrap_or(Status::MachineFault);
        let count = {
            let slot = &mut self.counters.responses[status.code() as usize];
            *slot += 1;
            *slot
        };
        if status == Status::Ok {
            match RequestKind::from_code(request.envelope.kind) {
                Some(RequestKind::Step) => self.counters.steps_served += 1,
                Some(RequestKind::Reset | RequestKind::ResetTo) => {
                    self.counters.resets_served += 1;
                }
                Some(RequestKind::Read) | None => {}
            }
        } else {
            let message = lcrl_proto::layout::read_text(&response.message);
            // Every refusal at debug; at warn the 1st, 2nd, 4th, 8th, … of each kind, so a
            // flood of bad actions is visible without flooding the log.
            if count.is_power_of_two() {
                warn!(actor = request.envelope.actor_id, status = %status, count, "refused: {message}");
            } else {
                debug!(actor = request.envelope.actor_id, status = %status, count, "refused: {message}");
            }
        }
        response
    }

    fn refuse(
        &self,
        envelope: &Envelope,
        status: Status,
        reason: impl std::fmt::Display,
    ) -> EnvResponse {
        EnvResponse::refusal(
            envelope,
            status,
            &format!("env-server {}: {reason}", self.spec.problem),
        )
    }

    fn answer(
        &mut self,
        request: &EnvRequest,
        origin: Origin,
        now: Instant,
        node_alive: &mut dyn FnMut(u128) -> bool,
    ) -> EnvResponse {
        let envelope = request.envelope;
        let (kind, values) = match self.read_request(request) {
            Ok(read) => read,
            Err(response) => return *response,
        };
        if let Err(response) = self.ensure_machine(&envelope, now) {
            return *response;
        }
        // The machine exists now; split borrows so the protection can be read alongside it.
        let Self {
            simulator,
            protection,
            machines,
            spec,
            tally,
            ..
        } = self;
        let Some(machine) = machines.get_mut(&envelope.actor_id) else {
            return EnvResponse::refusal(&envelope, Status::MachineFault, "actor machine vanished");
        };
        let problem = spec.problem.as_str();
        let refuse = |status, reason: String| {
            EnvResponse::refusal(
                &envelope,
                status,
                &format!("env-server {problem}: {reason}"),
            )
        };

        if let Err(reason) = machine.claim(envelope.actor_id, origin, node_alive) {
            return refuse(Status::ActorInUse, reason);
        }
        if kind == RequestKind::Step && envelope.sequence <= machine.last_sequence {
            return refuse(
                Status::OutOfOrder,
                format!(
                    "sequence {} is not above the actor's previous {}",
                    envelope.sequence, machine.last_sequence
                ),
            );
        }
        machine.last_sequence = envelope.sequence;
        machine.guard.note_activity(now);

        let mut moving = Move {
            simulator,
            protection,
            spec,
            tally,
            envelope,
            now,
        };
        match kind {
            RequestKind::Reset | RequestKind::ResetTo => {
                moving.reset(machine, request, kind == RequestKind::Reset, values)
            }
            RequestKind::Step => moving.step(machine, values),
            RequestKind::Read => moving.read(machine),
        }
    }

    /// The request's kind and values, or the refusal of one this server cannot read: of
    /// another protocol version, of an unknown kind, or claiming more values than it holds.
    fn read_request<'r>(
        &self,
        request: &'r EnvRequest,
    ) -> Result<(RequestKind, &'r [f64]), Box<EnvResponse>> {
        let envelope = request.envelope;
        if envelope.protocol_version != PROTOCOL_VERSION {
            return Err(Box::new(self.refuse(
                &envelope,
                Status::VersionMismatch,
                format_args!(
                    "speaks lcrl protocol v{PROTOCOL_VERSION}, the request v{}",
                    envelope.protocol_version
                ),
            )));
        }
        let Some(kind) = RequestKind::from_code(envelope.kind) else {
            return Err(Box::new(self.refuse(
                &envelope,
                Status::UnknownRequest,
                format_args!("unknown request kind {}", envelope.kind),
            )));
        };
        let Some(values) = request.values() else {
            return Err(Box::new(self.refuse(
                &envelope,
                Status::WrongDimension,
                format_args!(
                    "request claims {} values, a request holds at most {}",
                    request.len,
                    request.values.len()
                ),
            )));
        };
        Ok((kind, values))
    }

    /// Make sure the actor has a machine, evicting the longest-idle one when full.
    fn ensure_machine(
        &mut self,
        envelope: &Envelope,
        now: Instant,
    ) -> Result<(), Box<EnvResponse>> {
        let actor = envelope.actor_id;
        if self.machines.contains_key(&actor) {
            return Ok(());
        }
        if self.machines.len() >= self.config.max_actors {
            let idlest = self
                .machines
                .iter()
                .min_by_key(|(_, m)| m.guard.last_activity())
                .map(|(&id, m)| (id, now.saturating_duration_since(m.guard.last_activity())));
            match idlest {
                Some((id, idle)) if idle >= ACTOR_IDLE_EVICTION => {
                    info!(
                        actor = id,
                        ?idle,
                        "dropping the machine of an idle actor to make room"
                    );
                    self.machines.remove(&id);
                }
                _ => {
                    return Err(Box::new(self.refuse(
                        envelope,
                        Status::TooManyActors,
                        format_args!("already keeps machines for {} actors", self.machines.len()),
                    )));
                }
            }
        }
        let env = self
            .simulator
            .make_env(actor_seed(self.config.seed, actor))
            .map_err(|e| Box::new(self.refuse(envelope, Status::MachineFault, e)))?;
        info!(actor, "new actor");
        let mut machine = Machine {
            env,
            episode: None,
            last_sequence: 0,
            setting: None,
            applied_at: now,
            guard: SafeSettings::new(now),
            voided: false,
            owner: None,
            obs: None,
        };
        if let Some(state) = &self.operating {
            // In band by construction (Simulator::operating_state): the first safe setting.
            put_back(&mut machine, &self.simulator, state, now)
                .map_err(|e| Box::new(self.refuse(envelope, Status::MachineFault, e)))?;
            machine.guard.record_safe(state.clone());
        }
        self.machines.insert(actor, machine);
        Ok(())
    }

    /// Return every machine silent for the watchdog's time to its last safe settings.
    /// Returns how many were restored.
    pub fn watchdog(&mut self, now: Instant) -> usize {
        let Some(silence) = self.config.watchdog else {
            return 0;
        };
        let mut restored = 0;
        for (&actor, machine) in &mut self.machines {
            if !machine.guard.due(silence, now) {
                continue;
            }
            let idle = now.saturating_duration_since(machine.guard.last_activity());
            let Some(state) = machine.guard.take_restore().map(<[f64]>::to_vec) else {
                // Never reset: the machine was never moved by this actor.
                continue;
            };
            match put_back(machine, &self.simulator, &state, now) {
                Ok(()) => {
                    machine.voided = true;
                    restored += 1;
                    self.counters.watchdog_restores += 1;
                    warn!(
                        actor,
                        ?idle,
                        restores = self.counters.watchdog_restores,
                        "watchdog: actor silent; its machine is back at its last safe settings"
                    );
                }
                Err(e) => error!(
                    actor,
                    "watchdog: restoring the last safe settings failed: {e}"
                ),
            }
        }
        restored
    }
}

/// One request's handling: what it reads beside its machine, and what it counts.
struct Move<'a> {
    simulator: &'a Simulator,
    protection: &'a Protection,
    spec: &'a SpecInfo,
    tally: &'a mut Tally,
    envelope: Envelope,
    now: Instant,
}

impl Move<'_> {
    fn refuse(&self, status: Status, reason: impl std::fmt::Display) -> EnvResponse {
        EnvResponse::refusal(
            &self.envelope,
            status,
            &format!("env-server {}: {reason}", self.spec.problem),
        )
    }

    /// Check what a move measured; on a fault (the move was applied) put the machine back
    /// at its last safe settings, end the episode, and return the refusal to answer.
    fn check_measured(
        &mut self,
        machine: &mut Machine,
        what: &str,
        measured: &[(&'static str, &[f64])],
    ) -> Option<EnvResponse> {
        let margin = self.spec.protection.energy_interlock_margin;
        let Err(fault) = check_measurement(measured, &self.spec.constraint, margin) else {
            return None;
        };
        let status = match fault {
            Fault::Interlock { .. } => {
                self.tally.interlock_trips += 1;
                Status::InterlockTripped
            }
            Fault::NonFinite { .. } => Status::MachineFault,
        };
        let restore = restore_safe(machine, self.simulator, self.envelope.actor_id, self.now);
        machine.episode = None;
        Some(self.refuse(
            status,
            format!("{what}{fault}; {restore}; reset to start a new episode"),
        ))
    }

    /// A reset (`random`) or reset_to: a move like any other, limited before it is applied
    /// and measured and interlocked after. Only a measured in-band start is a safe setting.
    fn reset(
        &mut self,
        machine: &mut Machine,
        request: &EnvRequest,
        random: bool,
        values: &[f64],
    ) -> EnvResponse {
        let since = self.now.saturating_duration_since(machine.applied_at);
        let (simulator, protection) = (self.simulator, self.protection);
        let obs = if random {
            // A random start is known only once applied, so under a change or rate limit it
            // cannot be checked: refused, as any move that may be too far.
            if protection.limits_moves() && machine.setting.is_some() && simulator.has_settings() {
                return self.refuse(
                    Status::ChangeLimited,
                    "a reset to a random start cannot be checked against the change and rate \
                     limits before it is applied; nothing applied (read the machine and \
                     reset_to its setting, then step within the limits)",
                );
            }
            // A simulator's reset cannot fail; any other machine's failure is its fault,
            // and no episode starts.
            match machine
                .env
                .reset((request.has_seed != 0).then_some(request.seed))
            {
                Ok(obs) => obs,
                Err(e) => return self.refuse(Status::MachineFault, e),
            }
        } else {
            if values.len() != simulator.state_dim() {
                return self.refuse(
                    Status::WrongDimension,
                    format_args!(
                        "the state has {} components, this machine's has {}",
                        values.len(),
                        simulator.state_dim()
                    ),
                );
            }
            // A non-finite state is the simulator's InvalidState, below.
            if values.iter().all(|v| v.is_finite())
                && let Some(to) = simulator.setting_of_state(values)
                && let Err(refusal) =
                    protection.check_move(&to, machine.setting.as_deref(), Some(since))
            {
                return self.refuse(refusal.status(), format_args!("reset_to: {refusal}"));
            }
            match machine.env.reset_to(values) {
                Ok(obs) => obs,
                Err(e @ (EnvError::NonFinite { .. } | EnvError::OutOfRange { .. })) => {
                    return self.refuse(Status::InvalidState, format_args!("{e}; nothing applied"));
                }
                Err(e @ EnvError::WrongLength { .. }) => {
                    return self.refuse(Status::WrongDimension, e);
                }
                Err(e) => return self.refuse(Status::MachineFault, e),
            }
        };
        let before = machine.setting.take();
        machine.setting = simulator.setting_after_reset(&obs);
        machine.applied_at = self.now;
        if let Some(to) = &machine.setting {
            self.tally.moved(before.as_deref(), to);
        }
        let state = simulator.state_of(&obs);
        let mut response = EnvResponse::answer(&self.envelope, Status::Ok);
        response.obs[..obs.len()].copy_from_slice(&obs);
        response.obs_len = obs.len() as u32;
        machine.obs = Some(obs);
        match simulator.measure_state(&state) {
            Some((observables, constraint)) => {
                let measured = [
                    ("observables", observables.as_slice()),
                    ("constraint", std::slice::from_ref(&constraint)),
                ];
                if let Some(refusal) = self.check_measured(machine, "reset: ", &measured) {
                    return refusal;
                }
                if self.spec.constraint.holds(&observables) {
                    machine.guard.record_safe(state);
                }
            }
            // Nothing to measure before a step (Pendulum): the start is what the watchdog
            // can return to.
            None => machine.guard.record_safe(state),
        }
        machine.episode = Some(self.envelope.episode_id);
        machine.voided = false;
        response
    }

    fn step(&mut self, machine: &mut Machine, values: &[f64]) -> EnvResponse {
        if machine.voided {
            return self.refuse(
                Status::WatchdogRestored,
                "the watchdog returned this machine to its last safe settings after a silence; \
                 reset to start a new episode",
            );
        }
        let Some(current) = machine.episode else {
            return self.refuse(Status::NotReset, "no episode running; reset first");
        };
        if self.envelope.episode_id != current {
            return self.refuse(
                Status::WrongEpisode,
                format_args!(
                    "step for episode {}, the actor's current episode is {current}",
                    self.envelope.episode_id
                ),
            );
        }
        let since = self.now.saturating_duration_since(machine.applied_at);
        let applied =
            match self
                .protection
                .check_at(values, machine.setting.as_deref(), Some(since))
            {
                Ok(applied) => applied,
                Err(refusal) => return self.refuse(refusal.status(), refusal),
            };
        let step = match machine.env.step(&applied) {
            Ok(step) => step,
            Err(EnvError::NotReset) => {
                return self.refuse(Status::NotReset, "the episode is over; reset first");
            }
            Err(e) => return self.refuse(Status::MachineFault, e),
        };
        if step.reward.len() > MAX_OBJECTIVES
            || step.observables.len() > MAX_OBSERVABLES
            || step.next_obs.len() != self.spec.obs_dim
        {
            return self.refuse(
                Status::MachineFault,
                "the simulator returned a step that does not fit",
            );
        }
        self.tally.moved(machine.setting.as_deref(), &applied);
        machine.setting = Some(applied);
        machine.applied_at = self.now;
        machine.obs = Some(step.next_obs.clone());
        let measured = [
            ("next_obs", step.next_obs.as_slice()),
            ("reward", step.reward.as_slice()),
            ("observables", step.observables.as_slice()),
            ("constraint", std::slice::from_ref(&step.constraint)),
        ];
        if let Some(refusal) = self.check_measured(machine, "", &measured) {
            return refusal;
        }
        if self.spec.constraint.holds(&step.observables) {
            machine
                .guard
                .record_safe(self.simulator.state_of(&step.next_obs));
        }
        let mut response = EnvResponse::answer(&self.envelope, Status::Ok);
        response.obs[..step.next_obs.len()].copy_from_slice(&step.next_obs);
        response.obs_len = step.next_obs.len() as u32;
        response.reward[..step.reward.len()].copy_from_slice(&step.reward);
        response.reward_len = step.reward.len() as u32;
        response.observables[..step.observables.len()].copy_from_slice(&step.observables);
        response.observables_len = step.observables.len() as u32;
        response.constraint = step.constraint;
        response.terminated = u32::from(step.terminated);
        response.truncated = u32::from(step.truncated);
        response
    }

    /// Where the machine is and what it measures there; nothing moves.
    fn read(&self, machine: &Machine) -> EnvResponse {
        let Some(obs) = machine.obs.as_deref() else {
            return self.refuse(
                Status::NotReset,
                "nothing to read: this machine was never reset",
            );
        };
        let mut response = EnvResponse::answer(&self.envelope, Status::Ok);
        response.obs[..obs.len()].copy_from_slice(obs);
        response.obs_len = obs.len() as u32;
        if let Some((observables, constraint)) =
            self.simulator.measure_state(&self.simulator.state_of(obs))
        {
            response.observables[..observables.len()].copy_from_slice(&observables);
            response.observables_len = observables.len() as u32;
            response.constraint = constraint;
        }
        response
    }
}

/// A number that differs between server starts, so clients can tell a restarted server.
fn server_instance() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    actor_seed(nanos, u64::from(std::process::id()))
}

/// Run `env-server serve` until `shutdown` is set. With `None`, the process's SIGINT and
/// SIGTERM set it ([`Termination::install`]: call this from `main` before starting threads).
pub fn serve(args: &ServeArgs, shutdown: Option<&AtomicBool>) -> Result<(), ServeError> {
    let termination = match shutdown {
        Some(_) => None,
        None => Some(Termination::install()?),
    };
    let shutdown = shutdown.or(termination.as_ref().map(Termination::flag));
    let run = RunId::new(&args.run_id)?;
    let simulator = Simulator::new(&args.problem, args.table.as_deref(), args.objective)?;
    let config = ServiceConfig {
        seed: args.seed,
        action_tolerance: args.action_tolerance,
        max_step_change: args.max_step_change,
        max_change_per_s: args.max_change_per_s,
        energy_interlock: args.energy_interlock,
        watchdog: args.watchdog_ms.map(Duration::from_millis),
        max_actors: args.max_actors,
    };
    let mut service = EnvService::new(simulator, config, server_instance())?;
    // A path that cannot be written is bad input now, not a lost record at the end.
    if let Some(path) = &args.stats_file {
        write_record(path, &service.record())?;
    }
    let names = EnvServiceNames::new(&run, &args.problem)?;
    let served = serve_on(&run, &names, &mut service, shutdown);
    // Every port and the node are gone now: clean the run's leftovers if we were its last
    // process (actors and the learner do the same when they leave).
    match run.release() {
        Ok(0) => info!(run = %run, "last process of the run: its shared memory is removed"),
        Ok(alive) => debug!(run = %run, alive, "other processes of the run are still alive"),
        Err(e) => warn!(run = %run, "cleaning up the run: {e}"),
    }
    // Written however serving ended: the record of what was applied matters most after a
    // failure.
    if let Some(path) = &args.stats_file {
        write_record(path, &service.record())?;
    }
    let reason = served?;
    info!(reason, "env-server stopped");
    log_summary(&service.status(Instant::now()));
    Ok(())
}

/// Write `record` to `path` as one JSON object, atomically (a reader never sees half).
fn write_record(path: &std::path::Path, record: &ServeRecord) -> Result<(), ServeError> {
    let failed = |e: &dyn std::fmt::Display| {
        ServeError::BadOption(format!("--stats-file {}: {e}", path.display()))
    };
    let text = serde_json::to_string_pretty(record).map_err(|e| failed(&e))?;
    let partial = path.with_extension("json.partial");
    std::fs::write(&partial, text + "\n").map_err(|e| failed(&e))?;
    std::fs::rename(&partial, path).map_err(|e| failed(&e))
}

/// Serve until a signal or `shutdown`; returns why it stopped. The iceoryx2 node and ports
/// live only in here, so they are dropped when it returns.
fn serve_on(
    run: &RunId,
    names: &EnvServiceNames,
    service: &mut EnvService,
    shutdown: Option<&AtomicBool>,
) -> Result<&'static str, ServeError> {
    let spec_msg: EnvSpecMsg = service.spec().encode()?;
    let node = run.create_node(NodeBuilder::new()).map_err(|e| match e {
        ProtoError::Node { reason, .. } => ServeError::Ipc {
            during: "creating the node".into(),
            reason,
        },
        other => other.into(),
    })?;
    let ports = Ports::open(&node, run, names, &service.spec().problem)?;
    ports
        .spec_publisher
        .send_copy(spec_msg)
        .map_err(|e| ipc("publishing the spec", e))?;
    log_serving(run, names, service.spec());

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| ipc("creating the wait set", e))?;
    let _guard = waitset
        .attach_notification(&ports.request_ready)
        .map_err(|e| ipc("attaching the request listener", e))?;
    let tick = tick(service.config.watchdog);
    let mut reports = Reports::new(service);
    loop {
        wait_for_requests(&waitset, &ports.request_ready, tick);
        if shutdown.is_some_and(|s| s.load(Ordering::Relaxed)) {
            return Ok("termination requested");
        }
        ports.answer_requests(service);
        let now = Instant::now();
        service.watchdog(now);
        ports.update_connections();
        reports.publish(&ports.status_publisher, service, now);
    }
}

/// The step service's factory: what tells whether a client's node is still alive.
type StepService = lcrl_proto::iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    EnvRequest,
    (),
    EnvResponse,
    (),
>;
type StepServer =
    lcrl_proto::iceoryx2::port::server::Server<ipc::Service, EnvRequest, (), EnvResponse, ()>;
type Publisher<T> = lcrl_proto::iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>;
type Listener = lcrl_proto::iceoryx2::port::listener::Listener<ipc::Service>;
type Notifier = lcrl_proto::iceoryx2::port::notifier::Notifier<ipc::Service>;

/// The env-server's iceoryx2 ports. The fields are in reverse order of creation: a struct
/// drops its fields in declaration order, so the last port opened is the first closed.
struct Ports {
    response_ready: Notifier,
    request_ready: Listener,
    status_publisher: Publisher<EnvStatusMsg>,
    spec_publisher: Publisher<EnvSpecMsg>,
    server: StepServer,
    step: StepService,
}

impl Ports {
    /// Open (or create) the run's services of `problem` and this server's ports on them.
    /// open_or_create: actors that outlived a killed server still hold these services open;
    /// the new server joins them, and the dead server's ports were cleaned with its node.
    fn open(
        node: &Node<ipc::Service>,
        run: &RunId,
        names: &EnvServiceNames,
        problem: &str,
    ) -> Result<Self, ServeError> {
        let step = node
            .service_builder(&service_name(&names.step)?)
            .request_response::<EnvRequest, EnvResponse>()
            .max_servers(1)
            .max_clients(MAX_CLIENTS)
            .max_nodes(MAX_CLIENTS + 2)
            .max_active_requests_per_client(4)
            .max_response_buffer_size(4)
            .open_or_create()
            .map_err(|e| ipc(format!("creating {}", names.step), e))?;
        let server = step.server_builder().create().map_err(|e| match e {
            ServerCreateError::ExceedsMaxSupportedServers => ServeError::AlreadyServed {
                problem: problem.to_string(),
                run: run.to_string(),
            },
            e => ipc("creating the step server", e),
        })?;
        let spec_publisher = latest_publisher(node, &names.spec, "spec")?;
        let status_publisher = latest_publisher(node, &names.status, "status")?;
        let request_ready = event(node, &names.request_ready)?
            .listener_builder()
            .create()
            .map_err(|e| ipc("creating the request listener", e))?;
        let response_ready = event(node, &names.response_ready)?
            .notifier_builder()
            .create()
            .map_err(|e| ipc("creating the response notifier", e))?;
        Ok(Self {
            response_ready,
            request_ready,
            status_publisher,
            spec_publisher,
            server,
            step,
        })
    }

    /// Answer every request waiting, then wake the clients that wait on `response-ready`.
    fn answer_requests(&self, service: &mut EnvService) {
        let mut answered = false;
        loop {
            match self.server.receive() {
                Ok(Some(active)) => {
                    let request = active.payload();
                    let origin = Origin::of(active.origin().value(), request);
                    let response =
                        service.handle_from(request, origin, Instant::now(), &mut |node| {
                            lcrl_proto::client::node_alive(&self.step, node)
                        });
                    if let Err(e) = active.send_copy(response) {
                        // The client went away after asking: nothing to tell it.
                        debug!(
                            actor = response.envelope.actor_id,
                            "response not delivered: {e:?}"
                        );
                    }
                    answered = true;
                }
                Ok(None) => break,
                Err(e) => {
                    warn!("receiving requests: {e:?}");
                    break;
                }
            }
        }
        if answered {
            let _ = self.response_ready.notify();
        }
    }

    /// Late joiners get the spec from history only when the publisher updates its
    /// connections (or sends), so this runs every tick.
    fn update_connections(&self) {
        let _ = self.spec_publisher.update_connections();
        let _ = self.status_publisher.update_connections();
    }
}

/// A publisher of service `name` whose subscribers get its latest sample on joining
/// (history 1); `what` names it in errors.
fn latest_publisher<T>(
    node: &Node<ipc::Service>,
    name: &str,
    what: &str,
) -> Result<Publisher<T>, ServeError>
where
    T: std::fmt::Debug + ZeroCopySend + IceoryxSend,
{
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .max_publishers(1)
        .max_subscribers(MAX_CLIENTS)
        .max_nodes(MAX_CLIENTS + 2)
        .open_or_create()
        .map_err(|e| ipc(format!("creating {name}"), e))?
        .publisher_builder()
        .create()
        .map_err(|e| ipc(format!("creating the {what} publisher"), e))
}

/// The event service `name`, on which clients and the server wake each other.
fn event(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<lcrl_proto::iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, ServeError>
{
    node.service_builder(&service_name(name)?)
        .event()
        .max_listeners(MAX_CLIENTS)
        .max_notifiers(MAX_CLIENTS)
        .max_nodes(MAX_CLIENTS + 2)
        .open_or_create()
        .map_err(|e| ipc(format!("creating {name}"), e))
}

fn log_serving(run: &RunId, names: &EnvServiceNames, spec: &SpecInfo) {
    info!(
        run = %run,
        problem = %spec.problem,
        objective = %spec.objective,
        obs_dim = spec.obs_dim,
        action_dim = spec.action_dim,
        max_step_change = ?spec.protection.max_step_change,
        watchdog = ?spec.protection.watchdog,
        service = %names.step,
        "env-server serving"
    );
}

/// The server loop's longest sleep: [`TICK`], and under a watchdog a quarter of its silence
/// (at least 1 ms) when that is shorter, so a silent actor's machine is restored on time.
fn tick(watchdog: Option<Duration>) -> Duration {
    watchdog.map_or(TICK, |w| TICK.min(w / 4).max(Duration::from_millis(1)))
}

/// Sleep until a client notifies `request-ready`, a signal arrives, or `tick` has passed.
fn wait_for_requests(waitset: &WaitSet<ipc::Service>, request_ready: &Listener, tick: Duration) {
    let woke = waitset.wait_and_process_once_with_timeout(
        |_| {
            // Drain, or the wait set reports the same notification again at once.
            let _ = request_ready.try_wait(|_| {});
            CallbackProgression::Continue
        },
        tick,
    );
    match woke {
        // Any signal cuts the wait short (SIGCONT after the server was stopped, for
        // one); only the termination flag ends the server loop, since SIGINT and SIGTERM
        // are taken over by it.
        Ok(_) => {}
        Err(e) => {
            error!("wait set: {e:?}");
            std::thread::sleep(tick);
        }
    }
}

/// A summary of the counters is logged at most this often, and only when they changed.
const SUMMARY_PERIOD: Duration = Duration::from_secs(10);

/// What the server tells about its counters: the status service and the log's summary.
struct Reports {
    /// The status last published, and when.
    published: Option<(StatusInfo, Instant)>,
    /// When the summary was last logged, and the counters it logged.
    summarised: (Instant, StatusInfo),
}

impl Reports {
    fn new(service: &EnvService) -> Self {
        Self {
            published: None,
            summarised: (Instant::now(), service.counters.clone()),
        }
    }

    /// Publish the status when it changed or [`STATUS_PERIOD`] has passed (uptime moves);
    /// log the summary when due.
    fn publish(&mut self, publisher: &Publisher<EnvStatusMsg>, service: &EnvService, now: Instant) {
        let status = service.status(now);
        let due = match &self.published {
            None => true,
            Some((prev, at)) => {
                let changed = prev.responses != status.responses
                    || prev.watchdog_restores != status.watchdog_restores;
                changed || now.saturating_duration_since(*at) >= STATUS_PERIOD
            }
        };
        if due {
            match publisher.send_copy(status.encode()) {
                Ok(_) => self.published = Some((status.clone(), now)),
                Err(e) => warn!("publishing the status: {e:?}"),
            }
        }
        if now.saturating_duration_since(self.summarised.0) >= SUMMARY_PERIOD
            && self.summarised.1 != service.counters
        {
            log_summary(&status);
            self.summarised = (now, service.counters.clone());
        }
    }
}

fn log_summary(status: &StatusInfo) {
    let refusals: Vec<String> = Status::ALL
        .iter()
        .filter(|s| **s != Status::Ok && status.count(**s) > 0)
        .map(|s| format!("{s}={}", status.count(*s)))
        .collect();
    info!(
        steps = status.steps_served,
        resets = status.resets_served,
        actors = status.actors,
        watchdog_restores = status.watchdog_restores,
        refusals = status.refusals(),
        "served; refusals by kind: [{}]",
        refusals.join(", ")
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn service(problem: &str, config: ServiceConfig) -> EnvService {
        EnvService::new(Simulator::new(problem, None, None).unwrap(), config, 7).unwrap()
    }

    struct Actor {
        id: u64,
        episode: u64,
        sequence: u64,
    }

    impl Actor {
        fn new(id: u64) -> Self {
            Self {
                id,
                episode: 0,
                sequence: 0,
            }
        }
        fn envelope(&mut self, kind: RequestKind) -> Envelope {
            self.sequence += 1;
            if matches!(kind, RequestKind::Reset | RequestKind::ResetTo) {
                self.episode += 1;
            }
            Envelope::request(kind, self.id, self.episode, self.sequence)
        }
        fn reset(&mut self, s: &mut EnvService, seed: Option<u64>) -> EnvResponse {
            let mut r = EnvRequest::new(self.envelope(RequestKind::Reset));
            if let Some(seed) = seed {
                r.seed = seed;
                r.has_seed = 1;
            }
            s.handle(&r, Instant::now())
        }
        fn reset_to(&mut self, s: &mut EnvService, state: &[f64]) -> EnvResponse {
            let r = EnvRequest::with_values(self.envelope(RequestKind::ResetTo), state).unwrap();
            s.handle(&r, Instant::now())
        }
        fn read(&mut self, s: &mut EnvService) -> EnvResponse {
            s.handle(
                &EnvRequest::new(self.envelope(RequestKind::Read)),
                Instant::now(),
            )
        }
        fn reset_to_at(&mut self, s: &mut EnvService, state: &[f64], now: Instant) -> EnvResponse {
            let r = EnvRequest::with_values(self.envelope(RequestKind::ResetTo), state).unwrap();
            s.handle(&r, now)
        }
        /// A request of `kind` from `origin`, with the nodes for which `alive` is true alive.
        fn from(
            &mut self,
            s: &mut EnvService,
            kind: RequestKind,
            values: &[f64],
            origin: Origin,
            alive: &[u128],
        ) -> EnvResponse {
            let r = EnvRequest::with_values(self.envelope(kind), values).unwrap();
            s.handle_from(&r, origin, Instant::now(), &mut |n| alive.contains(&n))
        }
        fn step_at(&mut self, s: &mut EnvService, action: &[f64], now: Instant) -> EnvResponse {
            let r = EnvRequest::with_values(self.envelope(RequestKind::Step), action).unwrap();
            s.handle(&r, now)
        }
        fn step(&mut self, s: &mut EnvService, action: &[f64]) -> EnvResponse {
            self.step_at(s, action, Instant::now())
        }
    }

    fn status(r: &EnvResponse) -> Status {
        Status::from_code(r.status).unwrap()
    }

    #[test]
    fn reset_and_step_match_the_simulator_run_directly() {
        let mut s = service("8d", ServiceConfig::default());
        let mut a = Actor::new(1);
        let r = a.reset(&mut s, Some(11));
        assert_eq!(status(&r), Status::Ok);
        let obs = &r.obs[..r.obs_len as usize];
        let mut env = Simulator::new("8d", None, None)
            .unwrap()
            .make_env(0)
            .unwrap();
        assert_eq!(obs, env.reset(Some(11)).unwrap().as_slice());
        let action = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7, -0.8];
        let r = a.step(&mut s, &action);
        assert_eq!(
            status(&r),
            Status::Ok,
            "{}",
            lcrl_proto::layout::read_text(&r.message)
        );
        let direct = env.step(&action).unwrap();
        assert_eq!(&r.obs[..r.obs_len as usize], direct.next_obs.as_slice());
        assert_eq!(&r.reward[..r.reward_len as usize], direct.reward.as_slice());
        assert_eq!(
            &r.observables[..r.observables_len as usize],
            direct.observables.as_slice()
        );
        assert_eq!(r.constraint, direct.constraint);
        assert_eq!(r.terminated, 1);
        assert_eq!((r.envelope.actor_id, r.envelope.sequence), (1, 2));
        let st = s.status(Instant::now());
        assert_eq!((st.steps_served, st.resets_served, st.actors), (1, 1, 1));
    }

    #[test]
    fn actors_have_separate_machines() {
        let mut s = service("pendulum", ServiceConfig::default());
        let (mut a, mut b) = (Actor::new(1), Actor::new(2));
        a.reset_to(&mut s, &[0.5, 0.0]);
        b.reset_to(&mut s, &[-1.0, 0.5]);
        let ra = a.step(&mut s, &[0.0]);
        let rb = b.step(&mut s, &[0.0]);
        let mut env = Simulator::new("pendulum", None, None)
            .unwrap()
            .make_env(0)
            .unwrap();
        env.reset_to(&[0.5, 0.0]).unwrap();
        assert_eq!(&ra.obs[..3], env.step(&[0.0]).unwrap().next_obs.as_slice());
        env.reset_to(&[-1.0, 0.5]).unwrap();
        assert_eq!(&rb.obs[..3], env.step(&[0.0]).unwrap().next_obs.as_slice());
    }

    #[test]
    fn every_refusal_gets_its_status_a_message_and_a_count_and_changes_nothing() {
        let mut s = service("8d", ServiceConfig::default());
        let mut a = Actor::new(5);
        assert_eq!(status(&a.step(&mut s, &[0.0; 8])), Status::NotReset);
        a.reset_to(&mut s, &[0.25; 8]);
        let cases: Vec<(Vec<f64>, Status)> = vec![
            (vec![0.0; 7], Status::WrongDimension),
            (vec![f64::NAN; 8], Status::NonFiniteAction),
            (
                [vec![f64::INFINITY], vec![0.0; 7]].concat(),
                Status::NonFiniteAction,
            ),
            (
                [vec![0.0; 7], vec![f64::NEG_INFINITY]].concat(),
                Status::NonFiniteAction,
            ),
            (
                [vec![1e300], vec![0.0; 7]].concat(),
                Status::OutOfRangeAction,
            ),
            (
                [vec![0.0; 7], vec![-1.5]].concat(),
                Status::OutOfRangeAction,
            ),
        ];
        for (action, expected) in &cases {
            let r = a.step(&mut s, action);
            assert_eq!(status(&r), *expected, "{action:?}");
            let text = lcrl_proto::layout::read_text(&r.message);
            assert!(text.starts_with("env-server 8d:"), "{text}");
        }
        let wrong_dim = lcrl_proto::layout::read_text(&a.step(&mut s, &[0.0; 9]).message);
        assert!(
            wrong_dim.contains('9') && wrong_dim.contains('8'),
            "{wrong_dim}"
        );
        // Nothing was applied: the machine still sits where reset_to put it, so a step
        // from there with the same action as a direct simulator gives the same result.
        let st = s.status(Instant::now());
        assert_eq!(st.steps_served, 0);
        assert_eq!(st.count(Status::NonFiniteAction), 3);
        assert_eq!(st.count(Status::OutOfRangeAction), 2);
        assert_eq!(st.count(Status::WrongDimension), 2);
        assert_eq!(st.count(Status::NotReset), 1);
        // Version mismatch names both versions.
        let mut e = a.envelope(RequestKind::Step);
        e.protocol_version = PROTOCOL_VERSION + 1;
        let r = s.handle(
            &EnvRequest::with_values(e, &[0.0; 8]).unwrap(),
            Instant::now(),
        );
        assert_eq!(status(&r), Status::VersionMismatch);
        let text = lcrl_proto::layout::read_text(&r.message);
        assert!(
            text.contains(&format!("v{PROTOCOL_VERSION}"))
                && text.contains(&format!("v{}", PROTOCOL_VERSION + 1))
        );
        assert_eq!(r.envelope.protocol_version, PROTOCOL_VERSION);
        // Unknown kind, malformed length.
        let mut e = a.envelope(RequestKind::Step);
        e.kind = 77;
        assert_eq!(
            status(&s.handle(&EnvRequest::new(e), Instant::now())),
            Status::UnknownRequest
        );
        let mut bad = EnvRequest::new(a.envelope(RequestKind::Step));
        bad.len = u32::MAX;
        assert_eq!(
            status(&s.handle(&bad, Instant::now())),
            Status::WrongDimension
        );
    }

    #[test]
    fn stale_episodes_and_sequences_are_refused() {
        let mut s = service("8d", ServiceConfig::default());
        let mut a = Actor::new(1);
        a.reset(&mut s, None);
        let mut e = a.envelope(RequestKind::Step);
        e.episode_id -= 1;
        let r = s.handle(
            &EnvRequest::with_values(e, &[0.0; 8]).unwrap(),
            Instant::now(),
        );
        assert_eq!(status(&r), Status::WrongEpisode);
        let ok = a.step(&mut s, &[0.0; 8]);
        assert_eq!(status(&ok), Status::Ok);
        let mut replay = a.envelope(RequestKind::Step);
        replay.sequence = ok.envelope.sequence;
        let r = s.handle(
            &EnvRequest::with_values(replay, &[0.0; 8]).unwrap(),
            Instant::now(),
        );
        assert_eq!(status(&r), Status::OutOfOrder);
        assert_eq!(s.status(Instant::now()).steps_served, 1);
    }

    #[test]
    fn change_limit_is_relative_to_the_gradients_now_set() {
        let mut s = service(
            "8d",
            ServiceConfig {
                max_step_change: Some(0.1),
                ..ServiceConfig::default()
            },
        );
        let mut a = Actor::new(1);
        place(&mut s, 1, &[0.5; 8], Instant::now());
        assert_eq!(status(&a.reset_to(&mut s, &[0.5; 8])), Status::Ok);
        let far = [0.5, 0.5, 0.5, 0.75, 0.5, 0.5, 0.5, 0.5];
        let r = a.step(&mut s, &far);
        assert_eq!(status(&r), Status::ChangeLimited);
        assert!(lcrl_proto::layout::read_text(&r.message).contains("action[3]"));
        let near = [0.55; 8];
        assert_eq!(status(&a.step(&mut s, &near)), Status::Ok);
        // The reference moved with the applied step: 0.55 + 0.09 passes, 0.55 - 0.2 does not.
        assert_eq!(status(&a.step(&mut s, &[0.64; 8])), Status::Ok);
        assert_eq!(status(&a.step(&mut s, &[0.44; 8])), Status::ChangeLimited);
    }

    /// Put actor `id`'s machine at `state`, as if earlier moves had brought it there (a
    /// protected machine starts at its operating setting, far from most test states).
    fn place(s: &mut EnvService, id: u64, state: &[f64], now: Instant) {
        let mut probe = Actor::new(id);
        assert_eq!(status(&probe.read(s)), Status::Ok);
        let machine = s.machines.get_mut(&id).unwrap();
        put_back(machine, &s.simulator, state, now).unwrap();
        machine.last_sequence = 0;
    }

    /// Energy of configuration `a` on 8d, from the simulator directly.
    fn energy_8d(a: &[f64]) -> f64 {
        let mut env = Simulator::new("8d", None, None)
            .unwrap()
            .make_env(0)
            .unwrap();
        env.reset_to(a).unwrap();
        env.step(a).unwrap().observables[0]
    }

    #[test]
    fn watchdog_restores_the_last_safe_settings_and_voids_the_episode() {
        let silence = Duration::from_millis(50);
        let config = ServiceConfig {
            watchdog: Some(silence),
            ..ServiceConfig::default()
        };
        let mut s = service("8d", config);
        let band = s.spec().constraint;
        let in_band = |a: &[f64]| (band.lower..=band.upper).contains(&energy_8d(a));
        let (start, safe, unsafe_) = ([0.3; 8], [0.0; 8], [1.0; 8]);
        assert!(
            in_band(&safe) && !in_band(&unsafe_),
            "test premise: mid gradients in band, all-max above"
        );

        let mut a = Actor::new(9);
        let t0 = Instant::now();
        a.reset_to(&mut s, &start);
        assert_eq!(status(&a.step_at(&mut s, &safe, t0)), Status::Ok);
        assert_eq!(status(&a.step_at(&mut s, &unsafe_, t0)), Status::Ok);
        assert_eq!(s.watchdog(t0 + silence / 2), 0, "not silent long enough");
        assert_eq!(s.watchdog(t0 + silence), 1);
        assert_eq!(s.watchdog(t0 + silence * 3), 0, "once per silence");
        assert_eq!(s.status(Instant::now()).watchdog_restores, 1);
        // Back at the last in-band step's gradients, not at the unsafe ones nor the start.
        assert_eq!(s.machines[&9].setting.as_deref(), Some(&safe[..]));
        assert_eq!(status(&a.step(&mut s, &safe)), Status::WatchdogRestored);
        assert_eq!(s.status(Instant::now()).count(Status::WatchdogRestored), 1);
        // A reset starts a new episode that serves again.
        assert_eq!(status(&a.reset(&mut s, None)), Status::Ok);
        assert_eq!(status(&a.step(&mut s, &safe)), Status::Ok);
    }

    #[test]
    fn watchdog_falls_back_to_an_in_band_start_never_to_an_out_of_band_one() {
        let silence = Duration::from_millis(50);
        let mut s = service(
            "8d",
            ServiceConfig {
                watchdog: Some(silence),
                ..ServiceConfig::default()
            },
        );
        let band = s.spec().constraint;
        let (start, outside) = ([0.0; 8], [-0.2; 8]);
        assert!(band.lower <= energy_8d(&start) && energy_8d(&start) <= band.upper);
        assert!(energy_8d(&outside) < band.lower, "test premise");
        let mut a = Actor::new(4);
        let t0 = Instant::now();
        a.reset_to(&mut s, &start);
        assert_eq!(status(&a.step_at(&mut s, &[1.0; 8], t0)), Status::Ok);
        assert_eq!(s.watchdog(t0 + silence), 1);
        assert_eq!(s.machines[&4].setting.as_deref(), Some(&start[..]));
        // A reset target is not safe for being one: out of band, it is never restored to.
        let mut c = Actor::new(6);
        c.reset_to(&mut s, &outside);
        assert_eq!(status(&c.step_at(&mut s, &[1.0; 8], t0)), Status::Ok);
        assert_eq!(s.watchdog(t0 + silence), 0);
        assert_eq!(s.machines[&6].setting.as_deref(), Some(&[1.0; 8][..]));
        // A silent actor that never reset has nothing to restore.
        let mut b = Actor::new(5);
        assert_eq!(status(&b.step_at(&mut s, &[0.0; 8], t0)), Status::NotReset);
        assert_eq!(s.watchdog(t0 + silence * 2), 0);
    }

    #[test]
    fn too_many_actors_are_refused_until_one_is_idle() {
        let mut s = service(
            "8d",
            ServiceConfig {
                max_actors: 2,
                ..ServiceConfig::default()
            },
        );
        for id in 0..2 {
            assert_eq!(status(&Actor::new(id).reset(&mut s, None)), Status::Ok);
        }
        assert_eq!(
            status(&Actor::new(2).reset(&mut s, None)),
            Status::TooManyActors
        );
        let later = Instant::now() + ACTOR_IDLE_EVICTION;
        let mut c = Actor::new(2);
        let r = s.handle(&EnvRequest::new(c.envelope(RequestKind::Reset)), later);
        assert_eq!(status(&r), Status::Ok);
        assert_eq!(s.status(later).actors, 2);
    }

    fn limited(config: ServiceConfig) -> EnvService {
        service("8d", config)
    }

    #[test]
    fn resets_obey_the_change_limit_and_are_refused_not_ramped() {
        let mut s = limited(ServiceConfig {
            max_step_change: Some(0.1),
            ..ServiceConfig::default()
        });
        let mut a = Actor::new(1);
        // A protected machine is in operation before any client: its first start is not
        // free, and it is where the machine stands.
        assert_eq!(status(&a.reset(&mut s, Some(3))), Status::ChangeLimited);
        let start = a.read(&mut s).obs[..8].to_vec();
        assert_eq!(s.machines[&1].setting.as_deref(), Some(&start[..]));
        assert_eq!(status(&a.reset_to(&mut s, &start)), Status::Ok);
        let far = a.reset_to(&mut s, &[1.0; 8]);
        assert_eq!(status(&far), Status::ChangeLimited, "{}", text(&far));
        assert!(text(&far).contains("reset_to"), "{}", text(&far));
        // A random start cannot be checked before it is applied.
        assert_eq!(status(&a.reset(&mut s, Some(4))), Status::ChangeLimited);
        // Nothing applied: the machine is still at the first start.
        assert_eq!(s.machines[&1].setting.as_deref(), Some(&start[..]));
        let near: Vec<f64> = start.iter().map(|x| (x + 0.05).min(1.0)).collect();
        assert_eq!(status(&a.reset_to(&mut s, &near)), Status::Ok);
        assert_eq!(s.machines[&1].setting.as_deref(), Some(&near[..]));
        // Pendulum resets leave no setting: nothing to limit.
        let mut p = service(
            "pendulum",
            ServiceConfig {
                max_step_change: Some(0.1),
                ..ServiceConfig::default()
            },
        );
        let mut b = Actor::new(2);
        assert_eq!(status(&b.reset(&mut p, None)), Status::Ok);
        assert_eq!(status(&b.step(&mut p, &[0.05])), Status::Ok);
        assert_eq!(status(&b.reset(&mut p, None)), Status::Ok);
    }

    /// The energy the machine of `id` stands at now, from the simulator directly.
    fn energy_now(s: &EnvService, id: u64) -> f64 {
        energy_8d(s.machines[&id].setting.as_deref().unwrap())
    }

    #[test]
    fn a_new_actor_id_gets_no_free_jump_on_a_protected_machine() {
        let mut s = limited(ServiceConfig {
            max_step_change: Some(0.05),
            max_actors: 1,
            ..ServiceConfig::default()
        });
        let band = s.spec().constraint;
        let mut first = Actor::new(1);
        let operating = first.read(&mut s).obs[..8].to_vec();
        assert!(band.lower <= energy_now(&s, 1) && energy_now(&s, 1) <= band.upper);
        // A new id's first reset_to is a move from where the machine stands.
        let jump = first.reset_to(&mut s, &[0.6; 8]);
        assert_eq!(status(&jump), Status::ChangeLimited, "{}", text(&jump));
        // A new id after the idle one is evicted: the same, not a free 1.8 jump.
        let later = Instant::now() + ACTOR_IDLE_EVICTION;
        let mut other = Actor::new(7);
        let r = other.reset_to_at(&mut s, &[-0.9; 8], later);
        assert_eq!(status(&r), Status::ChangeLimited, "{}", text(&r));
        assert_eq!(s.machines[&7].setting.as_deref(), Some(&operating[..]));
        // Every id's machine starts at the same operating setting.
        assert_eq!(other.read(&mut s).obs[..8], operating[..]);
    }

    #[test]
    fn resets_cannot_walk_the_machine_past_the_energy_interlock() {
        let mut s = limited(ServiceConfig {
            max_step_change: Some(0.1),
            energy_interlock: Some(0.0),
            ..ServiceConfig::default()
        });
        let band = s.spec().constraint;
        let mut a = Actor::new(1);
        let mut target = a.read(&mut s).obs[..8].to_vec();
        assert_eq!(status(&a.reset_to(&mut s, &target)), Status::Ok);
        let mut faults = 0;
        for _ in 0..12 {
            let in_band_before = s.machines[&1].setting.clone().unwrap();
            target.iter_mut().for_each(|x| *x = (*x + 0.09).min(1.0));
            let r = a.reset_to(&mut s, &target);
            let energy = energy_now(&s, 1);
            // Whatever the answer, the machine is never left outside the band.
            assert!(
                band.lower <= energy && energy <= band.upper,
                "{energy} MeV after {:?}: {}",
                status(&r),
                text(&r)
            );
            if status(&r) == Status::InterlockTripped {
                faults += 1;
                assert!(text(&r).contains("interlock"), "{}", text(&r));
                // Back at the last measured in-band setting, not at a reset target.
                assert_eq!(s.machines[&1].setting.as_ref(), Some(&in_band_before));
                target = in_band_before;
            }
        }
        assert!(faults > 0, "the walk never reached the interlock");
        assert_eq!(s.record().interlock_trips, faults);
        assert!(s.record().max_step_change_applied <= 0.1);
    }

    #[test]
    fn a_read_moves_nothing_and_measures_what_a_step_would() {
        let mut s = limited(ServiceConfig::default());
        let mut a = Actor::new(1);
        assert_eq!(
            status(&a.read(&mut s)),
            Status::NotReset,
            "nothing to read yet"
        );
        let start = [0.2; 8];
        a.reset_to(&mut s, &start);
        let read = a.read(&mut s);
        assert_eq!(status(&read), Status::Ok);
        assert_eq!(read.obs[..8], start[..]);
        let stepped = a.step(&mut s, &start);
        assert_eq!(status(&stepped), Status::Ok, "the read kept the episode");
        assert_eq!(read.observables[..3], stepped.observables[..3]);
        assert_eq!(read.constraint, stepped.constraint);
        let counts = s.status(Instant::now());
        assert_eq!((counts.resets_served, counts.steps_served), (1, 1));
    }

    fn text(r: &EnvResponse) -> String {
        lcrl_proto::layout::read_text(&r.message)
    }

    #[test]
    fn rate_limit_counts_from_when_the_current_setting_was_applied() {
        let mut s = limited(ServiceConfig {
            max_change_per_s: Some(1.0),
            ..ServiceConfig::default()
        });
        let mut a = Actor::new(1);
        let t0 = Instant::now();
        place(&mut s, 1, &[-1.0; 8], t0);
        assert_eq!(status(&a.reset_to_at(&mut s, &[-1.0; 8], t0)), Status::Ok);
        // 0.1 needs 100 ms at 1 per second.
        let ms = |m| t0 + Duration::from_millis(m);
        let r = a.step_at(&mut s, &[-0.9; 8], ms(50));
        assert_eq!(status(&r), Status::ChangeLimited, "{}", text(&r));
        assert!(text(&r).contains("per second"), "{}", text(&r));
        // The refusal moved nothing, and the reference time stays the reset's.
        assert_eq!(status(&a.step_at(&mut s, &[-0.9; 8], ms(101))), Status::Ok);
        // −1 → 1 in 21 steps within 109 ms (the review's run): refused after the first.
        let mut accepted = 0;
        for i in 1..=20 {
            let to = -0.9 + 0.1 * i as f64;
            if status(&a.step_at(&mut s, &[to.min(1.0); 8], ms(101 + 5 * i))) == Status::Ok {
                accepted += 1;
            }
        }
        assert_eq!(accepted, 0);
        // A reset_to is a move like any other.
        let r = a.reset_to_at(&mut s, &[1.0; 8], ms(300));
        assert_eq!(status(&r), Status::ChangeLimited, "{}", text(&r));
        assert_eq!(
            status(&a.reset_to_at(&mut s, &[-0.6; 8], ms(600))),
            Status::Ok
        );
    }

    #[test]
    fn energy_interlock_faults_a_step_out_of_band_and_restores_the_last_safe_settings() {
        let (safe, unsafe_) = ([0.0; 8], [1.0; 8]);
        let mut s = limited(ServiceConfig {
            energy_interlock: Some(0.5),
            ..ServiceConfig::default()
        });
        let band = s.spec().constraint;
        assert!(
            energy_8d(&unsafe_) > band.upper + 0.5,
            "test premise: all-max gradients above the band and its margin"
        );
        let mut a = Actor::new(3);
        a.reset_to(&mut s, &safe);
        assert_eq!(status(&a.step(&mut s, &safe)), Status::Ok);
        let r = a.step(&mut s, &unsafe_);
        assert_eq!(status(&r), Status::InterlockTripped, "{}", text(&r));
        assert!(
            text(&r).contains("interlock") && text(&r).contains("restored"),
            "{}",
            text(&r)
        );
        assert_eq!(s.machines[&3].setting.as_deref(), Some(&safe[..]));
        // The episode is over; a reset serves again.
        assert_eq!(status(&a.step(&mut s, &safe)), Status::NotReset);
        assert_eq!(status(&a.reset(&mut s, None)), Status::Ok);
        assert_eq!(s.status(Instant::now()).count(Status::InterlockTripped), 1);
        assert_eq!(s.record().interlock_trips, 1);
        // Margins that cannot be enforced are refused.
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            let config = ServiceConfig {
                energy_interlock: Some(bad),
                ..ServiceConfig::default()
            };
            assert!(EnvService::new(Simulator::new("8d", None, None).unwrap(), config, 1).is_err());
        }
        // So is one that could never trip: the band widened by it holds every energy the
        // machine reaches. Just short of that, it is served.
        let sim = Simulator::new("8d", None, None).unwrap();
        let (reach_low, reach_high) = sim.energy_range().unwrap();
        let band = sim.spec().constraint;
        let covering = (band.lower - reach_low).max(reach_high - band.upper);
        for (margin, served) in [(1e308, false), (covering, false), (0.99 * covering, true)] {
            let config = ServiceConfig {
                energy_interlock: Some(margin),
                ..ServiceConfig::default()
            };
            let made = EnvService::new(sim.clone(), config, 1);
            assert_eq!(made.is_ok(), served, "margin {margin}");
            if let Err(e) = made {
                assert!(e.to_string().contains("could never trip"), "{e}");
            }
        }
    }

    /// An environment whose observables turn NaN from the `after`-th step on.
    struct BrokenSensor {
        inner: Box<dyn Env>,
        steps: usize,
        after: usize,
    }

    impl Env for BrokenSensor {
        fn spec(&self) -> &lcrl_physics::EnvSpec {
            self.inner.spec()
        }
        fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
            self.inner.reset(seed)
        }
        fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>, EnvError> {
            self.inner.reset_to(state)
        }
        fn step(&mut self, action: &[f64]) -> Result<lcrl_physics::Step, EnvError> {
            let mut step = self.inner.step(action)?;
            self.steps += 1;
            if self.steps >= self.after {
                step.observables[0] = f64::NAN;
            }
            Ok(step)
        }
    }

    #[test]
    fn non_finite_observables_are_a_fault_and_the_last_safe_settings_come_back() {
        let mut s = service("8d", ServiceConfig::default());
        let mut a = Actor::new(4);
        a.reset_to(&mut s, &[0.3; 8]);
        let machine = s.machines.get_mut(&4).unwrap();
        let inner = std::mem::replace(
            &mut machine.env,
            Simulator::new("8d", None, None)
                .unwrap()
                .make_env(0)
                .unwrap(),
        );
        machine.env = Box::new(BrokenSensor {
            inner,
            steps: 0,
            after: 2,
        });
        let safe = [0.0; 8];
        assert_eq!(status(&a.step(&mut s, &safe)), Status::Ok);
        a.reset_to(&mut s, &[0.1; 8]);
        let r = a.step(&mut s, &[0.2; 8]);
        assert_eq!(status(&r), Status::MachineFault, "{}", text(&r));
        assert!(text(&r).contains("observables[0] = NaN"), "{}", text(&r));
        // Back at the last in-band step's setting: the episode's start is out of band.
        assert_eq!(s.machines[&4].setting.as_deref(), Some(&safe[..]));
        assert_eq!(s.status(Instant::now()).steps_served, 1);
    }

    #[test]
    fn an_actor_id_belongs_to_its_first_client_while_that_client_lives() {
        let mut s = service("8d", ServiceConfig::default());
        let first = Origin {
            client: 11,
            node: 101,
        };
        let second = Origin {
            client: 22,
            node: 202,
        };
        let (mut a, mut b) = (Actor::new(0), Actor::new(0));
        let alive = [101, 202];
        assert_eq!(
            status(&a.from(&mut s, RequestKind::ResetTo, &[0.3; 8], first, &alive)),
            Status::Ok
        );
        let r = b.from(&mut s, RequestKind::Reset, &[], second, &alive);
        assert_eq!(status(&r), Status::ActorInUse, "{}", text(&r));
        let r = b.from(&mut s, RequestKind::Step, &[0.0; 8], second, &alive);
        assert_eq!(status(&r), Status::ActorInUse);
        // The first client's episode was not touched.
        assert_eq!(s.machines[&0].setting.as_deref(), Some(&[0.3; 8][..]));
        assert_eq!(
            status(&a.from(&mut s, RequestKind::Step, &[0.2; 8], first, &alive)),
            Status::Ok
        );
        // Once the first client's node is gone, the id passes to the new client, which
        // must reset first.
        let gone = [202];
        assert_eq!(
            status(&b.from(&mut s, RequestKind::Step, &[0.0; 8], second, &gone)),
            Status::NotReset
        );
        assert_eq!(
            status(&b.from(&mut s, RequestKind::Reset, &[], second, &gone)),
            Status::Ok
        );
        // … and now it is the first client that is refused.
        let r = a.from(&mut s, RequestKind::Step, &[0.2; 8], first, &[101, 202]);
        assert_eq!(status(&r), Status::ActorInUse);
        // A client that gives no node id cannot be told alive: it keeps nothing.
        let anonymous = Origin {
            client: 33,
            node: 0,
        };
        let (mut c, mut d) = (Actor::new(7), Actor::new(7));
        assert_eq!(
            status(&c.from(&mut s, RequestKind::Reset, &[], anonymous, &[0, 404])),
            Status::Ok
        );
        let other = Origin {
            client: 44,
            node: 404,
        };
        let r = d.from(&mut s, RequestKind::Reset, &[], other, &[0, 404]);
        assert_eq!(status(&r), Status::Ok);
    }

    #[test]
    fn objectives_parse_by_name() {
        assert_eq!(parse_objective("vector"), Ok(Objective::Vector));
        assert!(parse_objective("speed").is_err());
    }
}
