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
use lcrl_proto::run::service_name;
use lcrl_proto::{
    Band, EnvRequest, EnvResponse, EnvServiceNames, EnvSpecMsg, EnvStatusMsg, Envelope,
    MAX_OBJECTIVES, MAX_OBSERVABLES, PROTOCOL_VERSION, ProtectionInfo, ProtoError, RequestKind,
    RunId, SpecInfo, Status, StatusInfo, Termination,
};
use tracing::{debug, error, info, warn};

use crate::protection::{DEFAULT_TOLERANCE, Protection, ProtectionError, SafeSettings};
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
    /// Refuse a step moving any action component further than this from its current setting.
    #[arg(long, allow_negative_numbers = true)]
    pub max_step_change: Option<f64>,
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
    pub watchdog: Option<Duration>,
    pub max_actors: usize,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            action_tolerance: DEFAULT_TOLERANCE,
            max_step_change: None,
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
    guard: SafeSettings,
    /// The watchdog restored the machine since the last reset: the episode is void.
    voided: bool,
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
}

/// A per-actor seed: the server's seed and the actor id mixed (splitmix64), so actors draw
/// different but reproducible start states.
fn actor_seed(seed: u64, actor_id: u64) -> u64 {
    let mut z = seed ^ actor_id.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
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
        )?;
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
            },
        };
        // Refuses a problem larger than MAX_DIM (and names that do not fit) now.
        spec.encode()?;
        let counters = StatusInfo {
            server_instance,
            ..StatusInfo::default()
        };
        Ok(Self {
            simulator,
            protection,
            config,
            spec,
            machines: HashMap::new(),
            counters,
            started: Instant::now(),
        })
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

    /// Answer one request. Never panics on any request content.
    pub fn handle(&mut self, request: &EnvRequest, now: Instant) -> EnvResponse {
        let response = self.answer(request, now);
        let status = Status::from_code(response.status).unwrap_or(Status::MachineFault);
        let count = {
            let slot = &mut self.counters.responses[status.code() as usize];
            *slot += 1;
            *slot
        };
        if status == Status::Ok {
            match RequestKind::from_code(request.envelope.kind) {
                Some(RequestKind::Step) => self.counters.steps_served += 1,
                Some(_) => self.counters.resets_served += 1,
                None => {}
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

    fn answer(&mut self, request: &EnvRequest, now: Instant) -> EnvResponse {
        let envelope = request.envelope;
        if envelope.protocol_version != PROTOCOL_VERSION {
            return self.refuse(
                &envelope,
                Status::VersionMismatch,
                format_args!(
                    "speaks lcrl protocol v{PROTOCOL_VERSION}, the request v{}",
                    envelope.protocol_version
                ),
            );
        }
        let Some(kind) = RequestKind::from_code(envelope.kind) else {
            return self.refuse(
                &envelope,
                Status::UnknownRequest,
                format_args!("unknown request kind {}", envelope.kind),
            );
        };
        let Some(values) = request.values() else {
            return self.refuse(
                &envelope,
                Status::WrongDimension,
                format_args!(
                    "request claims {} values, a request holds at most {}",
                    request.len,
                    request.values.len()
                ),
            );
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

        match kind {
            RequestKind::Reset | RequestKind::ResetTo => {
                let obs = if kind == RequestKind::Reset {
                    machine
                        .env
                        .reset((request.has_seed != 0).then_some(request.seed))
                } else {
                    if values.len() != simulator.state_dim() {
                        return refuse(
                            Status::WrongDimension,
                            format!(
                                "the state has {} components, this machine's has {}",
                                values.len(),
                                simulator.state_dim()
                            ),
                        );
                    }
                    match machine.env.reset_to(values) {
                        Ok(obs) => obs,
                        Err(e @ (EnvError::NonFinite { .. } | EnvError::OutOfRange { .. })) => {
                            return refuse(Status::InvalidState, format!("{e}; nothing applied"));
                        }
                        Err(e @ EnvError::WrongLength { .. }) => {
                            return refuse(Status::WrongDimension, e.to_string());
                        }
                        Err(e) => return refuse(Status::MachineFault, e.to_string()),
                    }
                };
                machine.episode = Some(envelope.episode_id);
                machine.voided = false;
                machine.setting = simulator.setting_after_reset(&obs);
                // The start of an episode is the operator's configuration: safe by definition.
                machine.guard.record_safe(simulator.state_of(&obs));
                let mut response = EnvResponse::answer(&envelope, Status::Ok);
                response.obs[..obs.len()].copy_from_slice(&obs);
                response.obs_len = obs.len() as u32;
                response
            }
            RequestKind::Step => {
                if machine.voided {
                    return refuse(
                        Status::WatchdogRestored,
                        "the watchdog returned this machine to its last safe settings after a silence; \
                         reset to start a new episode"
                            .to_string(),
                    );
                }
                let Some(current) = machine.episode else {
                    return refuse(
                        Status::NotReset,
                        "no episode running; reset first".to_string(),
                    );
                };
                if envelope.episode_id != current {
                    return refuse(
                        Status::WrongEpisode,
                        format!(
                            "step for episode {}, the actor's current episode is {current}",
                            envelope.episode_id
                        ),
                    );
                }
                let applied = match protection.check(values, machine.setting.as_deref()) {
                    Ok(applied) => applied,
                    Err(refusal) => return refuse(refusal.status(), refusal.to_string()),
                };
                let step = match machine.env.step(&applied) {
                    Ok(step) => step,
                    Err(EnvError::NotReset) => {
                        return refuse(
                            Status::NotReset,
                            "the episode is over; reset first".to_string(),
                        );
                    }
                    Err(e) => return refuse(Status::MachineFault, e.to_string()),
                };
                if step.reward.len() > MAX_OBJECTIVES
                    || step.observables.len() > MAX_OBSERVABLES
                    || step.next_obs.len() != spec.obs_dim
                {
                    return refuse(
                        Status::MachineFault,
                        "the simulator returned a step that does not fit".into(),
                    );
                }
                machine.setting = Some(applied);
                let band = spec.constraint;
                if step
                    .observables
                    .get(band.observable)
                    .is_some_and(|&o| o.is_finite() && o >= band.lower && o <= band.upper)
                {
                    machine
                        .guard
                        .record_safe(simulator.state_of(&step.next_obs));
                }
                let mut response = EnvResponse::answer(&envelope, Status::Ok);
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
        }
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
        self.machines.insert(
            actor,
            Machine {
                env,
                episode: None,
                last_sequence: 0,
                setting: None,
                guard: SafeSettings::new(now),
                voided: false,
            },
        );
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
            match machine.env.reset_to(&state) {
                Ok(obs) => {
                    machine.setting = self.simulator.setting_after_reset(&obs);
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
        watchdog: args.watchdog_ms.map(Duration::from_millis),
        max_actors: args.max_actors,
    };
    let mut service = EnvService::new(simulator, config, server_instance())?;
    let names = EnvServiceNames::new(&run, &args.problem)?;
    let served = serve_on(&run, &names, &mut service, shutdown);
    // Every port and the node are gone now: clean the run's leftovers if we were its last
    // process (actors and the learner do the same when they leave).
    match run.release() {
        Ok(0) => info!(run = %run, "last process of the run: its shared memory is removed"),
        Ok(alive) => debug!(run = %run, alive, "other processes of the run are still alive"),
        Err(e) => warn!(run = %run, "cleaning up the run: {e}"),
    }
    let reason = served?;
    info!(reason, "env-server stopped");
    log_summary(&service.status(Instant::now()));
    Ok(())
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
    let problem = service.spec().problem.clone();
    let node = NodeBuilder::new()
        .config(&run.iceoryx_config()?)
        .create::<ipc::Service>()
        .map_err(|e| ipc("creating the node", e))?;

    // open_or_create: actors that outlived a killed server still hold these services open;
    // the new server joins them, and the dead server's ports were cleaned with its node.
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
    let server = step.server_builder().create().map_err(|e| {
        if format!("{e:?}").contains("ExceedsMaxSupportedServers") {
            ServeError::AlreadyServed {
                problem: problem.clone(),
                run: run.to_string(),
            }
        } else {
            ipc("creating the step server", e)
        }
    })?;
    let publish = |name: &str| {
        node.service_builder(&service_name(name)?)
            .publish_subscribe::<EnvSpecMsg>()
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .max_publishers(1)
            .max_subscribers(MAX_CLIENTS)
            .max_nodes(MAX_CLIENTS + 2)
            .open_or_create()
            .map_err(|e| ipc(format!("creating {name}"), e))
    };
    let spec_publisher = publish(&names.spec)?
        .publisher_builder()
        .create()
        .map_err(|e| ipc("creating the spec publisher", e))?;
    let status_publisher = node
        .service_builder(&service_name(&names.status)?)
        .publish_subscribe::<EnvStatusMsg>()
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .max_publishers(1)
        .max_subscribers(MAX_CLIENTS)
        .max_nodes(MAX_CLIENTS + 2)
        .open_or_create()
        .map_err(|e| ipc(format!("creating {}", names.status), e))?
        .publisher_builder()
        .create()
        .map_err(|e| ipc("creating the status publisher", e))?;
    let event = |name: &str| {
        node.service_builder(&service_name(name)?)
            .event()
            .max_listeners(MAX_CLIENTS)
            .max_notifiers(MAX_CLIENTS)
            .max_nodes(MAX_CLIENTS + 2)
            .open_or_create()
            .map_err(|e| ipc(format!("creating {name}"), e))
    };
    let request_ready = event(&names.request_ready)?
        .listener_builder()
        .create()
        .map_err(|e| ipc("creating the request listener", e))?;
    let response_ready = event(&names.response_ready)?
        .notifier_builder()
        .create()
        .map_err(|e| ipc("creating the response notifier", e))?;

    spec_publisher
        .send_copy(spec_msg)
        .map_err(|e| ipc("publishing the spec", e))?;
    let spec = service.spec().clone();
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

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| ipc("creating the wait set", e))?;
    let _guard = waitset
        .attach_notification(&request_ready)
        .map_err(|e| ipc("attaching the request listener", e))?;
    let tick = service
        .config
        .watchdog
        .map_or(TICK, |w| TICK.min(w / 4).max(Duration::from_millis(1)));
    let mut last_status: Option<(StatusInfo, Instant)> = None;
    let mut last_summary = (Instant::now(), service.counters.clone());

    let reason = loop {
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
            // one); only the termination flag below ends the loop, since SIGINT and SIGTERM
            // are taken over by it.
            Ok(_) => {}
            Err(e) => {
                error!("wait set: {e:?}");
                std::thread::sleep(tick);
            }
        }
        if shutdown.is_some_and(|s| s.load(Ordering::Relaxed)) {
            break "termination requested";
        }

        let mut answered = false;
        loop {
            match server.receive() {
                Ok(Some(active)) => {
                    let response = service.handle(active.payload(), Instant::now());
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
            let _ = response_ready.notify();
        }

        let now = Instant::now();
        service.watchdog(now);
        // Late joiners get the spec from history only when the publisher updates its
        // connections (or sends), so do it every tick.
        let _ = spec_publisher.update_connections();
        let _ = status_publisher.update_connections();
        let status = service.status(now);
        let due = match &last_status {
            None => true,
            Some((prev, at)) => {
                let changed = prev.responses != status.responses
                    || prev.watchdog_restores != status.watchdog_restores;
                changed || now.saturating_duration_since(*at) >= STATUS_PERIOD
            }
        };
        if due {
            match status_publisher.send_copy(status.encode()) {
                Ok(_) => last_status = Some((status.clone(), now)),
                Err(e) => warn!("publishing the status: {e:?}"),
            }
        }
        if now.saturating_duration_since(last_summary.0) >= Duration::from_secs(10)
            && last_summary.1 != service.counters
        {
            log_summary(&status);
            last_summary = (now, service.counters.clone());
        }
    };
    Ok(reason)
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
            if kind != RequestKind::Step {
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
        assert_eq!(obs, env.reset(Some(11)).as_slice());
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
        a.reset_to(&mut s, &[0.5; 8]);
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
    fn watchdog_falls_back_to_the_episode_start_without_a_safe_step() {
        let silence = Duration::from_millis(50);
        let mut s = service(
            "8d",
            ServiceConfig {
                watchdog: Some(silence),
                ..ServiceConfig::default()
            },
        );
        let start = [-0.2; 8];
        let mut a = Actor::new(4);
        let t0 = Instant::now();
        a.reset_to(&mut s, &start);
        assert_eq!(status(&a.step_at(&mut s, &[1.0; 8], t0)), Status::Ok);
        assert_eq!(s.watchdog(t0 + silence), 1);
        assert_eq!(s.machines[&4].setting.as_deref(), Some(&start[..]));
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

    #[test]
    fn objectives_parse_by_name() {
        assert_eq!(parse_objective("vector"), Ok(Objective::Vector));
        assert!(parse_objective("speed").is_err());
    }
}
