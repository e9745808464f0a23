//! The learner's iceoryx2 ports of one run: the registration server that keeps a second
//! learner off the run, the transitions it receives, and the policy and safety model it
//! publishes. All live on the training thread (ipc ports are not `Send`).

use std::time::{Duration, Instant};

use lcrl_agents::Agent;
use lcrl_proto::RunId;
use lcrl_proto::iceoryx2::port::listener::{Listener, ListenerWaitError};
use lcrl_proto::iceoryx2::port::notifier::Notifier;
use lcrl_proto::iceoryx2::port::publisher::Publisher;
use lcrl_proto::iceoryx2::port::server::Server;
use lcrl_proto::iceoryx2::port::subscriber::Subscriber;
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections;
use lcrl_proto::iceoryx2::prelude::PortFactory as _;
use lcrl_proto::iceoryx2::prelude::{Node, ipc::Service as Ipc};
use lcrl_proto::iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use lcrl_proto::iceoryx2::service::port_factory::request_response::PortFactory;
use lcrl_proto::register::{self, ServerRefused};
use lcrl_proto::runtime::{
    self, PolicyHeader, RunSettings, RuntimeError, RuntimeServiceNames, SafetyModelHeader,
};

use crate::admission::Registry;
use crate::intake::Intake;
use crate::transport::TransportStats;

use super::DistributedError;

/// Learner updates between two publications of the safety model. The actors' filter needs
/// a model that agrees with the surrogate's fit, not its newest bits; a network surrogate
/// is tens of thousands of weights, which every update (`publish_every = 1`) would copy.
const SAFETY_MODEL_EVERY: u64 = 25;

/// The run claimed: its node and the one registration server, held before the learner
/// writes anything, so that a second learner of the run stops first.
pub(super) struct Claim {
    registration_server: RegistrationServer,
    // Fields drop in order: the ports before the node that made them.
    _registrations: RegistrationService,
    names: RuntimeServiceNames,
    node: Node<Ipc>,
}

impl Claim {
    pub(super) fn new(run: &RunId) -> Result<Self, DistributedError> {
        let names = RuntimeServiceNames::new(run);
        let node = runtime::run_node(run)?;
        // A killed learner's ports: removed when the node was created, unless another
        // process was removing them at that moment; wait for that here.
        let cleaned = node.blocking_cleanup_dead_nodes(Duration::from_secs(1));
        if cleaned.cleanups + cleaned.failed_cleanups > 0 {
            tracing::info!(
                removed = cleaned.cleanups,
                failed = cleaned.failed_cleanups,
                "resources of dead nodes of the run"
            );
        }
        let registrations = register::registration_service(&node, &names)?;
        let registration_server = claim_run(&node, &registrations, run)?;
        Ok(Self {
            registration_server,
            _registrations: registrations,
            names,
            node,
        })
    }
}

/// Every port of the learner, opened after its run is claimed.
pub(super) struct Ports {
    // Fields drop in order: the ports first, the claim (and its node) last.
    policy_ready: Notifier<Ipc>,
    safety_pub: Publisher<Ipc, [u8], SafetyModelHeader>,
    _safety_service: PubSubFactory<Ipc, [u8], SafetyModelHeader>,
    policy_pub: Publisher<Ipc, [f32], PolicyHeader>,
    policy_service: PubSubFactory<Ipc, [f32], PolicyHeader>,
    transitions_ready: Listener<Ipc>,
    /// `None` once the run has ended: dropping it releases any actor blocked in a
    /// retrying send.
    transition_sub: Option<TransitionSubscriber>,
    _transitions: PubSubFactory<Ipc, runtime::TransitionMsg, ()>,
    claim: Claim,
    /// The version of the last safety model published.
    safety_published: Option<u64>,
}

