//! A learner killed with -9 and resumed from its checkpoint (`learner train --run-id R
//! --resume DIR`): it continues at the checkpoint's step and update counts, publishes the
//! checkpoint's weights first under the checkpoint's version, the actors that outlived it
//! reconnect, and the run ends complete — every step inserted once, no gap, no duplicate,
//! the transitions that died with the killed learner counted apart.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use lcrl_proto::RunId;
use lcrl_tests::{
    Processes, actor, assert_nothing_left, bin, env_server, log_of, run_id, small_config,
    stop_env_server, transport, wait_for_first_evaluation, wait_until,
};
use lcrl_training::checkpoint;

const STEPS: u64 = 8000;
/// The small configuration's warm-up and evaluation period (see `SMALL_CONFIG`).
const WARMUP: u64 = 100;
const EVAL_EVERY: u64 = 500;
const CHECKPOINT_EVERY: &str = "500";

/// A fresh learner of the run (seed 5), checkpointing every [`CHECKPOINT_EVERY`] updates.
fn learner(run: &RunId, steps: u64, config: &Path, out: &Path) -> Command {
    let mut c = lcrl_tests::learner(Some(run), steps, 5, config, out);
    c.args(["--checkpoint-every", CHECKPOINT_EVERY]);
    c
}

/// A learner resuming the run in `out` (its configuration comes from the checkpoint).
fn resumed_learner(run: &RunId, out: &Path) -> Command {
    let mut c = Command::new(bin("learner"));
    c.args(["train", "--run-id", run.as_str()]);
    c.arg("--resume").arg(out);
    c.args(["--checkpoint-every", CHECKPOINT_EVERY]);
    c
}

/// The `step` column of `metrics.csv`, and its rows by step.
fn metrics(out: &Path) -> (Vec<u64>, BTreeMap<u64, String>) {
    let text = log_of(&out.join("metrics.csv"));
    let mut steps = Vec::new();
    let mut rows = BTreeMap::new();
    for line in text.lines().skip(1) {
        let step: u64 = line
            .split(',')
            .next()
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("bad metrics row {line:?}"));
        steps.push(step);
        rows.insert(step, line.to_string());
    }
    (steps, rows)
}

