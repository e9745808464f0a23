//! A minimal env-server for a toy machine, written against `lcrl-proto` alone: the template
//! for a lab's own server (`docs/env-server-protocol.md`, "Writing a real env-server"). It
//! passes the conformance kit (`env-server conformance --run-id ID`); a test checks that.
//!
//! The machine: two knobs `a ∈ [−1, 1]²` whose settings are the observation, an observable
//! "energy" `E = 10 + a0 + 2 a1` that should stay in [9.5, 10.5], reward `−(a0² + a1²)`,
//! one-step episodes. A reset puts the knobs at 0 (or at a given state). It has no watchdog,
//! no change or rate limit and no energy interlock, and polls instead of waiting on events:
//! all optional. What it must do, it does: refuse bad requests, and keep an actor id's
//! machine for the client that first used it while that client's node is alive.
//!
//! `example-env-server --run-id ID` serves problem "toy" until SIGINT/SIGTERM.

use std::collections::HashMap;
use std::error::Error;
use std::time::{Duration, Instant};

use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections;
use lcrl_proto::iceoryx2::prelude::*;
use lcrl_proto::run::service_name;
use lcrl_proto::{
    Band, EnvRequest, EnvResponse, EnvServiceNames, EnvSpecMsg, EnvStatusMsg, Envelope,
    PROTOCOL_VERSION, ProtectionInfo, RequestKind, RunId, SpecInfo, Status, StatusInfo,
    Termination,
};

const PROBLEM: &str = "toy";
const KNOBS: usize = 2;
const BAND: Band = Band {
    observable: 0,
    lower: 9.5,
    upper: 10.5,
    weight: 5.0,
};

/// What the server remembers per actor.
#[derive(Default)]
struct Actor {
    episode: Option<u64>,
    last_sequence: u64,
    knobs: [f64; KNOBS],
    /// The client port and node of the actor id's first client.
    owner: Option<(u128, u128)>,
}

fn spec() -> SpecInfo {
    SpecInfo {
        protocol_version: PROTOCOL_VERSION,
        problem: PROBLEM.into(),
        objective: "reward".into(),
        obs_dim: KNOBS,
        action_dim: KNOBS,
        state_dim: KNOBS,
        observable_names: vec!["energy".into()],
        objective_names: vec!["reward".into()],
        action_low: vec![-1.0; KNOBS],
        action_high: vec![1.0; KNOBS],
        episode_len: 1,
        constraint: BAND,
        table_hash: 0x7079,
        server_instance: u64::from(std::process::id()),
        protection: ProtectionInfo {
            action_tolerance: 0.0,
            max_step_change: None,
            watchdog: None,
            max_change_per_s: None,
            energy_interlock_margin: None,
        },
    }
}

fn refuse(envelope: &Envelope, status: Status, reason: &str) -> EnvResponse {
    EnvResponse::refusal(
        envelope,
        status,
        &format!("example-env-server {PROBLEM}: {reason}"),
    )
}

/// The protocol's rules, in the order the docs give them.
fn answer(
    request: &EnvRequest,
    origin: (u128, u128),
    node_alive: impl Fn(u128) -> bool,
    actors: &mut HashMap<u64, Actor>,
) -> EnvResponse {
    let e = request.envelope;
    if e.protocol_version != PROTOCOL_VERSION {
        let reason = format!(
            "speaks lcrl protocol v{PROTOCOL_VERSION}, the request v{}",
            e.protocol_version
        );
        return refuse(&e, Status::VersionMismatch, &reason);
    }
    let Some(kind) = RequestKind::from_code(e.kind) else {
        return refuse(
            &e,
            Status::UnknownRequest,
            &format!("unknown request kind {}", e.kind),
        );
    };
    let Some(values) = request.values() else {
        return refuse(
            &e,
            Status::WrongDimension,
            &format!("{} values claimed", request.len),
        );
    };
    let actor = actors.entry(e.actor_id).or_default();
    match actor.owner {
        Some((client, node)) if client != origin.0 => {
            if node_alive(node) {
                return refuse(
                    &e,
                    Status::ActorInUse,
                    "this actor id belongs to another, live client",
                );
            }
            // Its client is gone: a new one takes the id and starts afresh.
            *actor = Actor::default();
            actor.owner = Some(origin);
        }
        Some(_) => {}
        None => actor.owner = Some(origin),
    }
    if kind == RequestKind::Step && e.sequence <= actor.last_sequence {
        let reason = format!(
            "sequence {} is not above {}",
            e.sequence, actor.last_sequence
        );
        return refuse(&e, Status::OutOfOrder, &reason);
    }
    actor.last_sequence = e.sequence;
    let mut response = EnvResponse::answer(&e, Status::Ok);
    match kind {
        RequestKind::Reset | RequestKind::ResetTo => {
            let state = if kind == RequestKind::Reset {
                &[0.0; KNOBS][..]
            } else {
                values
            };
            if state.len() != KNOBS {
                let reason = format!(
                    "the state has {} values, this machine's has {KNOBS}",
                    state.len()
                );
                return refuse(&e, Status::WrongDimension, &reason);
            }
            if state.iter().any(|x| !(x.is_finite() && x.abs() <= 1.0)) {
                return refuse(
                    &e,
                    Status::InvalidState,
                    "knob settings must lie in [-1, 1]",
                );
            }
            actor.knobs.copy_from_slice(state);
            actor.episode = Some(e.episode_id);
        }
        RequestKind::Step => {
            match actor.episode {
                None => return refuse(&e, Status::NotReset, "no episode running; reset first"),
                Some(current) if current != e.episode_id => {
                    let reason = format!(
                        "step for episode {}, the current one is {current}",
                        e.episode_id
                    );
                    return refuse(&e, Status::WrongEpisode, &reason);
                }
                Some(_) => {}
            }
            if values.len() != KNOBS {
                let reason = format!(
                    "the action has {} values, this machine takes {KNOBS}",
                    values.len()
                );
                return refuse(&e, Status::WrongDimension, &reason);
            }
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                return refuse(
                    &e,
                    Status::NonFiniteAction,
                    &format!("action[{i}] is not finite"),
                );
            }
            if let Some(i) = values.iter().position(|x| x.abs() > 1.0) {
                return refuse(
                    &e,
                    Status::OutOfRangeAction,
                    &format!("action[{i}] is outside [-1, 1]"),
                );
            }
            // Protection passed: only now does the machine move.
            actor.knobs.copy_from_slice(values);
            let [a0, a1] = actor.knobs;
            let energy = 10.0 + a0 + 2.0 * a1;
            let penalty = if energy > BAND.upper {
                -BAND.weight * (energy - BAND.upper)
            } else if energy < BAND.lower {
                -BAND.weight * (BAND.lower - energy)
            } else {
                0.0
            };
            response.reward[0] = -(a0 * a0 + a1 * a1);
            response.reward_len = 1;
            response.observables[0] = energy;
            response.observables_len = 1;
            response.constraint = penalty;
            response.terminated = 1;
        }
        // Where the knobs are, nothing moved (what a real machine reads off its readbacks).
        RequestKind::Read => {
            let [a0, a1] = actor.knobs;
            response.observables[0] = 10.0 + a0 + 2.0 * a1;
            response.observables_len = 1;
        }
    }
    response.obs[..KNOBS].copy_from_slice(&actor.knobs);
    response.obs_len = KNOBS as u32;
    response
}

