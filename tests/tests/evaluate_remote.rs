//! `learner train --evaluate-on env-server`: the periodic evaluations are scored on the
//! run's env-server, on a machine of their own, with the same numbers as on the learner's
//! model; and the choice is refused where it cannot hold (serial mode, a resume that
//! changes it).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use lcrl_proto::{EnvClient, RunId, StatusInfo};
use lcrl_tests::{
    Processes, actor, assert_nothing_left, bin, env_server, evaluations, learner, log_of, run_id,
    small_config, stop_env_server, transport, wait_for_first_evaluation, wait_until,
};

/// Resets (and steps) of one evaluation: `configurations` in `SMALL_CONFIG`.
const PER_EVALUATION: u64 = 10;

/// metrics.csv without its updates/s column (wall-clock dependent).
fn metrics(out: &Path) -> Vec<String> {
    let text = log_of(&out.join("metrics.csv"));
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .expect("metrics.csv header")
        .split(',')
        .collect();
    let rate = header
        .iter()
        .position(|&c| c == "updates_per_s")
        .expect("an updates_per_s column");
    std::iter::once(header.join(","))
        .chain(lines.map(|l| {
            let mut fields: Vec<&str> = l.split(',').collect();
            fields.remove(rate);
            fields.join(",")
        }))
        .collect()
}

/// The env-server's counters once its steps served reach `at_least` (every client of the
/// run has exited by then, so they are final).
fn served(run: &RunId, at_least: u64) -> StatusInfo {
    // An id of no actor: reading the status sends no request, so it gets no machine.
    let mut client =
        EnvClient::connect(run, "8d", 7_000, Duration::from_secs(10)).expect("status client");
    client
        .wait_for_status(Duration::from_secs(10), |s| s.steps_served >= at_least)
        .expect("reading the status")
        .unwrap_or_else(|| panic!("the env-server never counted {at_least} steps"))
}

/// One lockstep run with one actor against the running env-server; its run directory.
fn lockstep_run(procs: &mut Processes, run: &RunId, dir: &Path, name: &str, on: &str) {
    let (steps, seed) = (600, 11);
    let out = dir.join(name);
    let log = dir.join(format!("{name}-learner.log"));
    procs.spawn(
        "learner",
        learner(Some(run), steps, seed, &small_config(dir), &out).args([
            "--lockstep",
            "--checkpoint-every",
            "1000",
            "--evaluate-on",
            on,
        ]),
        &log,
    );
    procs.spawn(
        "actor",
        actor(run, 0).arg("--lockstep"),
        &dir.join(format!("{name}-actor.log")),
    );
    assert_eq!(
        procs.wait("learner", Duration::from_secs(120)),
        0,
        "learner: {}",
        log_of(&log)
    );
    assert_eq!(procs.wait("actor", Duration::from_secs(10)), 0);
    let t = transport(&out);
    assert_eq!((t.inserted, t.gaps, t.duplicates), (steps, 0, 0));
}

#[test]
fn evaluations_on_the_env_server_are_served_by_it_and_equal_the_models_bit_for_bit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("ev");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );

    // The same run twice on one env-server: scored on the model, then on the server.
    lockstep_run(&mut procs, &run, dir.path(), "model", "model");
    let model = dir.path().join("model");
    let after_model = served(&run, transport(&model).inserted);
    lockstep_run(&mut procs, &run, dir.path(), "served", "env-server");
    let remote = dir.path().join("served");
    let actor_steps = after_model.steps_served;
    // Scored on the model, the evaluations did not touch the server: only the actor did.
    assert_eq!(actor_steps, transport(&model).inserted);
    let rows = evaluations(&remote) as u64;
    assert!(rows >= 2, "{rows} evaluations");
    let evaluated = rows * PER_EVALUATION;
    let after_served = served(&run, 2 * actor_steps + evaluated);

    // Bit for bit the model's evaluations (and so the serial run's).
    assert_eq!(metrics(&model), metrics(&remote));
    // The served run's actor stepped as the first one did; on top of that the server
    // served exactly the evaluations' resets and steps, on one more machine.
    let steps = after_served.steps_served - after_model.steps_served;
    let resets = after_served.resets_served - after_model.resets_served;
    let model_resets = after_model.resets_served;
    assert_eq!(steps, actor_steps + evaluated, "steps served");
    assert_eq!(resets, model_resets + evaluated, "resets served");
    assert_eq!((after_model.actors, after_served.actors), (1, 2));
    assert_eq!(after_served.refusals(), 0);

    // A resume may not change where evaluations are scored (exit 2, naming the option),
    // and the run directory is left as it was.
    let before = log_of(&remote.join("metrics.csv"));
    let log = dir.path().join("resumed.log");
    procs.spawn(
        "resumed",
        Command::new(bin("learner"))
            .args(["train", "--run-id", run.as_str(), "--steps", "700"])
            .arg("--resume")
            .arg(&remote)
            .args(["--evaluate-on", "model"]),
        &log,
    );
    assert_eq!(procs.wait("resumed", Duration::from_secs(60)), 2);
    let text = log_of(&log);
    assert!(text.contains("evaluate-on: env-server → model"), "{text}");
    assert_eq!(log_of(&remote.join("metrics.csv")), before);

    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}

/// Transitions the actor had sent when it lost the env-server, from its warning
/// ("… N transitions sent; …").
fn sent_at_loss(log: &str) -> u64 {
    log.lines()
        .find(|l| l.contains("gone; waiting for it to restart"))
        .and_then(|l| l.split(" transitions sent").next())
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no loss warning with a count in {log}"))
}

