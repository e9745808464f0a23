//! A client of one env-server: the handshake (read the published spec, check the protocol
//! version), then reset and step round trips with a timeout. Used by actors, the conformance
//! kit, the tests and the benchmark; a lab's own client follows the same sequence.
//!
//! Waiting is event-driven: after sending a request the client notifies `…/request-ready`
//! and sleeps on `…/response-ready` (in slices of [`WAIT_SLICE`], so a server that does not
//! notify is still heard from, only later). A server without these event services is served
//! by polling.

use std::time::{Duration, Instant};

use iceoryx2::node::NodeView;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;

use crate::layout::{
    EnvRequest, EnvResponse, EnvSpecMsg, EnvStatusMsg, Envelope, MAX_DIM, MAX_OBJECTIVES,
    MAX_OBSERVABLES, PROTOCOL_VERSION, RequestKind, Status, read_text_into,
};
use crate::run::{EnvServiceNames, RunId, service_name};
use crate::spec::{SpecInfo, StatusInfo};
use crate::{ClientError, ProtoError};

/// Longest single sleep while waiting for a response.
pub const WAIT_SLICE: Duration = Duration::from_millis(1);

type Ipc = ipc::Service;

/// A decoded [`EnvResponse`].
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    /// The server's echo of the request's envelope, with the server's protocol version.
    pub envelope: Envelope,
    pub status: Status,
    pub obs: Vec<f64>,
    pub reward: Vec<f64>,
    pub observables: Vec<f64>,
    pub constraint: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Why the request was refused; empty for `Ok`.
    pub message: String,
}

impl Reply {
    /// Decode a response, refusing unknown status codes and lengths beyond the capacities.
    pub fn decode(response: &EnvResponse) -> Result<Self, ProtoError> {
        let mut reply = Self::empty();
        reply.decode_into(response)?;
        Ok(reply)
    }

    /// A reply with nothing in it, to [`Reply::decode_into`] into.
    pub fn empty() -> Self {
        Self {
            envelope: Envelope::default(),
            status: Status::Ok,
            obs: Vec::new(),
            reward: Vec::new(),
            observables: Vec::new(),
            constraint: 0.0,
            terminated: false,
            truncated: false,
            message: String::new(),
        }
    }

    /// [`Reply::decode`] into `self`, reusing its vectors and message: once they have grown
    /// to a server's lengths, decoding allocates nothing (the actor decodes a reply per
    /// step). Everything is checked before anything is written, so a refused response
    /// leaves `self` as it was.
    pub fn decode_into(&mut self, response: &EnvResponse) -> Result<(), ProtoError> {
        let status =
            Status::from_code(response.status).ok_or(ProtoError::UnknownStatus(response.status))?;
        let len = |what, got: u32, max| {
            if got as usize > max {
                Err(ProtoError::TooLarge {
                    what,
                    got: got as usize,
                    max,
                })
            } else {
                Ok(got as usize)
            }
        };
        let obs_len = len("obs_len", response.obs_len, MAX_DIM)?;
        let reward_len = len("reward_len", response.reward_len, MAX_OBJECTIVES)?;
        let observables_len = len("observables_len", response.observables_len, MAX_OBSERVABLES)?;
        let refill = |dst: &mut Vec<f64>, src: &[f64]| {
            dst.clear();
            dst.extend_from_slice(src);
        };
        self.envelope = response.envelope;
        self.status = status;
        refill(&mut self.obs, &response.obs[..obs_len]);
        refill(&mut self.reward, &response.reward[..reward_len]);
        refill(
            &mut self.observables,
            &response.observables[..observables_len],
        );
        self.constraint = response.constraint;
        self.terminated = response.terminated != 0;
        self.truncated = response.truncated != 0;
        read_text_into(&response.message, &mut self.message);
        Ok(())
    }

    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

fn ipc_error(during: impl Into<String>, error: impl std::fmt::Debug) -> ClientError {
    ClientError::Ipc {
        during: during.into(),
        reason: format!("{error:?}"),
    }
}

/// One actor's connection to the env-server of one problem in one run.
pub struct EnvClient {
    problem: String,
    spec: SpecInfo,
    actor_id: u64,
    episode_id: u64,
    sequence: u64,
    timeout: Duration,
    latest_status: Option<StatusInfo>,
    /// The last reply, decoded in place: the `*_reply` calls lend it out, so a step
    /// allocates nothing once its vectors have grown.
    reply: Reply,
    /// This client's node id as [`EnvRequest::client_node`] carries it: what the server
    /// ties this actor id's machine to while the node is alive.
    client_node: [u64; 2],
    // Ports before the node: fields drop in declaration order.
    client: Client<Ipc, EnvRequest, (), EnvResponse, ()>,
    /// `None` when the server offers no events (they are optional): then the client polls.
    request_ready: Option<Notifier<Ipc>>,
    response_ready: Option<Listener<Ipc>>,
    spec_sub: Subscriber<Ipc, EnvSpecMsg, ()>,
    status_sub: Subscriber<Ipc, EnvStatusMsg, ()>,
    _node: Node<Ipc>,
}

impl EnvClient {
    /// Connect as `actor_id` (unique within the run: the server keeps one machine per actor)
    /// to the env-server of `problem`, waiting up to `timeout` for it to appear and publish
    /// its spec. Refuses a server of another protocol version, naming both.
    pub fn connect(
        run: &RunId,
        problem: &str,
        actor_id: u64,
        timeout: Duration,
    ) -> Result<Self, ClientError> {
        let names = EnvServiceNames::new(run, problem)?;
        let deadline = Instant::now() + timeout;
        // The owning process decides what a signal means; the client never swallows one.
        let node = run
            .create_node(NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled))
            .map_err(|e| match e {
                ProtoError::Node { reason, .. } => ClientError::Ipc {
                    during: "creating a node".into(),
                    reason,
                },
                other => other.into(),
            })?;

