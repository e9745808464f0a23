//! `env-server serve` as a separate process, talked to from this test process over iceoryx2:
//! round trips for every problem (compared bit for bit with the simulator run here),
//! concurrent clients, mismatch answers, kill -9 and restart, parallel runs, clean shutdown,
//! stop and continue (Ctrl-Z, fg) of a server and of a client while a reply is awaited.
//! Every test has its own run id; every server is killed by its PID when the test ends.

mod common;

use std::time::Duration;

use common::{Run, Server, TIMEOUT, eventually};
use lcrl_env_server::serve::{EnvService, ServiceConfig};
use lcrl_env_server::simulator::Simulator;
use lcrl_physics::Env;
use lcrl_physics::registry::known_problems;
use lcrl_proto::{
    ClientError, EnvClient, EnvRequest, PROTOCOL_VERSION, RequestKind, RunId, SpecInfo, Status,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The spec the server should publish, built in this process from the same simulator.
fn local_spec(problem: &str) -> SpecInfo {
    let simulator = Simulator::new(problem, None, None).unwrap();
    EnvService::new(simulator, ServiceConfig::default(), 0)
        .unwrap()
        .spec()
        .clone()
}

fn direct_env(problem: &str) -> Box<dyn Env> {
    Simulator::new(problem, None, None)
        .unwrap()
        .make_env(0)
        .unwrap()
}

fn random_action(rng: &mut ChaCha8Rng, spec: &SpecInfo) -> Vec<f64> {
    spec.action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(&l, &h)| rng.random_range(l..=h))
        .collect()
}

#[test]
fn every_problem_round_trips_bit_for_bit_with_the_simulator() {
    let run = Run::new("every");
    // All problems in one run: several env-servers side by side, as deploy starts them.
    let servers: Vec<Server> = known_problems()
        .iter()
        .map(|p| Server::start(&run, p, &[]))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for server in &servers {
        let problem = server.problem.as_str();
        let mut client = server.connect(1);
        let expected = local_spec(problem);
        client
            .spec()
            .check_matches("env-server", &expected, "this test")
            .unwrap();
        assert_eq!(client.spec().protocol_version, PROTOCOL_VERSION);
        let mut env = direct_env(problem);
        for episode in 0..3u64 {
            let reply = client.reset(Some(100 + episode)).unwrap();
            assert_eq!(
                reply.obs,
                env.reset(Some(100 + episode)).unwrap(),
                "{problem}: reset obs"
            );
            for _ in 0..expected.episode_len.min(5) {
                let action = random_action(&mut rng, &expected);
                let reply = client.step(&action).unwrap();
                let step = env.step(&action).unwrap();
                assert_eq!(reply.obs, step.next_obs, "{problem}: next obs");
                assert_eq!(reply.reward, step.reward, "{problem}: reward");
                assert_eq!(
                    reply.observables, step.observables,
                    "{problem}: observables"
                );
                assert_eq!(
                    reply.constraint.to_bits(),
                    step.constraint.to_bits(),
                    "{problem}: constraint"
                );
                assert_eq!(
                    (reply.terminated, reply.truncated),
                    (step.terminated, step.truncated)
                );
            }
        }
        // reset_to a state of the right length round-trips too.
        let state = vec![0.0; expected.state_dim];
        assert_eq!(
            client.reset_to(&state).unwrap().obs,
            env.reset_to(&state).unwrap()
        );
    }
    // Discovery finds every server of the run.
    let mut found = lcrl_env_server::conformance::discover_problems(&run).unwrap();
    let mut all: Vec<String> = known_problems().iter().map(|s| s.to_string()).collect();
    found.sort();
    all.sort();
    assert_eq!(found, all);
}

#[test]
fn pendulum_episode_ends_after_200_steps_and_then_needs_a_reset() {
    let run = Run::new("pend");
    let server = Server::start(&run, "pendulum", &[]);
    let mut client = server.connect(3);
    client.reset(Some(1)).unwrap();
    for n in 1..=200 {
        let reply = client.step(&[0.5]).unwrap();
        assert_eq!(reply.truncated, n == 200, "step {n}");
    }
    match client.step(&[0.5]) {
        Err(ClientError::Refused {
            status: Status::NotReset,
            ..
        }) => {}
        other => panic!("expected NotReset after the episode, got {other:?}"),
    }
    client.reset(None).unwrap();
    client.step(&[0.5]).unwrap();
}