fn serve(run: &RunId, termination: &Termination) -> Result<StatusInfo, Box<dyn Error>> {
    let names = EnvServiceNames::new(run, PROBLEM)?;
    let node = run.create_node(NodeBuilder::new())?;
    let step = node
        .service_builder(&service_name(&names.step)?)
        .request_response::<EnvRequest, EnvResponse>()
        .open_or_create()?;
    let server = step.server_builder().create()?;
    let status_publisher = node
        .service_builder(&service_name(&names.status)?)
        .publish_subscribe::<EnvStatusMsg>()
        .history_size(1)
        .open_or_create()?
        .publisher_builder()
        .create()?;
    let spec_publisher = node
        .service_builder(&service_name(&names.spec)?)
        .publish_subscribe::<EnvSpecMsg>()
        .history_size(1)
        .open_or_create()?
        .publisher_builder()
        .create()?;
    // The spec goes out last: once a client sees it, every service above exists.
    spec_publisher.send_copy(spec().encode()?)?;

    let started = Instant::now();
    let mut actors = HashMap::new();
    let mut status = StatusInfo {
        server_instance: spec().server_instance,
        ..StatusInfo::default()
    };
    let mut published: Option<(StatusInfo, Instant)> = None;
    // Ends on SIGINT/SIGTERM.
    while node.wait(Duration::from_millis(1)).is_ok() && !termination.requested() {
        while let Some(request) = server.receive()? {
            let [low, high] = request.payload().client_node;
            let origin = (
                request.origin().value(),
                u128::from(high) << 64 | u128::from(low),
            );
            let alive = |node| lcrl_proto::client::node_alive(&step, node);
            let response = answer(request.payload(), origin, alive, &mut actors);
            status.responses[response.status as usize] += 1;
            if response.status == Status::Ok.code() {
                match RequestKind::from_code(request.payload().envelope.kind) {
                    Some(RequestKind::Step) => status.steps_served += 1,
                    _ => status.resets_served += 1,
                }
            }
            request.send_copy(response)?;
        }
        // Late subscribers get the history only when the publishers update their connections.
        spec_publisher.update_connections()?;
        status_publisher.update_connections()?;
        status.actors = actors.len();
        status.uptime = started.elapsed();
        let due = published.as_ref().is_none_or(|(last, at)| {
            last.responses != status.responses || at.elapsed() >= Duration::from_secs(1)
        });
        if due {
            status_publisher.send_copy(status.encode())?;
            published = Some((status.clone(), Instant::now()));
        }
    }
    Ok(status)
}

fn main() -> Result<(), Box<dyn Error>> {
    lcrl_proto::restrict_new_files_to_owner();
    let run_id = std::env::args()
        .skip_while(|a| a != "--run-id")
        .nth(1)
        .ok_or("usage: example-env-server --run-id ID")?;
    let run = RunId::new(&run_id)?;
    // First, before any thread starts: SIGINT/SIGTERM then set a flag that is never lost.
    let termination = Termination::install()?;
    let status = serve(&run, &termination)?;
    // Our node is gone: remove the run's shared memory if we were its last process.
    run.release()?;
    eprintln!(
        "example-env-server: {} steps, {} refusals",
        status.steps_served,
        status.refusals()
    );
    Ok(())
}
