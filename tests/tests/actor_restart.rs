//! Actors that are restarted or stopped mid-run, and the exit status of an interrupted
//! serial learner: env-server, actor and learner processes over iceoryx2 (the release
//! binaries, built first by the README's test command).

use std::process::Command;
use std::time::{Duration, Instant};

use lcrl_proto::RunId;
use lcrl_proto::runtime::TRANSITION_BUFFER;
use lcrl_tests::{
    Processes, assert_nothing_left, env_server, learner, log_of, run_id, small_config,
    stop_env_server, transport, wait_for_first_evaluation, wait_until,
};

/// An actor with a status line every half second (the tests read it).
fn actor(run: &RunId, id: u64) -> Command {
    let mut c = lcrl_tests::actor(run, id);
    c.args(["--status-every-s", "0.5"]);
    c
}

/// Stop the env-server cleanly and check that the run left nothing behind (the release
/// also removes what iceoryx2's cleanup of a killed actor's node leaves).
fn finish(procs: &mut Processes, run: &RunId) {
    stop_env_server(procs, run);
    assert_nothing_left(run);
}

/// The most transitions an actor's status lines say it delivered.
fn delivered(log: &str) -> u64 {
    log.split(" transitions sent")
        .filter_map(|before| before.rsplit(' ').next()?.parse().ok())
        .max()
        .unwrap_or(0)
}

/// The incarnation an actor's log says it joined with.
fn joined_incarnation(log: &str) -> u64 {
    log.split("(incarnation 0x")
        .nth(1)
        .and_then(|rest| rest.split(')').next())
        .and_then(|hex| u64::from_str_radix(hex, 16).ok())
        .unwrap_or_else(|| panic!("no join line in {log}"))
}

#[test]
fn an_actor_restarted_under_its_id_contributes_again_without_gaps_or_duplicates() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let steps = 12_000;
    let run = run_id("ar");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    let log = |name: &str| dir.path().join(format!("{name}.log"));
    procs.spawn("env-server", &mut env_server(&run), &log("env-server"));
    procs.spawn(
        "learner",
        &mut learner(Some(&run), steps, 5, &config, &out),
        &log("learner"),
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &log(&format!("actor{id}")),
        );
    }
    // Mid-run: after the first evaluation (step 500).
    wait_for_first_evaluation(&out);
    let first = joined_incarnation(&log_of(&log("actor0")));
    // Actor 1 pauses, so that the run cannot end before the restarted actor 0 is in it.
    procs.signal("actor1", "-STOP");
    procs.signal("actor0", "-KILL");
    procs.wait("actor0", Duration::from_secs(5));
    assert!(procs.running("learner"), "the run ended before the restart");
    // The same id again: a new process, a new incarnation, sequence numbers from 1.
    procs.spawn("actor0", &mut actor(&run, 0), &log("actor0-restarted"));
    wait_until(
        "the learner taking the restarted actor's transitions",
        Duration::from_secs(60),
        || log_of(&log("learner")).contains("actor 0 restarted"),
    );
    procs.signal("actor1", "-CONT");

    let status = procs.wait("learner", Duration::from_secs(120));
    let learner_log = log_of(&log("learner"));
    assert_eq!(status, 0, "{learner_log}");
    for name in ["actor0", "actor1"] {
        assert_eq!(procs.wait(name, Duration::from_secs(10)), 0, "{name}");
    }
    finish(&mut procs, &run);

    let t = transport(&out);
    assert_eq!(t.inserted, steps);
    assert_eq!(t.received_per_actor.values().sum::<u64>(), steps);
    assert_eq!((t.gaps, t.duplicates, t.refused), (0, 0, 0));
    assert_eq!(t.restarts, 1, "{learner_log}");
    let second = joined_incarnation(&log_of(&log("actor0-restarted")));
    assert_ne!(first, second);
    assert_eq!(t.incarnation.get(&0), Some(&second));
    // The restarted actor's sequence numbers count its own transitions (no gaps): it
    // contributed some, and the killed one had contributed the rest of actor 0's.
    let after_restart = t.last_sequence.get(&0).copied().unwrap_or(0);
    let total = t.received_per_actor.get(&0).copied().unwrap_or(0);
    assert!(after_restart > 0, "no transitions after the restart");
    assert!(
        total > after_restart,
        "actor 0: {total} transitions in all, {after_restart} after the restart"
    );
    assert!(t.received_per_actor.get(&1).is_some_and(|&n| n > 0));
}

