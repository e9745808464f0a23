//! Faults on the env-server side: an env-server killed with -9 mid-run. Its actors wait
//! (keeping their policy), resume when it restarts, and the learner sees every transition
//! exactly once; `--env-wait-s 0` keeps the old exit, and a restarted server with another
//! spec is refused. The release binaries must be built first (see tests/src/lib.rs).

use std::time::{Duration, Instant};

use lcrl_tests::{
    Processes, actor, assert_nothing_left, env_server, evaluations, learner, log_of, run_id,
    small_config, stop_env_server, transport, wait_for_first_evaluation, wait_until,
};

/// What an actor logs once when it loses its env-server, and once when it is back.
const LOST: &str = "gone; waiting for it to restart";
const BACK: &str = "back after";

/// Transitions an actor had sent when it lost the env-server, from its warning.
fn sent_at_loss(log: &str) -> u64 {
    let line = log
        .lines()
        .find(|l| l.contains(LOST))
        .unwrap_or_else(|| panic!("no loss warning in {log}"));
    line.split(" transitions sent")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count of transitions sent in {line:?}"))
}

#[test]
fn actors_wait_for_a_killed_env_server_and_resume_when_it_restarts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let steps = 5000;
    let run = run_id("er");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        &mut learner(Some(&run), steps, 5, &config, &out),
        &dir.path().join("learner.log"),
    );
    let logs: Vec<_> = (0..2)
        .map(|id| dir.path().join(format!("actor{id}.log")))
        .collect();
    for (id, log) in logs.iter().enumerate() {
        procs.spawn(&format!("actor{id}"), &mut actor(&run, id as u64), log);
    }
    wait_for_first_evaluation(&out);
    procs.signal("env-server", "-KILL");
    procs.wait("env-server", Duration::from_secs(5));
    let killed = Instant::now();

    // Both actors noticed (well before the 60 s round-trip timeout) and wait, alive.
    wait_until(
        "both actors noticing the loss",
        Duration::from_secs(10),
        || logs.iter().all(|l| log_of(l).contains(LOST)),
    );
    let noticed = killed.elapsed();
    std::thread::sleep(Duration::from_secs(1).saturating_sub(killed.elapsed()));
    for (id, log) in logs.iter().enumerate() {
        let name = format!("actor{id}");
        assert!(procs.running(&name), "{name} exited: {}", log_of(log));
    }
    // Without transitions the learner makes no progress: once those in flight have landed
    // (how long that takes depends on the machine's load), its evaluations stop.
    let mut evaluated = evaluations(&out);
    wait_until("the learner stalling", Duration::from_secs(30), || {
        std::thread::sleep(Duration::from_millis(1500));
        let now = evaluations(&out);
        std::mem::replace(&mut evaluated, now) == now
    });
    assert!(procs.running("learner"));
    assert!(
        !out.join("summary.json").exists(),
        "the run ended before the env-server was restarted: make it longer"
    );

    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es2.log"),
    );
    let status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(status, 0, "{}", log_of(&dir.path().join("learner.log")));
    for (id, log) in logs.iter().enumerate() {
        assert_eq!(
            procs.wait(&format!("actor{id}"), Duration::from_secs(10)),
            0,
            "actor{id}: {}",
            log_of(log)
        );
    }
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);

    let t = transport(&out);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates), (0, 0));
    assert_eq!(t.received_per_actor.values().sum::<u64>(), steps);
    // Each actor was back and contributed after the restart: the learner took more of its
    // transitions than it had sent when the server was lost.
    for (id, log) in logs.iter().enumerate() {
        let log = log_of(log);
        assert_eq!(log.matches(LOST).count(), 1, "one warning: {log}");
        assert!(
            log.contains(BACK),
            "actor{id} never saw the server back: {log}"
        );
        let before = sent_at_loss(&log);
        let received = t.received_per_actor.get(&(id as u64)).copied().unwrap_or(0);
        assert!(
            received > before,
            "actor{id}: {received} transitions received, {before} sent before the loss"
        );
    }
    eprintln!("the actors noticed the killed env-server within {noticed:?}");
}

#[test]
fn no_wait_exits_at_once_and_a_restarted_server_with_another_spec_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let run = run_id("ew");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    // Long enough never to end here: the test stops it.
    procs.spawn(
        "learner",
        &mut learner(Some(&run), 1_000_000, 6, &config, &out),
        &dir.path().join("learner.log"),
    );
    let log = |id: u64| dir.path().join(format!("actor{id}.log"));
    // actor0 does not wait; actor1 and actor2 wait without limit.
    procs.spawn(
        "actor0",
        actor(&run, 0).args(["--env-wait-s", "0"]),
        &log(0),
    );
    procs.spawn("actor1", &mut actor(&run, 1), &log(1));
    procs.spawn("actor2", &mut actor(&run, 2), &log(2));
    wait_for_first_evaluation(&out);
    procs.signal("env-server", "-KILL");
    procs.wait("env-server", Duration::from_secs(5));

    assert_eq!(procs.wait("actor0", Duration::from_secs(10)), 1);
    let text = log_of(&log(0));
    assert!(
        text.contains(&format!("env-server for 8d in run {run} gone"))
            && text.contains("--env-wait-s 0"),
        "{text}"
    );
    assert!(!text.contains(LOST), "actor0 waited: {text}");

    // A waiting actor stops cleanly on SIGTERM.
    wait_until("the others waiting", Duration::from_secs(10), || {
        log_of(&log(1)).contains(LOST) && log_of(&log(2)).contains(LOST)
    });
    procs.signal("actor2", "-TERM");
    assert_eq!(procs.wait("actor2", Duration::from_secs(5)), 0);

    // A server with another objective is another machine: refused, naming both sides.
    procs.spawn(
        "env-server",
        env_server(&run).args(["--objective", "trip"]),
        &dir.path().join("es2.log"),
    );
    assert_eq!(procs.wait("actor1", Duration::from_secs(10)), 2);
    let text = log_of(&log(1));
    assert!(
        text.contains("before it was lost")
            && text.contains("now serving it")
            && text.contains("objective"),
        "{text}"
    );
    assert!(!text.contains(BACK), "{text}");

    procs.signal("learner", "-TERM");
    procs.wait("learner", Duration::from_secs(10));
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}