impl Ports {
    /// Opens the transition, policy and safety-model ports of the claimed run, for a
    /// policy of `param_count` weights.
    pub(super) fn open(claim: Claim, param_count: usize) -> Result<Self, DistributedError> {
        let (node, names) = (&claim.node, &claim.names);
        let transitions = runtime::transition_service(node, names)?;
        let transition_sub = runtime::transition_subscriber(&transitions)?;
        let transitions_ready = runtime::listener(node, &names.transitions_ready)?;
        let policy_service = runtime::policy_service(node, names)?;
        let policy_pub = create_sole_publisher(
            node,
            || {
                let _ = policy_service.blocking_cleanup_dead_nodes(Duration::from_millis(500));
            },
            || runtime::policy_publisher(&policy_service, param_count),
        )?;
        let safety_service = runtime::safety_model_service(node, names)?;
        let safety_pub = create_sole_publisher(
            node,
            || {
                let _ = safety_service.blocking_cleanup_dead_nodes(Duration::from_millis(500));
            },
            || runtime::safety_model_publisher(&safety_service),
        )?;
        let policy_ready = runtime::notifier(node, &names.policy_ready)?;
        Ok(Self {
            policy_ready,
            safety_pub,
            _safety_service: safety_service,
            policy_pub,
            policy_service,
            transitions_ready,
            transition_sub: Some(transition_sub),
            _transitions: transitions,
            claim,
            safety_published: None,
        })
    }

    /// The transition subscriber of a run in progress.
    pub(super) fn transitions(&self) -> Result<&TransitionSubscriber, DistributedError> {
        self.transition_sub.as_ref().ok_or_else(|| {
            DistributedError::Supervision("the run's transition subscriber is closed".into())
        })
    }

    /// Publish `agent`'s policy under `header` (its version the agent's updates, its
    /// `transitions` the sequence numbers it accounts for), the LC agents' surrogate for
    /// the actors' safety filter when due, and wake the actors.
    ///
    /// `accounted`: summed over actors, inserted and refused or lost ones: a lockstep actor
    /// waiting for weights that account for its transition must not wait for one that will
    /// never be inserted. Without losses, refusals or duplicates it is the number inserted.
    pub(super) fn publish(
        &mut self,
        header: &mut PolicyHeader,
        stats: &mut TransportStats,
        agent: &dyn Agent,
        accounted: u64,
    ) -> Result<(), DistributedError> {
        let version = agent.updates();
        header.version = version;
        header.transitions = accounted;
        runtime::publish_policy(&self.policy_pub, header, agent.policy().params())?;
        stats.policies_published += 1;
        let due = self
            .safety_published
            .is_none_or(|last| header.final_flag != 0 || version >= last + SAFETY_MODEL_EVERY);
        if due && let Some(model) = agent.safety_model() {
            let bytes = model
                .to_bytes()
                .map_err(|e| DistributedError::Supervision(format!("encoding the {e}")))?;
            runtime::publish_safety_model(&self.safety_pub, version, &bytes)?;
            self.safety_published = Some(version);
        }
        // A missed wake-up only delays an actor to its next wait slice.
        let _ = self.policy_ready.notify();
        Ok(())
    }

    /// Let late joiners get the history sample.
    pub(super) fn refresh_connections(&self) {
        let _ = self.policy_pub.update_connections();
    }

    /// Answer the registrations waiting, each with `settings`, recording them in
    /// `registry`; returns the `(actor_id, incarnation)` of each actor that joined.
    pub(super) fn serve_registrations(
        &self,
        run: &RunId,
        settings: RunSettings,
        registry: &mut Registry,
    ) -> Result<Vec<(u64, u64)>, DistributedError> {
        let run_name = run.as_str();
        let mut joined = Vec::new();
        register::serve_registrations(&self.claim.registration_server, settings, |request| {
            let outcome = registry.register(run_name, request);
            match &outcome {
                Ok(_) => {
                    tracing::info!(
                        "actor {} registered (incarnation {:#018x}, pid {})",
                        request.actor_id,
                        request.incarnation,
                        request.pid
                    );
                    joined.push((request.actor_id, request.incarnation));
                }
                Err((_, why)) => tracing::warn!("registration refused: {why}"),
            }
            outcome
        })?;
        Ok(joined)
    }

