//! What the learner admits, and who may join a run: transitions of a foreign or broken
//! sender injected into a live run are refused by reason and never inserted (training ends
//! converged with finite weights); a second actor claiming a live actor's id and a second
//! learner on the run are refused with exit status 2, naming what is taken. The release
//! binaries must be built first (see tests/src/lib.rs).

use std::collections::BTreeMap;
use std::time::Duration;

use lcrl_proto::register;
use lcrl_proto::runtime::{self, RUNTIME_VERSION, RuntimeServiceNames, TransitionMsg};
use lcrl_proto::{EnvClient, RunId};
use lcrl_tests::{
    Processes, actor, assert_nothing_left, env_server, learner, log_of, run_id, stop_env_server,
    transport, wait_for_first_evaluation, workspace_root,
};

/// The quick 8d setting run_local.rs converges with (Sparse-LC-TD3, heat, 5000 steps, a
/// 0.2 MeV training margin; 2 actors, seed 0).
const QUICK: &str = "deploy/configs/quick-8d.toml";
const QUICK_STEPS: u64 = 5000;

/// A test-only sender on the run's transition service, speaking the wire format.
struct Injector {
    names: RuntimeServiceNames,
    publisher: lcrl_proto::iceoryx2::port::publisher::Publisher<
        lcrl_proto::iceoryx2::prelude::ipc::Service,
        TransitionMsg,
        (),
    >,
    ready:
        lcrl_proto::iceoryx2::port::notifier::Notifier<lcrl_proto::iceoryx2::prelude::ipc::Service>,
    node: lcrl_proto::iceoryx2::prelude::Node<lcrl_proto::iceoryx2::prelude::ipc::Service>,
    /// A well-formed transition of the run's dimensions, to spoil one field at a time.
    template: TransitionMsg,
    sent: u64,
}

impl Injector {
    fn new(run: &RunId) -> Self {
        let names = RuntimeServiceNames::new(run);
        let node = runtime::run_node(run).expect("node");
        let service = runtime::transition_service(&node, &names).expect("transition service");
        let publisher = runtime::transition_publisher(&service).expect("publisher");
        let ready = runtime::notifier(&node, &names.transitions_ready).expect("notifier");
        // The run's dimensions, from the env-server's spec (no request is sent).
        let spec = EnvClient::connect(run, "8d", u64::MAX - 7, Duration::from_secs(30))
            .expect("the env-server's spec")
            .spec()
            .clone();
        let mut template = TransitionMsg::zeroed();
        let obs = vec![0.5; spec.obs_dim];
        let view = runtime::TransitionView {
            obs: &obs,
            action: &vec![0.0; spec.action_dim],
            reward: &vec![-1.0; spec.objective_names.len()],
            next_obs: &obs,
            done: 1.0,
            observables: &vec![0.0; spec.observable_names.len()],
            alpha: &[],
        };
        template
            .fill(0, 0, &view)
            .expect("a transition of the run's shape");
        Self {
            names,
            publisher,
            ready,
            node,
            template,
            sent: 0,
        }
    }

    fn send(&mut self, msg: TransitionMsg) {
        // A transition no learner took would not be refused by one: the count would lie.
        let delivered = self.publisher.send_copy(msg).expect("send");
        assert_eq!(
            delivered, 1,
            "the learner did not take the injected transition"
        );
        let _ = self.ready.notify();
        self.sent += 1;
    }
}

fn finite_weights(path: &std::path::Path) -> usize {
    let bytes = std::fs::read(path).expect("checkpoint.safetensors");
    let tensors = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let mut values = 0;
    for (name, view) in tensors.tensors() {
        assert_eq!(view.dtype(), safetensors::Dtype::F32, "{name}");
        for chunk in view.data().chunks_exact(4) {
            let x = f32::from_le_bytes(chunk.try_into().expect("4 bytes"));
            assert!(x.is_finite(), "tensor {name} holds {x}");
            values += 1;
        }
    }
    values
}

#[derive(serde::Deserialize)]
struct FinalEval {
    in_band: f64,
}

#[derive(serde::Deserialize)]
struct Summary {
    converged: bool,
    final_eval: FinalEval,
}