/// FNV-1a 64 of the values' little-endian bytes (what the learner logs of its weights).
fn fnv1a(values: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in values.iter().flat_map(|x| x.to_le_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Version, step and weights hash of a learner log's "first policy published" line.
fn first_policy(log: &str) -> (u64, u64, u64) {
    let line = log
        .lines()
        .find(|l| l.contains("first policy published"))
        .unwrap_or_else(|| panic!("no first-policy line in {log}"));
    let after = |key: &str| {
        line.split(key)
            .nth(1)
            .and_then(|rest| rest.split([',', ' ']).next())
            .unwrap_or_else(|| panic!("no {key:?} in {line}"))
            .to_string()
    };
    let number = |key: &str| -> u64 {
        after(key)
            .parse()
            .unwrap_or_else(|_| panic!("bad {key:?} in {line}"))
    };
    let hash = after("weights FNV-1a ");
    let hash = u64::from_str_radix(hash.trim_start_matches("0x"), 16)
        .unwrap_or_else(|_| panic!("bad hash in {line}"));
    (number("version "), number("step "), hash)
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_with_its_weights_and_counts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let run = run_id("rs");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    let log = |name: &str| dir.path().join(format!("{name}.log"));

    procs.spawn("env-server", &mut env_server(&run), &log("env-server"));
    procs.spawn(
        "learner",
        &mut learner(&run, STEPS, &config, &out),
        &log("learner1"),
    );
    for id in [0, 1] {
        procs.spawn(
            &format!("actor{id}"),
            &mut actor(&run, id),
            &log(&format!("actor{id}")),
        );
    }

    // A checkpoint on disk, and training past it (an evaluation row after its step).
    let state_file = out.join(checkpoint::STATE_FILE);
    wait_until("a checkpoint", Duration::from_secs(60), || {
        state_file.exists()
    });
    let early = checkpoint::read_state(&out)
        .expect("the first checkpoint reads")
        .step;
    wait_until(
        "an evaluation after the first checkpoint",
        Duration::from_secs(60),
        || metrics(&out).0.last().is_some_and(|&s| s > early),
    );
    assert!(
        procs.running("learner"),
        "the run ended before the kill: {}",
        log_of(&log("learner1"))
    );
    procs.signal("learner", "-KILL");
    procs.wait("learner", Duration::from_secs(5));

    // What the resumed learner must continue from: the last checkpoint the kill left.
    let state = checkpoint::read_state(&out).expect("the killed learner's checkpoint reads");
    let ckpt = state.runtime.as_ref().expect("a distributed checkpoint");
    assert!(
        state.step >= early && state.step < STEPS,
        "step {}",
        state.step
    );
    assert_eq!(ckpt.policy_version, state.updates);
    assert_eq!(state.updates, state.step - WARMUP + 1);
    assert_eq!(ckpt.transport.inserted, state.step);
    let ckpt_weights = state
        .agent
        .tensors
        .iter()
        .find(|t| t.name == "actor")
        .expect("the policy in the checkpoint")
        .values
        .clone();
    let (_, rows_before) = metrics(&out);

    procs.spawn(
        "learner",
        &mut resumed_learner(&run, &out),
        &log("learner2"),
    );
    let status = procs.wait("learner", Duration::from_secs(180));
    let learner_log = log_of(&log("learner2"));
    assert_eq!(status, 0, "resumed learner: {learner_log}");
    assert!(
        learner_log.contains(&format!("at step {}:", state.step)),
        "no resume line at step {}: {learner_log}",
        state.step
    );
    // The first policy out: the checkpoint's weights under its version, and not the
    // weights a fresh learner of this configuration starts from (the killed one's first).
    let (version, step, weights) = first_policy(&learner_log);
    assert_eq!((version, step), (state.updates, state.step));
    assert_eq!(
        weights,
        fnv1a(&ckpt_weights),
        "first policy: not the checkpoint's"
    );
    let (fresh_version, _, fresh_weights) = first_policy(&log_of(&log("learner1")));
    assert_eq!(fresh_version, 0);
    assert_ne!(
        weights, fresh_weights,
        "the resumed learner started from fresh weights"
    );
    for id in [0, 1] {
        let name = format!("actor{id}");
        assert_eq!(
            procs.wait(&name, Duration::from_secs(15)),
            0,
            "{name}: {}",
            log_of(&log(&name))
        );
    }
    stop_env_server(&mut procs, &run);
    // Nothing is left, not even the killed learner's node files: the run's last release
    // also removes what iceoryx2's cleanup of a dead node leaves when it stops half-way.
    assert_nothing_left(&run);

    // Every step inserted once; every sequence number either inserted or lost with the
    // killed learner; the resume recorded at the checkpoint's step.
    let t = transport(&out);
    assert_eq!(t.inserted, STEPS);
    assert_eq!((t.gaps, t.duplicates, t.refused), (0, 0, 0));
    assert_eq!(t.resumed_from, vec![state.step]);
    assert_eq!(t.received_per_actor.values().sum::<u64>(), STEPS);
    assert!(
        t.lost_at_restart > 0,
        "the killed learner took nothing with it?"
    );
    assert_eq!(
        t.last_sequence.values().sum::<u64>(),
        t.inserted + t.lost_at_restart,
        "{t:?}"
    );
    assert_eq!(t.received_per_actor.keys().count(), 2);
    eprintln!(
        "killed after step {} of {STEPS}, resumed from the checkpoint at step {} (policy \
         version {}); {} transitions died with the killed learner",
        rows_before.keys().last().copied().unwrap_or(0),
        state.step,
        state.updates,
        t.lost_at_restart
    );

    // metrics.csv continues: each evaluation step once, the rows up to the checkpoint
    // those of the killed learner.
    let (steps, rows) = metrics(&out);
    let expected: Vec<u64> = (1..=STEPS / EVAL_EVERY).map(|k| k * EVAL_EVERY).collect();
    assert_eq!(steps, expected);
    for (step, row) in rows_before.range(..=state.step) {
        assert_eq!(&rows[step], row, "row {step} changed");
    }

    // The update count went on from the checkpoint's, not from zero.
    let summary: serde_json::Value =
        serde_json::from_str(&log_of(&out.join("summary.json"))).expect("summary.json");
    assert_eq!(summary["steps"], STEPS);
    assert_eq!(summary["updates"], STEPS - WARMUP + 1);
    let last = checkpoint::read_state(&out).expect("the final checkpoint");
    assert_eq!((last.step, last.updates), (STEPS, STEPS - WARMUP + 1));
}

#[test]
fn an_interrupted_learner_checkpoints_where_it_stopped_and_resumes_there() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let steps = 6000;
    let run = run_id("it");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    let log = |name: &str| dir.path().join(format!("{name}.log"));
    procs.spawn("env-server", &mut env_server(&run), &log("env-server"));
    procs.spawn(
        "learner",
        &mut learner(&run, steps, &config, &out),
        &log("learner1"),
    );
    procs.spawn("actor0", &mut actor(&run, 0), &log("actor0"));

    wait_for_first_evaluation(&out);
    assert!(procs.running("learner"), "the run ended before SIGTERM");
    procs.signal("learner", "-TERM");
    let status = procs.wait("learner", Duration::from_secs(30));
    let first_log = log_of(&log("learner1"));
    assert_eq!(status, 130, "interrupted learner: {first_log}");
    // The checkpoint is the state where the learner stopped, not the last periodic one.
    let stopped: u64 = first_log
        .split("interrupted at step ")
        .nth(1)
        .and_then(|rest| rest.split(':').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no interruption line in {first_log}"));
    let state = checkpoint::read_state(&out).expect("the interrupted learner's checkpoint");
    assert_eq!(state.step, stopped);
    assert!(stopped < steps);
    assert_eq!(state.updates, stopped.saturating_sub(WARMUP - 1));

    procs.spawn(
        "learner",
        &mut resumed_learner(&run, &out),
        &log("learner2"),
    );
    let status = procs.wait("learner", Duration::from_secs(120));
    let learner_log = log_of(&log("learner2"));
    assert_eq!(status, 0, "resumed learner: {learner_log}");
    assert!(
        learner_log.contains(&format!("at step {stopped}:")),
        "{learner_log}"
    );
    assert_eq!(
        procs.wait("actor0", Duration::from_secs(15)),
        0,
        "{}",
        log_of(&log("actor0"))
    );
    stop_env_server(&mut procs, &run);
    // Every process ended cleanly: nothing at all is left.
    assert_nothing_left(&run);

    let t = transport(&out);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates, t.refused), (0, 0, 0));
    assert_eq!(t.resumed_from, vec![stopped]);
    assert_eq!(
        t.last_sequence.values().sum::<u64>(),
        t.inserted + t.lost_at_restart,
        "{t:?}"
    );
    let expected: Vec<u64> = (1..=steps / EVAL_EVERY).map(|k| k * EVAL_EVERY).collect();
    assert_eq!(metrics(&out).0, expected);
}