#[test]
fn an_actor_stopped_and_continued_mid_send_goes_on_and_loses_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let steps = 12_000;
    let run = run_id("sc");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    let log = |name: &str| dir.path().join(format!("{name}.log"));
    procs.spawn("env-server", &mut env_server(&run), &log("env-server"));
    procs.spawn(
        "learner",
        &mut learner(Some(&run), steps, 6, &config, &out),
        &log("learner"),
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &log(&format!("actor{id}")),
        );
    }
    wait_for_first_evaluation(&out);
    // A stopped learner fills its buffer and blocks the actors' sends. After some 10 000
    // retries (about 10 s with the publisher's backoff) iceoryx2's wait sleeps in
    // `clock_nanosleep`, which a signal interrupts (reported as an internal error): stop
    // and continue actor 0 until that has happened, and once more, then let the learner
    // go on. On a loaded machine the backoff's sleeps overrun and the 10 000 retries take
    // longer: the loop allows for several times the usual 10 s.
    const INTERRUPTED: &str = "a signal interrupted sending transition ";
    const WITHIN: Duration = Duration::from_secs(90);
    procs.signal("learner", "-STOP");
    std::thread::sleep(Duration::from_secs(10));
    let deadline = Instant::now() + WITHIN;
    let mut after = 0;
    while after < 2 {
        assert!(
            Instant::now() < deadline,
            "no send interrupted within {WITHIN:?} after the first 10 s\n{}",
            procs.log_tails()
        );
        procs.signal("actor0", "-STOP");
        std::thread::sleep(Duration::from_millis(100));
        procs.signal("actor0", "-CONT");
        std::thread::sleep(Duration::from_millis(200));
        assert!(
            procs.running("actor0"),
            "actor 0 exited after SIGCONT: {}",
            log_of(&log("actor0"))
        );
        if log_of(&log("actor0")).contains(INTERRUPTED) {
            after += 1;
        }
    }
    // Its status line said what held it.
    let held = log_of(&log("actor0"));
    assert!(
        held.contains("in flight for") && held.contains("held by the learner's full buffer"),
        "{held}"
    );
    let interrupted: u64 = log_of(&log("actor0"))
        .split(INTERRUPTED)
        .nth(1)
        .and_then(|rest| rest.split(';').next())
        .and_then(|n| n.parse().ok())
        .expect("the interrupted transition's number");
    // The learner's subscriber serves the first actor with data first, so while actor 1
    // runs actor 0 may wait to the end of the run; pause actor 1 until actor 0 has
    // delivered a full buffer beyond the interrupted transition, which the learner has
    // then taken.
    procs.signal("actor1", "-STOP");
    procs.signal("learner", "-CONT");
    wait_until(
        "actor 0 delivering after the interruption",
        Duration::from_secs(60),
        || delivered(&log_of(&log("actor0"))) > interrupted + TRANSITION_BUFFER as u64,
    );
    procs.signal("actor1", "-CONT");
    // And once more while the learner runs.
    procs.signal("actor0", "-STOP");
    std::thread::sleep(Duration::from_millis(100));
    procs.signal("actor0", "-CONT");

    let status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(status, 0, "{}", log_of(&log("learner")));
    let actor_log = log_of(&log("actor0"));
    assert_eq!(
        procs.wait("actor0", Duration::from_secs(10)),
        0,
        "{actor_log}"
    );
    assert_eq!(procs.wait("actor1", Duration::from_secs(10)), 0);
    finish(&mut procs, &run);
    assert!(!actor_log.contains("failed"), "{actor_log}");

    let t = transport(&out);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates, t.refused), (0, 0, 0));
    assert_eq!(t.restarts, 0);
    // Actor 0 went on after the signals: the learner inserted the interrupted transition
    // and those after it (its sequence numbers, without gaps, count them).
    assert!(
        t.received_per_actor
            .get(&0)
            .is_some_and(|&n| n > interrupted),
        "{:?}, interrupted at {interrupted}\n{actor_log}",
        t.received_per_actor
    );
}

#[test]
fn an_interrupted_serial_learner_checkpoints_and_exits_130() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let out = dir.path().join("run");
    let log = dir.path().join("learner.log");
    let run = run_id("si");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "learner",
        learner(None, 50_000, 7, &config, &out).args(["--checkpoint-every", "1000000"]),
        &log,
    );
    wait_for_first_evaluation(&out);
    assert!(procs.running("learner"), "the run ended before SIGINT");
    procs.signal("learner", "-INT");
    let status = procs.wait("learner", Duration::from_secs(30));
    let text = log_of(&log);
    assert_eq!(status, 130, "{text}");
    let stopped: u64 = text
        .split("interrupted at step ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no interruption message in {text}"));
    assert!(text.contains("checkpoint written"), "{text}");
    // The checkpoint is where it stopped (the periodic ones are 10⁶ updates apart).
    let state = lcrl_training::checkpoint::read_state(&out).expect("the checkpoint");
    assert_eq!(state.step, stopped);
    assert!((500..50_000).contains(&stopped), "stopped at {stopped}");
}
