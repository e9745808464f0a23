//! Registration: how an actor becomes a known sender of transitions.
//!
//! Before it publishes, an actor asks the learner (request-response on `lcrl/R/register`,
//! the learner is its one server) to register its actor id and incarnation. The learner
//! answers with a run-scoped token, which every transition of that incarnation carries
//! ([`crate::runtime::TransitionMsg::token`]); a transition without the right token is
//! refused. The learner refuses a second live actor claiming an id that is in use. With the
//! token comes the run's settings ([`RunSettings`]: base seeds, exploration schedule,
//! preference weights), which policy headers then no longer carry.
//!
//! The token tells the learner's actors apart from anything else that writes to the run's
//! transition service (a stale or foreign program, a second actor started with the same id).
//! It is no secret from processes of the same user, who can read the run's shared memory;
//! other users are kept out by the run's file permissions.
//!
//! The learner's registration server is also how a learner claims its run: the service
//! allows one server, so a second learner is told the run already has one.

use std::time::{Duration, Instant};

use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;
use iceoryx2::service::port_factory::server::ServerCreateError;

use crate::layout::{MESSAGE_LEN, read_text, write_text};
use crate::run::service_name;
use crate::runtime::{MAX_ACTORS, RUNTIME_VERSION, RunSettings, RuntimeError, RuntimeServiceNames};

type Ipc = ipc::Service;

/// An actor's request to be registered.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("lcrl::RegisterRequest")]
pub struct RegisterRequest {
    pub protocol_version: u32,
    pub _pad: u32,
    pub actor_id: u64,
    /// The actor process's incarnation ([`crate::runtime::incarnation`]).
    pub incarnation: u64,
    /// The actor's process id: the learner looks at it to tell a live holder of an id from
    /// a dead one.
    pub pid: u64,
}

/// The learner's answer to a [`RegisterRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lcrl::RegisterResponse")]
pub struct RegisterResponse {
    pub protocol_version: u32,
    /// A [`RegisterStatus`] code.
    pub status: u32,
    pub actor_id: u64,
    pub incarnation: u64,
    /// For [`RegisterStatus::Ok`]: the token the actor's transitions carry.
    pub token: u64,
    /// For [`RegisterStatus::Ok`]: the run's settings.
    pub settings: RunSettings,
    /// Why a registration was refused (NUL-padded UTF-8), empty for `Ok`.
    pub message: [u8; MESSAGE_LEN],
}

/// What an accepted registration gives the actor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    /// The token its transitions carry.
    pub token: u64,
    pub settings: RunSettings,
}

/// The outcome of a registration.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegisterStatus {
    Ok = 0,
    /// The request's runtime protocol version is not the learner's.
    VersionMismatch = 1,
    /// A live actor holds this id.
    IdInUse = 2,
    /// The learner keeps as many actors as it can.
    TooManyActors = 3,
}

impl RegisterStatus {
    pub fn from_code(code: u32) -> Option<Self> {
        [
            Self::Ok,
            Self::VersionMismatch,
            Self::IdInUse,
            Self::TooManyActors,
        ]
        .into_iter()
        .find(|s| *s as u32 == code)
    }
}

impl RegisterResponse {
    /// The answer to `request`: `Ok` with `token` and the run's `settings`, or a refusal
    /// with `message`.
    pub fn answer(
        request: &RegisterRequest,
        outcome: Result<u64, (RegisterStatus, String)>,
        settings: RunSettings,
    ) -> Self {
        let mut response = Self {
            protocol_version: RUNTIME_VERSION,
            status: RegisterStatus::Ok as u32,
            actor_id: request.actor_id,
            incarnation: request.incarnation,
            token: 0,
            settings: RunSettings::default(),
            message: [0; MESSAGE_LEN],
        };
        match outcome {
            Ok(token) => {
                response.token = token;
                response.settings = settings;
            }
            Err((status, message)) => {
                response.status = status as u32;
                write_text(&mut response.message, &message);
            }
        }
        response
    }
}

impl RegisterResponse {
    /// What the learner answered to actor `actor_id`'s registration as `incarnation`: its
    /// token and the run's settings, or the refusal. The answer comes from another process,
    /// so everything in it is checked: version, addressee, status code and settings.
    pub fn outcome(
        &self,
        run: &str,
        actor_id: u64,
        incarnation: u64,
    ) -> Result<Registration, RegisterError> {
        let protocol = |reason: String| RegisterError::Protocol {
            run: run.to_string(),
            reason,
        };
        if self.protocol_version != RUNTIME_VERSION {
            return Err(protocol(format!(
                "answered with runtime protocol version {}, this actor speaks {RUNTIME_VERSION}",
                self.protocol_version
            )));
        }
        if (self.actor_id, self.incarnation) != (actor_id, incarnation) {
            return Err(protocol(format!(
                "answered actor {} incarnation {:#x} to actor {actor_id} incarnation \
                 {incarnation:#x}",
                self.actor_id, self.incarnation
            )));
        }
        let status = RegisterStatus::from_code(self.status)
            .ok_or_else(|| protocol(format!("unknown registration status {}", self.status)))?;
        match status {
            RegisterStatus::Ok => {
                self.settings
                    .check()
                    .map_err(|e| protocol(format!("answered {e}")))?;
                Ok(Registration {
                    token: self.token,
                    settings: self.settings,
                })
            }
            refused => Err(RegisterError::Refused {
                run: run.to_string(),
                actor_id,
                status: refused,
                message: read_text(&self.message),
            }),
        }
    }
}

