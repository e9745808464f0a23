//! No silent hangs: a learner whose actors are all gone says so and, with `--actor-wait-s`,
//! ends with an error naming them; an actor whose request the env-server refuses resets and
//! carries on, and gives up only after `--max-consecutive-refusals` refusals in a row. The
//! release binaries must be built first (see tests/src/lib.rs).

use std::process::Command;
use std::time::Duration;

use lcrl_tests::{
    Processes, actor, assert_nothing_left, bin, env_server, learner, log_of, run_id, small_config,
    stop_env_server, wait_for_first_evaluation, wait_until,
};

#[test]
fn a_learner_whose_actors_are_all_gone_says_so_and_gives_up_after_actor_wait() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let run = run_id("ag");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    let log = dir.path().join("learner.log");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    // Longer than the test: only the dead actors can end it. The status line comes every
    // 5 s, so the wait sees at least one.
    procs.spawn(
        "learner",
        learner(Some(&run), 1_000_000, 2, &config, &out).args(["--actor-wait-s", "7"]),
        &log,
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &dir.path().join(format!("actor{id}.log")),
        );
    }
    wait_for_first_evaluation(&out);
    wait_until(
        "a status line with both actors",
        Duration::from_secs(30),
        || log_of(&log).contains("2 actors alive"),
    );
    for id in [0, 1] {
        procs.signal(&format!("actor{id}"), "-KILL");
        procs.wait(&format!("actor{id}"), Duration::from_secs(5));
    }
    let status = procs.wait("learner", Duration::from_secs(60));
    let text = log_of(&log);
    assert_eq!(status, 1, "{text}");
    assert!(text.contains("0 actors alive, waiting since "), "{text}");
    assert!(text.contains("gone: actor 0, 1"), "{text}");
    assert!(
        text.contains("no live actor for 7s (--actor-wait-s); actors gone: 0, 1"),
        "{text}"
    );
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}

/// The env-server (with `server_args`) and learner of a pendulum run of `steps` (200-step
/// episodes: a pause lands inside one); the run directory.
fn pendulum(
    dir: &std::path::Path,
    run: &lcrl_proto::RunId,
    procs: &mut Processes,
    server_args: &[&str],
    steps: u64,
) -> std::path::PathBuf {
    let config = small_config(dir);
    let out = dir.join("run");
    procs.spawn(
        "env-server",
        Command::new(bin("env-server"))
            .args(["serve", "--problem", "pendulum", "--run-id", run.as_str()])
            .args(server_args),
        &dir.join("es.log"),
    );
    procs.spawn(
        "learner",
        Command::new(bin("learner"))
            .args(["train", "--problem", "pendulum", "--agent", "td3"])
            .args(["--steps", &steps.to_string(), "--seed", "1"])
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(&out)
            .args(["--run-id", run.as_str()]),
        &dir.join("learner.log"),
    );
    out
}

fn pendulum_actor(run: &lcrl_proto::RunId) -> Command {
    let mut c = Command::new(bin("actor"));
    c.args(["--run-id", run.as_str(), "--problem", "pendulum"]);
    c
}

#[test]
fn an_actor_whose_step_is_refused_resets_and_carries_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("rf");
    let mut procs = Processes::new(&run);
    let out = pendulum(
        dir.path(),
        &run,
        &mut procs,
        &["--watchdog-ms", "150"],
        4000,
    );
    let actor_log = dir.path().join("actor.log");
    procs.spawn("actor", &mut pendulum_actor(&run), &actor_log);
    wait_for_first_evaluation(&out);
    // Paused past the watchdog mid-episode: the server restores the machine, and the
    // actor's next step is refused (watchdog_restored).
    for _ in 0..3 {
        procs.signal("actor", "-STOP");
        std::thread::sleep(Duration::from_millis(600));
        procs.signal("actor", "-CONT");
        std::thread::sleep(Duration::from_millis(300));
    }
    assert_eq!(
        procs.wait("learner", Duration::from_secs(180)),
        0,
        "{}",
        procs.log_tails()
    );
    assert_eq!(
        procs.wait("actor", Duration::from_secs(10)),
        0,
        "{}",
        procs.log_tails()
    );
    let text = log_of(&actor_log);
    assert!(
        text.contains("watchdog_restored") && text.contains("resetting and carrying on"),
        "no refused step survived: {text}"
    );
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}

#[test]
fn an_actor_refused_every_time_gives_up_after_the_limit_naming_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("rg");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    // Actor id 0's machine belongs to this live client: every request of the actor below,
    // which takes the same id, is refused (ActorInUse), and nothing is applied.
    let mut owner = lcrl_proto::EnvClient::connect(&run, "8d", 0, Duration::from_secs(20))
        .expect("the owner's client");
    owner.reset(None).expect("the owner's reset");
    let config = small_config(dir.path());
    procs.spawn(
        "learner",
        &mut learner(Some(&run), 4000, 1, &config, &dir.path().join("run")),
        &dir.path().join("learner.log"),
    );
    let actor_log = dir.path().join("actor.log");
    procs.spawn(
        "actor",
        actor(&run, 0).args(["--max-consecutive-refusals", "4"]),
        &actor_log,
    );
    assert_eq!(
        procs.wait("actor", Duration::from_secs(60)),
        1,
        "{}",
        log_of(&actor_log)
    );
    let text = log_of(&actor_log);
    assert!(
        text.contains("refused 4 requests in a row (--max-consecutive-refusals)"),
        "{text}"
    );
    // The three before gave a reset and another try each.
    assert_eq!(
        text.matches("resetting and carrying on").count(),
        3,
        "{text}"
    );
    drop(owner);
    procs.signal("learner", "-TERM");
    procs.wait("learner", Duration::from_secs(30));
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}

/// A learner waiting for an env-server that is not there yet stops on SIGTERM at once,
/// with the status of an interrupted run (130), rather than waiting out its timeout.
#[test]
fn a_learner_waiting_for_its_env_server_stops_on_sigterm_with_130() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("ws");
    let mut child = Command::new(bin("learner"))
        .current_dir(dir.path())
        .args(["train", "--run-id", run.as_str(), "--steps", "1000"])
        .args(["--out", "run"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("learner");
    // Past its set-up, into the wait for the server's spec.
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        child.try_wait().expect("try_wait").is_none(),
        "the learner ended early"
    );
    let sent = std::time::Instant::now();
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let status = loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            break status;
        }
        if sent.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("the learner ignored SIGTERM for 10 s while waiting for its env-server");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let waited = sent.elapsed();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().expect("stderr"), &mut err).ok();
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(
        waited < Duration::from_secs(2),
        "stopped {waited:?} after SIGTERM: {err}"
    );
}