        let no_server = || ClientError::NoServer {
            problem: problem.to_string(),
            run: run.to_string(),
            waited: timeout,
        };
        let spec_service = loop {
            match node
                .service_builder(&service_name(&names.spec)?)
                .publish_subscribe::<EnvSpecMsg>()
                .open()
            {
                Ok(service) => break service,
                // Another layout under our name: a server of another protocol version.
                Err(PublishSubscribeOpenError::IncompatibleTypes) => {
                    return Err(ClientError::Protocol {
                        problem: problem.to_string(),
                        reason: format!(
                            "{} exists with another payload layout than lcrl protocol v{PROTOCOL_VERSION}'s \
                             (the server speaks another protocol version)",
                            names.spec
                        ),
                    });
                }
                Err(_) if Instant::now() >= deadline => return Err(no_server()),
                Err(_) => std::thread::sleep(Duration::from_millis(10)),
            }
        };
        let spec_sub = spec_service
            .subscriber_builder()
            .history_request(1)
            .create()
            .map_err(|e| ipc_error("creating the spec subscriber", e))?;
        let spec_msg = retry_until(deadline, || match spec_sub.receive() {
            Ok(Some(sample)) => Ok(*sample.payload()),
            Ok(None) => Err(no_server()),
            Err(e) => Err(ipc_error("receiving the spec", e)),
        })?;
        if spec_msg.protocol_version != PROTOCOL_VERSION {
            return Err(ClientError::VersionMismatch {
                problem: problem.to_string(),
                server: spec_msg.protocol_version,
                client: PROTOCOL_VERSION,
            });
        }
        let spec = SpecInfo::decode(&spec_msg)?;
        if spec.problem != problem {
            return Err(ClientError::Protocol {
                problem: problem.to_string(),
                reason: format!("its spec names problem {:?}", spec.problem),
            });
        }

        let step_service = retry_until(deadline, || {
            node.service_builder(&service_name(&names.step)?)
                .request_response::<EnvRequest, EnvResponse>()
                .open()
                .map_err(|e| ipc_error(format!("opening {}", names.step), e))
        })?;
        let client = step_service
            .client_builder()
            .create()
            .map_err(|e| ipc_error("creating the step client", e))?;
        // The events are optional: a server creates them before it publishes its spec, so
        // they exist by now if it offers them at all.
        let event = |name: &str| {
            node.service_builder(&service_name(name).ok()?)
                .event()
                .open()
                .ok()
        };
        let request_ready = match event(&names.request_ready) {
            Some(e) => Some(
                e.notifier_builder()
                    .create()
                    .map_err(|e| ipc_error("creating the request notifier", e))?,
            ),
            None => None,
        };
        let response_ready = match event(&names.response_ready) {
            Some(e) => Some(
                e.listener_builder()
                    .create()
                    .map_err(|e| ipc_error("creating the response listener", e))?,
            ),
            None => None,
        };
        let status_sub = retry_until(deadline, || {
            node.service_builder(&service_name(&names.status)?)
                .publish_subscribe::<EnvStatusMsg>()
                .open()
                .map_err(|e| ipc_error(format!("opening {}", names.status), e))
        })?
        .subscriber_builder()
        .history_request(1)
        .create()
        .map_err(|e| ipc_error("creating the status subscriber", e))?;