/// Errors of a registration.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("the learner of run {run} refused actor id {actor_id}: {message}")]
    Refused {
        run: String,
        actor_id: u64,
        status: RegisterStatus,
        message: String,
    },
    #[error(
        "no learner of run {run} answered the registration of actor {actor_id} within {waited:?}"
    )]
    NoLearner {
        run: String,
        actor_id: u64,
        waited: Duration,
    },
    #[error("the learner of run {run} broke the registration protocol: {reason}")]
    Protocol { run: String, reason: String },
}

fn ipc(during: impl Into<String>, e: impl std::fmt::Debug) -> RuntimeError {
    RuntimeError::Ipc {
        during: during.into(),
        reason: format!("{e:?}"),
    }
}

/// The registration service, opened or created with the same settings by learner and actors.
pub fn registration_service(
    node: &Node<Ipc>,
    names: &RuntimeServiceNames,
) -> Result<PortFactory<Ipc, RegisterRequest, (), RegisterResponse, ()>, RuntimeError> {
    node.service_builder(&service_name(&names.register)?)
        .request_response::<RegisterRequest, RegisterResponse>()
        .max_servers(1)
        .max_clients(MAX_ACTORS + 4)
        .max_nodes(MAX_ACTORS + 8)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .open_or_create()
        .map_err(|e| ipc(format!("opening {}", names.register), e))
}

/// Why the learner's registration server could not be created.
#[derive(Debug)]
pub enum ServerRefused {
    /// The service's one server exists: another learner holds the run (or a dead one whose
    /// resources are not yet removed).
    Taken,
    Other(RuntimeError),
}

/// The learner's registration server.
pub fn registration_server(
    service: &PortFactory<Ipc, RegisterRequest, (), RegisterResponse, ()>,
) -> Result<Server<Ipc, RegisterRequest, (), RegisterResponse, ()>, ServerRefused> {
    service.server_builder().create().map_err(|e| match e {
        ServerCreateError::ExceedsMaxSupportedServers => ServerRefused::Taken,
        e => ServerRefused::Other(RuntimeError::Ipc {
            during: "creating the registration server".into(),
            reason: format!("{e:?}"),
        }),
    })
}

/// Answer every registration waiting at `server` with `decide`, and the accepted ones with
/// the run's `settings` too. A request of another
/// runtime version is refused here, without asking `decide`.
pub fn serve_registrations(
    server: &Server<Ipc, RegisterRequest, (), RegisterResponse, ()>,
    settings: RunSettings,
    mut decide: impl FnMut(&RegisterRequest) -> Result<u64, (RegisterStatus, String)>,
) -> Result<usize, RuntimeError> {
    let mut served = 0;
    while let Some(active) = server
        .receive()
        .map_err(|e| ipc("receiving a registration", e))?
    {
        let request = *active.payload();
        let outcome = if request.protocol_version != RUNTIME_VERSION {
            Err((
                RegisterStatus::VersionMismatch,
                format!(
                    "the learner speaks lcrl runtime protocol v{RUNTIME_VERSION}, the actor v{}",
                    request.protocol_version
                ),
            ))
        } else {
            decide(&request)
        };
        // A client gone since it asked needs no answer.
        let _ = active.send_copy(RegisterResponse::answer(&request, outcome, settings));
        served += 1;
    }
    Ok(served)
}

/// How long one registration request waits for its answer before it is sent again (a
/// learner that was restarting answers the next one).
const ATTEMPT: Duration = Duration::from_millis(500);