#[test]
fn foreign_and_broken_transitions_are_refused_by_reason_and_so_are_a_second_actor_and_learner() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = workspace_root().join(QUICK);
    let run = run_id("tv");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        &mut learner(Some(&run), QUICK_STEPS, 0, &config, &out),
        &dir.path().join("learner.log"),
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &dir.path().join(format!("actor{id}.log")),
        );
    }
    wait_for_first_evaluation(&out);

    // A second actor with a live actor's id: refused at registration, before it has sent
    // the env-server a request, with exit status 2 naming the id.
    let twin_log = dir.path().join("twin.log");
    procs.spawn("twin", &mut actor(&run, 0), &twin_log);
    // A second learner on the run: refused before it writes anything.
    let second_out = dir.path().join("second");
    let second_log = dir.path().join("second.log");
    procs.spawn(
        "second learner",
        &mut learner(Some(&run), QUICK_STEPS, 0, &config, &second_out),
        &second_log,
    );

    // Injected while the run trains: a registered sender's broken transitions, and
    // transitions of no registered sender, of another version and of another layout.
    let mut inject = Injector::new(&run);
    let names = inject.names.clone();
    let (id, incarnation) = (77, runtime::incarnation());
    let token = register::register(
        &inject.node,
        &names,
        run.as_str(),
        id,
        incarnation,
        Duration::from_secs(30),
        || true,
    )
    .expect("the injector registers")
    .token;
    let mut sequence = 0;
    let mut registered = |inject: &Injector| {
        sequence += 1;
        let mut m = inject.template;
        (m.actor_id, m.incarnation, m.token, m.sequence) = (id, incarnation, token, sequence);
        m
    };
    let mut expected = BTreeMap::new();
    let mut count = |reason: &str, n: u64| *expected.entry(reason.to_string()).or_insert(0) += n;
    for _ in 0..3 {
        let mut m = registered(&inject);
        m.reward[0] = f32::NAN;
        inject.send(m);
    }
    for _ in 0..2 {
        let mut m = registered(&inject);
        m.observables[0] = f32::NAN;
        inject.send(m);
    }
    let mut m = registered(&inject);
    m.next_obs[1] = f32::INFINITY;
    inject.send(m);
    count("non_finite", 6);
    for a in [1.5, -1.01, 100.0] {
        let mut m = registered(&inject);
        m.action[0] = a;
        inject.send(m);
    }
    count("out_of_bounds", 3);
    // Finite but huge, as a lab readback gone wrong or a hostile sender: the probe's 3e38
    // in the reward, the observables and the state.
    for field in 0..3 {
        let mut m = registered(&inject);
        match field {
            0 => m.reward[0] = -3e38,
            1 => m.observables[1] = 3e38,
            _ => m.obs[0] = 2e7,
        }
        inject.send(m);
    }
    count("too_large", 3);
    for _ in 0..3 {
        let mut m = registered(&inject);
        m.protocol_version = 7;
        m.reward[0] = f32::NAN;
        inject.send(m);
    }
    assert_ne!(RUNTIME_VERSION, 7);
    count("version", 3);
    let mut m = registered(&inject);
    m.obs_len += 1;
    inject.send(m);
    let mut m = registered(&inject);
    m.done = 0.5;
    inject.send(m);
    count("layout", 2);
    // The registered sender's version- and layout-refused transitions still account for
    // their sequence numbers: the next one it sends (refused too, for its NaN) shows no gap.
    let mut m = registered(&inject);
    m.reward[0] = f32::NAN;
    inject.send(m);
    count("non_finite", 1);
    // No registration: actor 999 with no token; the injector's id with a wrong token, and
    // with its token but another incarnation.
    for s in 1..=4 {
        let mut m = inject.template;
        (m.actor_id, m.incarnation, m.sequence) = (999, 1, s);
        inject.send(m);
    }
    let mut m = registered(&inject);
    m.token ^= 1;
    inject.send(m);
    let mut m = registered(&inject);
    m.incarnation += 1;
    inject.send(m);
    count("unregistered", 6);

    assert_eq!(
        procs.wait("twin", Duration::from_secs(60)),
        2,
        "{}",
        log_of(&twin_log)
    );
    let twin = log_of(&twin_log);
    assert!(
        twin.contains("actor id 0 of run") && twin.contains("is in use by a live actor"),
        "{twin}"
    );
    assert_eq!(
        procs.wait("second learner", Duration::from_secs(60)),
        2,
        "{}",
        log_of(&second_log)
    );
    let second = log_of(&second_log);
    assert!(
        second.contains(&format!("run {run} already has a learner")),
        "{second}"
    );
    assert!(!second.contains("ExceedsMaxSupported"), "{second}");
    assert!(
        !second_out.exists(),
        "the second learner left {}",
        second_out.display()
    );

    let status = procs.wait("learner", Duration::from_secs(240));
    assert_eq!(status, 0, "{}", procs.log_tails());
    for id in [0, 1] {
        assert_eq!(
            procs.wait(&format!("actor{id}"), Duration::from_secs(10)),
            0
        );
    }
    drop(inject);
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);

    let t = transport(&out);
    let injected: u64 = expected.values().sum();
    assert_eq!(t.refused_by_reason, expected, "{t:?}");
    assert_eq!(t.refused, injected);
    // Nothing of the injector's was inserted; every step is an actor's.
    assert_eq!(t.inserted, QUICK_STEPS);
    assert_eq!(
        t.received_per_actor.keys().copied().collect::<Vec<_>>(),
        vec![0, 1]
    );
    assert_eq!((t.gaps, t.duplicates), (0, 0), "{t:?}");
    assert_eq!(
        t.registry.key, 0,
        "transport.json shows no registration key"
    );
    assert!(finite_weights(&out.join("checkpoint.safetensors")) > 0);
    let text = std::fs::read_to_string(out.join("summary.json")).expect("summary.json");
    let summary: Summary = serde_json::from_str(&text).expect("summary.json parses");
    assert!(summary.converged, "not converged: {text}");
    assert_eq!(summary.final_eval.in_band, 1.0);
}