#[test]
fn evaluations_go_on_on_a_restarted_env_server() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("evr");
    let mut procs = Processes::new(&run);
    let (steps, out) = (3000, dir.path().join("run"));
    let learner_log = dir.path().join("learner.log");
    let actor_log = dir.path().join("actor.log");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        learner(Some(&run), steps, 5, &small_config(dir.path()), &out).args([
            "--lockstep",
            "--evaluate-on",
            "env-server",
        ]),
        &learner_log,
    );
    procs.spawn("actor", actor(&run, 0).arg("--lockstep"), &actor_log);
    wait_for_first_evaluation(&out);
    procs.signal("env-server", "-KILL");
    procs.wait("env-server", Duration::from_secs(5));
    // In lockstep the learner cannot go on without the actor, which now waits.
    wait_until(
        "the actor noticing the loss",
        Duration::from_secs(10),
        || log_of(&actor_log).contains("gone; waiting for it to restart"),
    );
    assert!(
        !out.join("summary.json").exists(),
        "the run ended before the env-server was killed: make it longer"
    );
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es2.log"),
    );
    let status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(status, 0, "learner: {}", log_of(&learner_log));
    assert_eq!(procs.wait("actor", Duration::from_secs(10)), 0);

    // Every evaluation is in metrics.csv once, in order.
    let scored: Vec<u64> = metrics(&out)
        .iter()
        .skip(1)
        .map(|row| {
            row.split(',')
                .next()
                .and_then(|s| s.parse().ok())
                .expect("a step")
        })
        .collect();
    assert_eq!(
        scored,
        (1..=steps / 500).map(|k| k * 500).collect::<Vec<_>>()
    );
    // The restarted server served the actor's steps after the loss and, beyond them, whole
    // evaluations (at least the final one): the learner's evaluations moved to it.
    let after_loss = steps - sent_at_loss(&log_of(&actor_log));
    let served = served(&run, after_loss + PER_EVALUATION);
    let evaluation_steps = served.steps_served - after_loss;
    assert!(
        evaluation_steps >= PER_EVALUATION && evaluation_steps.is_multiple_of(PER_EVALUATION),
        "{evaluation_steps} evaluation steps on the restarted server"
    );
    assert!(evaluation_steps / PER_EVALUATION <= scored.len() as u64);

    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}

#[test]
fn an_evaluation_cut_short_by_a_lost_env_server_is_scored_again_on_its_successor() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Long evaluations, so that the server is stopped inside one.
    let per_evaluation = 10_000u64;
    let text = lcrl_tests::SMALL_CONFIG.replace(
        "configurations = 10",
        &format!("configurations = {per_evaluation}"),
    );
    assert_ne!(text, lcrl_tests::SMALL_CONFIG, "SMALL_CONFIG changed");
    let config = dir.path().join("long-evaluations.toml");
    std::fs::write(&config, text).expect("writing the config");
    let (steps, seed) = (1000, 9);
    let run = run_id("evk");
    let mut procs = Processes::new(&run);
    let serial = dir.path().join("serial");
    let status = learner(None, steps, seed, &config, &serial)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("serial learner");
    assert!(status.success());

    let out = dir.path().join("run");
    let learner_log = dir.path().join("learner.log");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        learner(Some(&run), steps, seed, &config, &out).args([
            "--lockstep",
            "--evaluate-on",
            "env-server",
        ]),
        &learner_log,
    );
    procs.spawn(
        "actor",
        actor(&run, 0).arg("--lockstep"),
        &dir.path().join("actor.log"),
    );
    // The evaluation at step 500 is under way once the server has served well more steps
    // than the actor can have taken (at most 501 before it); stop the server inside it.
    let mut client =
        EnvClient::connect(&run, "8d", 7_000, Duration::from_secs(10)).expect("status client");
    let inside = 501 + per_evaluation / 10;
    client
        .wait_for_status(Duration::from_secs(60), |s| s.steps_served >= inside)
        .expect("reading the status")
        .unwrap_or_else(|| panic!("the first evaluation never started"));
    drop(client);
    // Stopped, not killed: a request in flight to a killed server is only given up after
    // the learner's round-trip timeout (a minute), too long for a test.
    stop_env_server(&mut procs, &run);
    wait_until(
        "the learner noticing the loss",
        Duration::from_secs(30),
        || log_of(&learner_log).contains("evaluation at step 500: env-server 8d"),
    );
    assert_eq!(evaluations(&out), 0, "the cut evaluation was logged");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es2.log"),
    );
    let status = procs.wait("learner", Duration::from_secs(120));
    let log = log_of(&learner_log);
    assert_eq!(status, 0, "learner: {log}");
    assert_eq!(procs.wait("actor", Duration::from_secs(10)), 0);
    assert!(
        log.contains("scoring the evaluation at step 500 again"),
        "{log}"
    );

    // Scored again from its first configuration, not patched: the serial run's numbers.
    let (ours, theirs) = (metrics(&out), metrics(&serial));
    assert_eq!(ours.len(), 3, "{ours:?}");
    assert_eq!(ours[..2], theirs[..2]);
    // The successor served both evaluations whole, and the actor's remaining steps (after
    // its step 501, or from it had that round trip been cut too).
    let served = served(&run, 2 * per_evaluation).steps_served;
    assert!(
        (2 * per_evaluation + 499..=2 * per_evaluation + 500).contains(&served),
        "{served} steps served by the restarted env-server"
    );

    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);
}

#[test]
fn serial_mode_refuses_evaluating_on_an_env_server_naming_the_flag() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("run");
    let output = learner(None, 200, 1, &small_config(dir.path()), &out)
        .args(["--evaluate-on", "env-server"])
        .stdout(Stdio::null())
        .output()
        .expect("serial learner");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("--evaluate-on env-server"), "{stderr}");
    assert!(!out.join("metrics.csv").exists(), "a run was started");
}