/// Register `actor_id`'s `incarnation` (this process) with the learner of `run`, waiting up
/// to `timeout`; the token its transitions carry and the run's settings. `keep_waiting` is
/// asked between attempts (false: give up, as [`RegisterError::NoLearner`]).
pub fn register(
    node: &Node<Ipc>,
    names: &RuntimeServiceNames,
    run: &str,
    actor_id: u64,
    incarnation: u64,
    timeout: Duration,
    mut keep_waiting: impl FnMut() -> bool,
) -> Result<Registration, RegisterError> {
    let service = registration_service(node, names)?;
    let client = service
        .client_builder()
        .create()
        .map_err(|e| ipc("creating the registration client", e))?;
    let request = RegisterRequest {
        protocol_version: RUNTIME_VERSION,
        _pad: 0,
        actor_id,
        incarnation,
        pid: u64::from(std::process::id()),
    };
    let started = Instant::now();
    let deadline = started + timeout;
    while Instant::now() < deadline && keep_waiting() {
        let pending = client
            .send_copy(request)
            .map_err(|e| ipc("sending the registration", e))?;
        let attempt_end = (Instant::now() + ATTEMPT).min(deadline);
        while Instant::now() < attempt_end {
            let Some(response) = pending
                .receive()
                .map_err(|e| ipc("receiving the registration's answer", e))?
            else {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            };
            return response.payload().outcome(run, actor_id, incarnation);
        }
    }
    Err(RegisterError::NoLearner {
        run: run.to_string(),
        actor_id,
        waited: started.elapsed(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::RunId;

    #[test]
    fn layouts_have_no_implicit_padding() {
        assert_eq!(std::mem::size_of::<RegisterRequest>(), 4 * 2 + 8 * 3);
        assert_eq!(
            std::mem::size_of::<RegisterResponse>(),
            4 * 2 + 8 * 3 + std::mem::size_of::<RunSettings>() + MESSAGE_LEN
        );
    }

    fn settings() -> RunSettings {
        RunSettings {
            actor_seed: 11,
            env_seed: 12,
            warmup: 500,
            decay_every: 1000,
            sigma: 0.1,
            decay: 0.95,
            preferences: 2,
            decades: 0.0,
        }
    }

    #[test]
    fn an_answer_of_another_version_or_addressee_or_status_or_bad_settings_is_a_protocol_error() {
        let request = RegisterRequest {
            protocol_version: RUNTIME_VERSION,
            _pad: 0,
            actor_id: 2,
            incarnation: 20,
            pid: 1,
        };
        let ok = RegisterResponse::answer(&request, Ok(99), settings());
        assert_eq!(
            ok.outcome("r", 2, 20).expect("an Ok answer"),
            Registration {
                token: 99,
                settings: settings()
            }
        );
        let mut nan_sigma = ok;
        nan_sigma.settings.sigma = f32::NAN;
        let mut negative_decay = ok;
        negative_decay.settings.decay = -0.5;
        let mut preferences = ok;
        preferences.settings.preferences = 99;
        let mut decades = ok;
        decades.settings.decades = 1e9;
        let mut nan_decades = ok;
        nan_decades.settings.decades = f32::NAN;
        let mut old = ok;
        old.protocol_version = RUNTIME_VERSION - 1;
        let mut other = ok;
        other.incarnation = 21;
        let mut unknown = ok;
        unknown.status = 77;
        for (answer, says) in [
            (old, "version"),
            (other, "incarnation"),
            (unknown, "status"),
            (nan_sigma, "sigma"),
            (negative_decay, "decay"),
            (preferences, "preference weights"),
            (decades, "decades"),
            (nan_decades, "decades"),
        ] {
            match answer.outcome("r", 2, 20) {
                Err(RegisterError::Protocol { reason, .. }) => {
                    assert!(reason.contains(says), "{reason}")
                }
                got => panic!("{says}: expected a protocol error, got {got:?}"),
            }
        }
        let refused = RegisterResponse::answer(
            &request,
            Err((RegisterStatus::IdInUse, "held by pid 7".to_string())),
            settings(),
        );
        match refused.outcome("r", 2, 20) {
            Err(RegisterError::Refused {
                status, message, ..
            }) => assert_eq!(
                (status, message.as_str()),
                (RegisterStatus::IdInUse, "held by pid 7")
            ),
            got => panic!("expected a refusal, got {got:?}"),
        }
    }

    #[test]
    fn a_registration_is_answered_by_the_server_and_a_second_server_is_refused() {
        let run = RunId::new(&format!("rg{}", std::process::id())).expect("run id");
        {
            let names = RuntimeServiceNames::new(&run);
            let node = crate::runtime::run_node(&run).expect("node");
            let service = registration_service(&node, &names).expect("service");
            let server = registration_server(&service).expect("server");
            assert!(matches!(
                registration_server(&service),
                Err(ServerRefused::Taken)
            ));
            let actor = std::thread::spawn({
                let run = run.clone();
                move || {
                    let names = RuntimeServiceNames::new(&run);
                    let node = crate::runtime::run_node(&run).expect("node");
                    let a = register(
                        &node,
                        &names,
                        run.as_str(),
                        7,
                        70,
                        Duration::from_secs(5),
                        || true,
                    );
                    let b = register(
                        &node,
                        &names,
                        run.as_str(),
                        8,
                        80,
                        Duration::from_secs(5),
                        || true,
                    );
                    (a.map_err(|e| e.to_string()), b.map_err(|e| e.to_string()))
                }
            });
            let deadline = Instant::now() + Duration::from_secs(10);
            let mut answered = 0;
            while answered < 2 && Instant::now() < deadline {
                answered += serve_registrations(&server, settings(), |r| match r.actor_id {
                    7 => Ok(r.incarnation + 1),
                    _ => Err((RegisterStatus::IdInUse, "id 8 is taken".into())),
                })
                .expect("serve");
                std::thread::sleep(Duration::from_millis(1));
            }
            let (a, b) = actor.join().expect("client thread");
            assert_eq!(
                a,
                Ok(Registration {
                    token: 71,
                    settings: settings()
                })
            );
            let b = b.expect_err("refused");
            assert!(
                b.contains("actor id 8") && b.contains("id 8 is taken"),
                "{b}"
            );
        }
        assert_eq!(run.release().expect("release"), 0);
    }
}