        let node_id = node.id().value();
        Ok(Self {
            problem: problem.to_string(),
            spec,
            client_node: [node_id as u64, (node_id >> 64) as u64],
            actor_id,
            episode_id: 0,
            sequence: 0,
            timeout,
            latest_status: None,
            reply: Reply::empty(),
            client,
            request_ready,
            response_ready,
            spec_sub,
            status_sub,
            _node: node,
        })
    }

    pub fn spec(&self) -> &SpecInfo {
        &self.spec
    }

    pub fn actor_id(&self) -> u64 {
        self.actor_id
    }

    /// The episode id of the last reset (0 before any).
    pub fn episode_id(&self) -> u64 {
        self.episode_id
    }

    /// How long one round trip may take before [`ClientError::Timeout`].
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// Start an episode from a random state (reseeded first with `Some(seed)`).
    pub fn reset(&mut self, seed: Option<u64>) -> Result<Reply, ClientError> {
        self.reset_reply(seed).cloned()
    }

    /// [`EnvClient::reset`], the reply lent from the client (valid until its next request).
    pub fn reset_reply(&mut self, seed: Option<u64>) -> Result<&Reply, ClientError> {
        let envelope = self.next_envelope(RequestKind::Reset, self.episode_id + 1);
        let mut request = EnvRequest::new(envelope);
        if let Some(seed) = seed {
            request.seed = seed;
            request.has_seed = 1;
        }
        self.accepted(request)?;
        self.episode_id = envelope.episode_id;
        Ok(&self.reply)
    }

    /// Start an episode from `state` (CEBAF: normalised gradients; Pendulum: `[θ, θ̇]`).
    pub fn reset_to(&mut self, state: &[f64]) -> Result<Reply, ClientError> {
        let envelope = self.next_envelope(RequestKind::ResetTo, self.episode_id + 1);
        self.accepted(EnvRequest::with_values(envelope, state)?)?;
        self.episode_id = envelope.episode_id;
        Ok(self.reply.clone())
    }

    /// Read the machine without moving it: the observation now (CEBAF: the setting in
    /// action units) and the observables measured there. The episode stays as it is.
    pub fn read(&mut self) -> Result<Reply, ClientError> {
        let envelope = self.next_envelope(RequestKind::Read, self.episode_id);
        self.accepted(EnvRequest::new(envelope)).cloned()
    }

    /// Apply `action` in the current episode.
    pub fn step(&mut self, action: &[f64]) -> Result<Reply, ClientError> {
        self.step_reply(action).cloned()
    }

    /// [`EnvClient::step`], the reply lent from the client (valid until its next request).
    pub fn step_reply(&mut self, action: &[f64]) -> Result<&Reply, ClientError> {
        let envelope = self.next_envelope(RequestKind::Step, self.episode_id);
        self.accepted(EnvRequest::with_values(envelope, action)?)
    }

    /// The envelope of this actor's next request: its id, `episode_id`, the next sequence
    /// number and this crate's protocol version. Edit it to send a deliberately wrong request.
    pub fn next_envelope(&mut self, kind: RequestKind, episode_id: u64) -> Envelope {
        self.sequence += 1;
        Envelope::request(kind, self.actor_id, episode_id, self.sequence)
    }

    /// Send any request and return the reply whatever its status. Checks that the reply
    /// echoes the request, which iceoryx2's matching guarantees of a correct server. The
    /// request goes out with this client's node id in `client_node`.
    pub fn request(&mut self, request: &EnvRequest) -> Result<Reply, ClientError> {
        self.request_reply(request).cloned()
    }