    /// Everything waiting on the subscriber into `intake`; returns how many.
    pub(super) fn receive_into(&self, intake: &mut Intake) -> Result<usize, DistributedError> {
        let subscriber = self.transitions()?;
        let mut took = 0usize;
        loop {
            match subscriber.receive() {
                Ok(Some(sample)) => {
                    intake.push(*sample.payload());
                    took += 1;
                }
                Ok(None) => return Ok(took),
                Err(e) => {
                    return Err(RuntimeError::Ipc {
                        during: "receiving transitions".into(),
                        reason: format!("{e:?}"),
                    }
                    .into());
                }
            }
        }
    }

    /// Sleep until an actor signals a transition, at most `limit`; a signal to this process
    /// cuts the wait short (the caller reads the termination).
    pub(super) fn wait_for_transitions(&self, limit: Duration) -> Result<(), DistributedError> {
        match self.transitions_ready.timed_wait(|_| {}, limit) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(RuntimeError::Ipc {
                during: "waiting for transitions".into(),
                reason: format!("{e:?}"),
            }
            .into()),
        }
    }

    /// After the final policy: count what still arrives as `after_end`, close the
    /// subscriber (releasing any actor blocked in a retrying send), and give the actors up
    /// to 5 s to let go of the policy.
    pub(super) fn close_transitions(&mut self, stats: &mut TransportStats) {
        if let Some(subscriber) = self.transition_sub.take() {
            while let Ok(Some(sample)) = subscriber.receive() {
                stats.after_end += 1;
                drop(sample);
            }
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        while self.policy_service.dynamic_config().number_of_subscribers() > 0
            && Instant::now() < deadline
        {
            let _ = self.policy_pub.update_connections();
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

pub(super) type TransitionSubscriber = Subscriber<Ipc, runtime::TransitionMsg, ()>;
type RegistrationService =
    PortFactory<Ipc, register::RegisterRequest, (), register::RegisterResponse, ()>;
type RegistrationServer =
    Server<Ipc, register::RegisterRequest, (), register::RegisterResponse, ()>;

/// The run's registration server, which only one learner can hold. A learner killed with
/// -9 left its server behind: node creation removes it, unless another process was
/// removing it at that moment; then wait for it. One still there after that belongs to a
/// live learner: [`DistributedError::LearnerPresent`].
fn claim_run(
    node: &Node<Ipc>,
    service: &RegistrationService,
    run: &RunId,
) -> Result<RegistrationServer, DistributedError> {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        match register::registration_server(service) {
            Ok(server) => return Ok(server),
            Err(ServerRefused::Other(e)) => return Err(e.into()),
            Err(ServerRefused::Taken) if Instant::now() >= deadline => {
                return Err(DistributedError::LearnerPresent {
                    run: run.to_string(),
                });
            }
            Err(ServerRefused::Taken) => {
                let _ = node.blocking_cleanup_dead_nodes(Duration::from_millis(500));
                let _ = service.blocking_cleanup_dead_nodes(Duration::from_millis(500));
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// A publisher of a service that allows one (the policy's, the safety model's), after the
/// resources of dead nodes (a learner killed with -9 left its publisher behind) are gone:
/// node creation removes them, unless another process was removing them at that moment;
/// then wait for it.
fn create_sole_publisher<P>(
    node: &Node<Ipc>,
    clean_service: impl Fn(),
    create: impl Fn() -> Result<P, RuntimeError>,
) -> Result<P, RuntimeError> {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match create() {
            Ok(p) => return Ok(p),
            Err(e) if Instant::now() >= deadline => return Err(e),
            Err(e) => {
                tracing::warn!("{e}; removing dead nodes' resources and retrying");
                let cleaned = node.blocking_cleanup_dead_nodes(Duration::from_millis(500));
                clean_service();
                tracing::info!(
                    cleanups = cleaned.cleanups,
                    failed = cleaned.failed_cleanups,
                    "dead nodes"
                );
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}