#[test]
fn two_concurrent_clients_each_get_their_own_machine() {
    let run = Run::new("two");
    let server = Server::start(&run, "pendulum", &[]);
    // Each client drives its own pendulum from its own states; each checks every reply
    // against its own direct simulator, which only agrees if the server kept them apart.
    let results: Vec<Result<(), String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = [(11u64, 0.3f64), (12, -2.0)]
            .into_iter()
            .map(|(actor, theta)| {
                let run = &run;
                scope.spawn(move || -> Result<(), String> {
                    let mut client = EnvClient::connect(run, "pendulum", actor, TIMEOUT)
                        .map_err(|e| e.to_string())?;
                    let mut env = direct_env("pendulum");
                    let mut rng = ChaCha8Rng::seed_from_u64(actor);
                    for episode in 0..5 {
                        let state = [theta + episode as f64 * 0.1, 0.0];
                        let got = client.reset_to(&state).map_err(|e| e.to_string())?.obs;
                        if got != env.reset_to(&state).unwrap() {
                            return Err(format!("actor {actor}: reset_to differs"));
                        }
                        for _ in 0..40 {
                            let u = [rng.random_range(-2.0..=2.0)];
                            let reply = client.step(&u).map_err(|e| e.to_string())?;
                            if reply.obs != env.step(&u).unwrap().next_obs {
                                return Err(format!(
                                    "actor {actor}: step differs: another actor's machine?"
                                ));
                            }
                        }
                    }
                    Ok(())
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for r in results {
        r.unwrap();
    }
    let mut watcher = server.connect(99);
    let status = watcher
        .wait_for_status(TIMEOUT, |s| s.steps_served >= 400)
        .unwrap()
        .expect("status");
    assert_eq!(status.steps_served, 400);
    assert!(status.actors >= 2);
}

#[test]
fn version_and_dimension_mismatches_are_refused_naming_both_sides() {
    let run = Run::new("mismatch");
    let server = Server::start(&run, "8d", &[]);
    let mut client = server.connect(1);
    client.reset(None).unwrap();

    let mut envelope = client.next_envelope(RequestKind::Step, client.episode_id());
    envelope.protocol_version = PROTOCOL_VERSION + 1;
    let reply = client
        .request(&EnvRequest::with_values(envelope, &[0.0; 8]).unwrap())
        .unwrap();
    assert_eq!(reply.status, Status::VersionMismatch);
    assert_eq!(
        reply.envelope.protocol_version, PROTOCOL_VERSION,
        "the server says its own version"
    );
    let (ours, theirs) = (
        format!("v{PROTOCOL_VERSION}"),
        format!("v{}", PROTOCOL_VERSION + 1),
    );
    assert!(
        reply.message.contains(&ours) && reply.message.contains(&theirs),
        "{}",
        reply.message
    );

    match client.step(&[0.0; 7]) {
        Err(ClientError::Refused {
            status: Status::WrongDimension,
            message,
            ..
        }) => {
            assert!(
                message.contains("7") && message.contains("8") && message.contains("8d"),
                "{message}"
            );
        }
        other => panic!("expected WrongDimension, got {other:?}"),
    }
    match client.reset_to(&[0.0; 16]) {
        Err(ClientError::Refused {
            status: Status::WrongDimension,
            message,
            ..
        }) => {
            assert!(message.contains("16") && message.contains("8"), "{message}");
        }
        other => panic!("expected WrongDimension, got {other:?}"),
    }
    // The handshake of a learner built for another problem: refused, both sides named.
    let err = client
        .spec()
        .check_matches("env-server 8d", &local_spec("16d"), "learner (16d)")
        .unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("env-server 8d has 8") && text.contains("learner (16d) has 16"),
        "{text}"
    );
    // A client that asks for a problem this run does not serve is told so, not hung.
    let err = EnvClient::connect(&run, "32d", 2, Duration::from_millis(300))
        .err()
        .expect("no 32d server");
    assert!(matches!(err, ClientError::NoServer { .. }), "{err}");
    // The server is unharmed: a good step still works.
    client.step(&[0.0; 8]).unwrap();
}

#[test]
fn kill_9_then_restart_under_the_same_run_id_serves_the_same_client_again() {
    let run = Run::new("kill9");
    let mut first = Server::start(&run, "8d", &[]);
    let mut client = first.connect(1);
    client.reset(Some(1)).unwrap();
    client.step(&[0.0; 8]).unwrap();
    let first_instance = client.spec().server_instance;

    first.signal("-KILL");
    first.wait(TIMEOUT);
    client.set_timeout(Duration::from_millis(300));
    let err = client.step(&[0.0; 8]).unwrap_err();
    assert!(
        matches!(
            err,
            ClientError::Timeout { .. } | ClientError::Disconnected { .. }
        ),
        "a dead server gives a timeout or disconnect, got {err}"
    );

    let second = Server::start(&run, "8d", &[]);
    // The surviving client sees the new server's spec, then serves again after a reset
    // (the new server knows nothing of the old episode).
    eventually(TIMEOUT, || {
        client.refresh_spec().ok().filter(|&changed| changed)
    })
    .unwrap_or_else(|| {
        panic!(
            "no new spec after restart\nserver log:\n{}",
            second.log_text()
        )
    });
    assert_ne!(client.spec().server_instance, first_instance);
    client.set_timeout(TIMEOUT);
    let reply =
        eventually(TIMEOUT, || client.reset(Some(1)).ok()).expect("reset on the restarted server");
    assert_eq!(reply.obs, direct_env("8d").reset(Some(1)).unwrap());
    client.step(&[0.0; 8]).unwrap();
    // A client that arrives after the restart connects as usual.
    let mut late = second.connect(2);
    late.reset(None).unwrap();
    late.step(&[0.1; 8]).unwrap();
}

#[test]
fn parallel_runs_do_not_collide_and_a_second_server_per_problem_is_refused() {
    let (run_a, run_b) = (Run::new("par-a"), Run::new("par-b"));
    let a = Server::start(&run_a, "8d", &["--objective", "heat"]);
    let b = Server::start(&run_b, "8d", &["--objective", "trip"]);
    let (mut ca, mut cb) = (a.connect(1), b.connect(1));
    assert_eq!(ca.spec().objective, "heat");
    assert_eq!(cb.spec().objective, "trip");
    let state = [0.2; 8];
    ca.reset_to(&state).unwrap();
    cb.reset_to(&state).unwrap();
    let (ra, rb) = (ca.step(&[0.3; 8]).unwrap(), cb.step(&[0.3; 8]).unwrap());
    assert_eq!(ra.observables, rb.observables, "same machine, same physics");
    assert_ne!(
        ra.reward, rb.reward,
        "different objectives: each run has its own server"
    );
    // No file of one run carries the other's prefix.
    for f in run_a.leftover_files() {
        assert!(
            !f.to_string_lossy().contains(&run_b.file_prefix()),
            "{}",
            f.display()
        );
    }
    // A second server for the same problem in run a refuses to start.
    let mut dup = Server::start(&run_a, "8d", &[]);
    let status = dup.wait(TIMEOUT);
    assert!(!status.success());
    assert!(
        dup.log_text().contains("already serves"),
        "{}",
        dup.log_text()
    );
    ca.step(&[0.3; 8]).unwrap();
}

/// Start a server, use it, send `signal`, and check the clean exit and that nothing is left.
fn exits_cleanly_on(signal: &str, tag: &str) {
    let run = Run::new(tag);
    assert!(
        run.leftover_files().is_empty(),
        "fresh run id has files: {:?}",
        run.leftover_files()
    );
    let mut server = Server::start(&run, "north-linac", &["--watchdog-ms", "100"]);
    {
        let mut client = server.connect(1);
        client.reset(None).unwrap();
        client.step(&vec![0.0; 197]).unwrap();
        assert!(
            !run.leftover_files().is_empty(),
            "a running server has shared memory"
        );
        // The client's node is dropped here; the server is still alive.
    }
    let _ = run.release();
    server.signal(signal);
    let status = server.wait(TIMEOUT);
    assert!(
        status.success(),
        "{signal}: exit status {status:?}\n{}",
        server.log_text()
    );
    assert!(
        run.leftover_files().is_empty(),
        "{signal}: left behind: {:?}",
        run.leftover_files()
    );
    assert!(
        !run.root_dir().exists(),
        "{signal}: the run's root directory is removed"
    );
    let log = server.log_text();
    assert!(
        log.contains("env-server stopped") && log.contains("steps=1"),
        "{log}"
    );
}

#[test]
fn sigterm_exits_cleanly_leaving_no_shared_memory_files() {
    exits_cleanly_on("-TERM", "term");
}

#[test]
fn ctrl_c_exits_cleanly_leaving_no_shared_memory_files() {
    exits_cleanly_on("-INT", "int");
}

#[test]
fn a_flood_of_bad_requests_is_refused_counted_and_the_server_survives() {
    let run = Run::new("flood");
    let server = Server::start(&run, "8d", &[]);
    let mut client = server.connect(1);
    client.reset(Some(2)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let specials = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e300,
        -1e300,
        f64::MAX,
        1.5,
        -7.0,
    ];
    let mut counted = (0u64, 0u64);
    for _ in 0..2000 {
        let mut action = vec![0.0; 8];
        let bad = specials[rng.random_range(0..specials.len())];
        action[rng.random_range(0..8)] = bad;
        let status = match client.step(&action) {
            Err(ClientError::Refused { status, .. }) => status,
            other => panic!("{bad}: expected a refusal, got {other:?}"),
        };
        if bad.is_finite() {
            assert_eq!(status, Status::OutOfRangeAction);
            counted.1 += 1;
        } else {
            assert_eq!(status, Status::NonFiniteAction);
            counted.0 += 1;
        }
    }
    let status = client
        .wait_for_status(TIMEOUT, |s| {
            s.count(Status::NonFiniteAction) + s.count(Status::OutOfRangeAction) >= 2000
        })
        .unwrap()
        .expect("status");
    assert_eq!(
        (
            status.count(Status::NonFiniteAction),
            status.count(Status::OutOfRangeAction)
        ),
        counted
    );
    assert_eq!(status.steps_served, 0, "nothing applied");
    client.step(&[0.0; 8]).unwrap();
    assert!(
        server.log_text().contains("non_finite_action"),
        "refusals are logged"
    );
}

/// The environment variable that makes [`child_client_waiting_through_stops`] run: it holds
/// the run id of the server to step.
const CHILD_RUN: &str = "LCRL_SERVE_IPC_CHILD_RUN";

/// Ctrl-Z and `fg` while a reply is awaited, on both sides: the server is stopped, so the
/// reply is held back; the client, waiting for it, is stopped and continued three times
/// (after which Linux fails its timed wait with EINTR); then the server goes on. Both
/// used to take the continue as an ending: the server stopped serving, and the client
/// called the server gone.
#[test]
fn stopped_and_continued_processes_go_on_with_the_request_in_flight() {
    use std::io::{BufRead, BufReader, Write};
    use std::process::{Command, Stdio};

    let run = Run::new("stop");
    let server = Server::start(&run, "8d", &[]);
    let mut child = Command::new(std::env::current_exe().expect("the test executable"))
        .args([
            "--exact",
            "child_client_waiting_through_stops",
            "--ignored",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env(CHILD_RUN, run.as_str())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("starting the child client");
    // Killed by its PID whatever happens below.
    struct KillOnDrop(u32);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = Command::new("kill")
                .args(["-KILL", &self.0.to_string()])
                .status();
        }
    }
    let pid = child.id();
    let _kill = KillOnDrop(pid);
    let child_signal = |signal: &str| {
        let ok = Command::new("kill")
            .args([signal, &pid.to_string()])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill {signal} the child client");
    };
    let mut lines = BufReader::new(child.stdout.take().expect("piped stdout")).lines();
    // The harness may print "test NAME ... " on the same line, before the child's word.
    let ready = lines
        .by_ref()
        .map_while(Result::ok)
        .any(|l| l.ends_with("ready"));
    assert!(ready, "the child client did not get ready");

    server.signal("-STOP");
    let mut go = child.stdin.take().expect("piped stdin");
    writeln!(go, "go").expect("telling the child to step");
    drop(go);
    std::thread::sleep(Duration::from_millis(200));
    for _ in 0..3 {
        child_signal("-STOP");
        std::thread::sleep(Duration::from_millis(100));
        child_signal("-CONT");
        std::thread::sleep(Duration::from_millis(100));
    }
    server.signal("-CONT");

    let said: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().expect("waiting for the child client");
    assert!(
        status.success() && said.iter().any(|l| l.contains("stepped twice")),
        "child client: {status}\n{}\nserver log:\n{}",
        said.join("\n"),
        server.log_text()
    );
    // The server still serves.
    let mut client = server.connect(2);
    client.reset(Some(2)).expect("the server still serves");
}

#[test]
#[ignore = "the child process of stopped_and_continued_processes_go_on_with_the_request_in_flight"]
fn child_client_waiting_through_stops() {
    let run = RunId::new(&std::env::var(CHILD_RUN).expect(CHILD_RUN)).expect("a run id");
    let mut client = EnvClient::connect(&run, "8d", 1, TIMEOUT).expect("connecting");
    client.reset(Some(1)).expect("reset");
    let spec = client.spec();
    let action: Vec<f64> = (spec.action_low.iter().zip(&spec.action_high))
        .map(|(lo, hi)| 0.5 * (lo + hi))
        .collect();
    println!("ready");
    let mut go = String::new();
    std::io::stdin().read_line(&mut go).expect("reading stdin");
    // `step` is Ok only for a reply with status Ok.
    client
        .step(&action)
        .expect("the step awaited through the stops");
    client.step(&action).expect("the next step");
    println!("stepped twice");
}