#[test]
fn a_lockstep_actor_that_outlived_its_learner_goes_on_with_the_resumed_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(dir.path());
    let steps = 3000;
    let run = run_id("lk");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    let log = |name: &str| dir.path().join(format!("{name}.log"));
    procs.spawn("env-server", &mut env_server(&run), &log("env-server"));
    procs.spawn(
        "learner",
        learner(&run, steps, &config, &out).arg("--lockstep"),
        &log("learner1"),
    );
    procs.spawn("actor0", actor(&run, 0).arg("--lockstep"), &log("actor0"));
    let state_file = out.join(checkpoint::STATE_FILE);
    wait_until("a checkpoint", Duration::from_secs(60), || {
        state_file.exists()
    });
    assert!(procs.running("learner"), "the run ended before the kill");
    procs.signal("learner", "-KILL");
    procs.wait("learner", Duration::from_secs(5));
    let at = checkpoint::read_state(&out).expect("checkpoint").step;

    // The actor waits for weights accounting for a transition the killed learner took
    // with it; the resumed learner's first policy releases it, and lockstep goes on.
    procs.spawn(
        "learner",
        resumed_learner(&run, &out).arg("--lockstep"),
        &log("learner2"),
    );
    let status = procs.wait("learner", Duration::from_secs(120));
    assert_eq!(status, 0, "resumed learner: {}", log_of(&log("learner2")));
    assert_eq!(
        procs.wait("actor0", Duration::from_secs(15)),
        0,
        "{}",
        log_of(&log("actor0"))
    );
    stop_env_server(&mut procs, &run);
    assert_nothing_left(&run);

    let t = transport(&out);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates, t.refused), (0, 0, 0), "{t:?}");
    assert_eq!(t.resumed_from, vec![at]);
    assert_eq!(t.last_sequence[&0], t.inserted + t.lost_at_restart, "{t:?}");
}