    /// [`EnvClient::request`], the reply lent from the client (valid until its next
    /// request); a reply refused by its decoding leaves the previous one there.
    pub fn request_reply(&mut self, request: &EnvRequest) -> Result<&Reply, ClientError> {
        let what =
            RequestKind::from_code(request.envelope.kind).map_or("request", RequestKind::name);
        let request = &EnvRequest {
            client_node: self.client_node,
            ..*request
        };
        let pending = self
            .client
            .send_copy(*request)
            .map_err(|e| ipc_error(format!("sending {what}"), e))?;
        if pending.number_of_server_connections() == 0 {
            return Err(ClientError::Disconnected {
                problem: self.problem.clone(),
                what,
            });
        }
        // A missed notification only delays the server until its next poll.
        if let Some(n) = &self.request_ready {
            let _ = n.notify();
        }
        let deadline = Instant::now() + self.timeout;
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| ipc_error(format!("receiving {what}"), e))?
            {
                self.reply.decode_into(response.payload())?;
                let echo = self.reply.envelope;
                let sent = request.envelope;
                if (echo.kind, echo.actor_id, echo.episode_id, echo.sequence)
                    != (sent.kind, sent.actor_id, sent.episode_id, sent.sequence)
                {
                    return Err(ClientError::Protocol {
                        problem: self.problem.clone(),
                        reason: format!("reply {echo:?} does not echo request {sent:?}"),
                    });
                }
                return Ok(&self.reply);
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(ClientError::Timeout {
                    problem: self.problem.clone(),
                    what,
                    waited: self.timeout,
                });
            }
            // The server drops its side right after answering: look once more before
            // calling it gone.
            if !pending.is_connected() && !pending.has_response() {
                return Err(ClientError::Disconnected {
                    problem: self.problem.clone(),
                    what,
                });
            }
            let slice = WAIT_SLICE.min(deadline - now);
            match &self.response_ready {
                // A signal (SIGCONT after a stop, for one) only cuts the wait short: the
                // response is still on its way, so wait on.
                Some(listener) => match listener.timed_wait(|_| {}, slice) {
                    Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                    Err(e) => return Err(ipc_error("waiting for a response", e)),
                },
                // No events offered: poll, briefly.
                None => std::thread::sleep(slice.min(Duration::from_micros(50))),
            }
        }
    }

    fn accepted(&mut self, request: EnvRequest) -> Result<&Reply, ClientError> {
        let status = self.request_reply(&request)?.status;
        if status != Status::Ok {
            let what =
                RequestKind::from_code(request.envelope.kind).map_or("request", RequestKind::name);
            return Err(ClientError::Refused {
                problem: self.problem.clone(),
                what,
                status,
                message: self.reply.message.clone(),
            });
        }
        Ok(&self.reply)
    }

    /// The server's latest published counters (`None` until one has arrived).
    pub fn status(&mut self) -> Result<Option<&StatusInfo>, ClientError> {
        while let Some(sample) = self
            .status_sub
            .receive()
            .map_err(|e| ipc_error("receiving the status", e))?
        {
            self.latest_status = Some(StatusInfo::decode(sample.payload()));
        }
        Ok(self.latest_status.as_ref())
    }

    /// Wait up to `timeout` for a status with `accept(status)` true (counters are published
    /// at most once per server tick, so a fresh count takes a moment to appear).
    pub fn wait_for_status(
        &mut self,
        timeout: Duration,
        mut accept: impl FnMut(&StatusInfo) -> bool,
    ) -> Result<Option<StatusInfo>, ClientError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.status()?
                && accept(s)
            {
                return Ok(Some(s.clone()));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Take a newer spec if the server republished one (it does when it restarts). Returns
    /// true when the server instance changed: a restarted server has forgotten every
    /// episode, so the actor must reset.
    pub fn refresh_spec(&mut self) -> Result<bool, ClientError> {
        let _ = self.spec_sub.update_connections();
        let before = self.spec.server_instance;
        while let Some(sample) = self
            .spec_sub
            .receive()
            .map_err(|e| ipc_error("receiving the spec", e))?
        {
            self.spec = SpecInfo::decode(sample.payload())?;
        }
        Ok(self.spec.server_instance != before)
    }
}

/// Whether node `node` (an [`EnvRequest::client_node`], as one number) has opened `service`
/// and is alive: a server asks this when a second client claims an actor id. Node 0 (not
/// given) is never alive. A node that cannot be told alive or dead (no permission, or the
/// listing fails) counts as alive, so its machine stays with it.
pub fn node_alive<S: PortFactory>(service: &S, node: u128) -> bool {
    if node == 0 {
        return false;
    }
    let mut alive = false;
    let listed = service.nodes(|state| {
        let (id, is_alive) = match &state {
            NodeState::Alive(view) => (view.id().value(), true),
            NodeState::Dead(view) => (view.id().value(), false),
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => (id.value(), true),
        };
        if id == node {
            alive = is_alive;
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    alive || listed.is_err()
}

/// Call `attempt` until it succeeds or `deadline` passes (then its last error), sleeping a
/// little between tries: services appear when their server has started.
fn retry_until<T>(
    deadline: Instant,
    mut attempt: impl FnMut() -> Result<T, ClientError>,
) -> Result<T, ClientError> {
    loop {
        match attempt() {
            Ok(value) => return Ok(value),
            Err(error) if Instant::now() >= deadline => return Err(error),
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    }
}
