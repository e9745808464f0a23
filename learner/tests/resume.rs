//! Checkpoint and resume of serial training: a run that dies after a checkpoint and is
//! resumed ends with the same weights, bit for bit, and the same counters as one that ran
//! uninterrupted; damaged or foreign checkpoints are refused with a reason.

use std::path::Path;

use lcrl_agents::config::{AgentKind, LibraryFit};
use lcrl_training::checkpoint::{self, CheckpointError};
use lcrl_training::config::TrainConfig;
use lcrl_training::metrics::Evaluation;
use lcrl_training::run::{Progress, Summary, TrainError};
use lcrl_training::train::{SerialOptions, train_serial, train_serial_with};

/// Small and fast: 8d (or Pendulum), batch 64, hidden [64, 64].
fn config(problem: &str, agent: AgentKind, steps: u64) -> TrainConfig {
    let mut cfg = TrainConfig::defaults(problem, agent);
    cfg.steps = steps;
    cfg.seed = 7;
    cfg.td3.hidden = vec![64, 64];
    cfg.td3.batch_size = 64;
    cfg.td3.warmup = 100;
    // Decays inside the run, so the restored update count must drive them.
    cfg.td3.lr_decay_every = 300;
    cfg.td3.exploration_decay_every = 300;
    cfg.constraint.surrogate_hidden = vec![32, 32];
    cfg.eval.every = 250;
    cfg.eval.configurations = 8;
    cfg.eval.episodes = 1;
    cfg
}

/// Quiet progress that stops the "process" at one evaluation, as a kill would: what is on
/// disk stays as the run left it.
struct CrashAt(Option<u64>);

impl Progress for CrashAt {
    fn on_eval(&mut self, eval: &Evaluation, _total: u64) {
        if Some(eval.step) == self.0 {
            panic!("simulated crash at step {}", eval.step);
        }
    }
}

/// Every tensor of `checkpoint.safetensors`, by name, as raw little-endian bytes.
fn weights(dir: &Path) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(dir.join("checkpoint.safetensors")).expect("weights");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(name, t)| (name, t.shape().to_vec(), t.data().to_vec()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// `metrics.csv` without the wall-clock column (updates/s).
fn metrics(dir: &Path) -> Vec<Vec<String>> {
    csv_without_rate(dir, "metrics.csv")
}

/// A CSV log of the run directory without its wall-clock column (updates/s).
fn csv_without_rate(dir: &Path, name: &str) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join(name)).expect(name);
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let skip = header
        .iter()
        .position(|h| *h == "updates_per_s")
        .expect("updates_per_s column");
    lines
        .map(|l| {
            l.split(',')
                .enumerate()
                .filter(|&(i, _)| i != skip)
                .map(|(_, x)| x.to_string())
                .collect()
        })
        .collect()
}

fn same_summary(a: &Summary, b: &Summary) {
    assert_eq!(a.steps, b.steps);
    assert_eq!(a.updates, b.updates);
    let strip = |e: &Evaluation| Evaluation {
        updates_per_s: 0.0,
        ..e.clone()
    };
    assert_eq!(
        format!("{:?}", strip(&a.final_eval)),
        format!("{:?}", strip(&b.final_eval))
    );
    assert_eq!(a.equation, b.equation);
}

fn options(every: u64, resume: bool) -> SerialOptions {
    SerialOptions {
        checkpoint_every: every,
        resume,
    }
}

/// Killed after a checkpoint, resumed in a fresh call: the same weights as an
/// uninterrupted run, for each agent, STLSQ's normal equations, and Pendulum (whose
/// checkpoints wait for the episode's end and whose env generator is replayed).
#[test]
fn a_resumed_run_ends_bit_identical_to_an_uninterrupted_one() {
    let mut stlsq = config("8d", AgentKind::SparseLcTd3, 1500);
    stlsq.constraint.library_fit = LibraryFit::Stlsq;
    stlsq.constraint.stlsq_every = 150;
    let cases = [
        config("8d", AgentKind::SparseLcTd3, 1500),
        config("8d", AgentKind::LcTd3, 1500),
        config("8d", AgentKind::Td3, 1500),
        stlsq,
        config("pendulum", AgentKind::Td3, 1500),
    ];
    let every = 400;
    for (i, cfg) in cases.into_iter().enumerate() {
        let name = format!("{} {}", cfg.problem, cfg.agent.name());
        let tmp = tempfile::tempdir().expect("tempdir");
        let (straight, broken) = (tmp.path().join("straight"), tmp.path().join("broken"));
        let reference = train_serial(&cfg, &straight, &mut CrashAt(None)).expect("train");

        let crashed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            train_serial_with(
                &cfg,
                &broken,
                &mut CrashAt(Some(1250)),
                &options(every, false),
            )
        }));
        assert!(
            crashed.is_err(),
            "{name}: the first run must die at step 1250"
        );
        // The last checkpoint before the crash: update 800, at step warmup + 800 − 1 (one
        // update per step from step `warmup` on); Pendulum's waits for the episode's end
        // (step 1000). The next is due at step 1299, after the crash.
        let state = checkpoint::read_state(&broken).expect("state.bin");
        let due_step = cfg.td3.warmup + 2 * every - 1;
        let expected_step = match cfg.problem.as_str() {
            "pendulum" => due_step.div_ceil(200) * 200,
            _ => due_step,
        };
        assert_eq!(state.step, expected_step, "{name}");
        assert_eq!(state.updates, expected_step - cfg.td3.warmup + 1, "{name}");
        assert_eq!(state.replay.inserted(), expected_step, "{name}");
        assert!(metrics(&broken).iter().any(|r| r[0] == "1250"));

        // Every other case resumes with two threads per update: a resume may change them,
        // and the bits must not depend on them.
        let mut resume_cfg = cfg.clone();
        resume_cfg.td3.threads = 1 + i % 2;
        let resumed = train_serial_with(
            &resume_cfg,
            &broken,
            &mut CrashAt(None),
            &options(every, true),
        )
        .unwrap_or_else(|e| panic!("{name}: resume: {e}"));
        same_summary(&reference, &resumed);
        assert_eq!(
            weights(&straight),
            weights(&broken),
            "{name}: final weights"
        );
        // The rows the dead run logged after its checkpoint were dropped, not duplicated.
        assert_eq!(metrics(&straight), metrics(&broken), "{name}: metrics");
        let (a, b) = (
            csv_without_rate(&straight, "train.csv"),
            csv_without_rate(&broken, "train.csv"),
        );
        match cfg.problem.as_str() {
            // The checkpoint (update 800) fell between rows: the first row after the resume
            // averages the updates since, and no episode has ended yet there. The same
            // rows, neither lost nor repeated.
            "pendulum" => {
                let updates = |rows: &[Vec<String>]| -> Vec<String> {
                    rows.iter().map(|r| r[1].clone()).collect()
                };
                assert_eq!(updates(&a), updates(&b), "{name}: train.csv rows");
            }
            // At a row's update (800, log.train_every 100): the same numbers, bit for bit.
            _ => assert_eq!(a, b, "{name}: train.csv"),
        }
        // The final checkpoint is at the run's end, or its last episode end (Pendulum).
        let last = match cfg.problem.as_str() {
            "pendulum" => 1500 / 200 * 200,
            _ => 1500,
        };
        assert_eq!(checkpoint::read_state(&broken).expect("final").step, last);
    }
}

/// A finished run extended with more steps matches a run that had them from the start
/// (its replay buffer, sized by the old step count, grows).
#[test]
fn a_finished_run_extended_with_more_steps_matches_the_longer_run() {
    let long = config("8d", AgentKind::SparseLcTd3, 1500);
    let short = TrainConfig {
        steps: 750,
        ..long.clone()
    };
    let tmp = tempfile::tempdir().expect("tempdir");
    let (straight, extended) = (tmp.path().join("straight"), tmp.path().join("extended"));
    let reference = train_serial(&long, &straight, &mut CrashAt(None)).expect("train");
    train_serial_with(&short, &extended, &mut CrashAt(None), &options(1000, false))
        .expect("short run");
    let cfg = checkpoint::resume_config(&extended, Some(1500)).expect("config");
    assert_eq!(cfg, long);
    let summary = train_serial_with(&cfg, &extended, &mut CrashAt(None), &options(1000, true))
        .expect("extend");
    same_summary(&reference, &summary);
    assert_eq!(weights(&straight), weights(&extended));
    // Nothing left to do: refused rather than silently rewriting the summary.
    let again = train_serial_with(&cfg, &extended, &mut CrashAt(None), &options(1000, true));
    let msg = again.expect_err("nothing to resume").to_string();
    assert!(msg.contains("nothing to resume"), "{msg}");
}

fn resume_error(cfg: &TrainConfig, dir: &Path) -> String {
    match train_serial_with(cfg, dir, &mut CrashAt(None), &options(100, true)) {
        Ok(_) => panic!("the resume must be refused"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn damaged_or_foreign_checkpoints_are_refused_with_the_reason() {
    let cfg = config("8d", AgentKind::SparseLcTd3, 400);
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("run");
    let crashed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_serial_with(&cfg, &dir, &mut CrashAt(Some(400)), &options(100, false))
    }));
    assert!(crashed.is_err());
    let good = std::fs::read(dir.join(checkpoint::STATE_FILE)).expect("state.bin");
    assert!(checkpoint::read_state(&dir).is_ok());

    // Another agent, another batch size: refused, naming each key and both values.
    let other = TrainConfig {
        agent: AgentKind::Td3,
        ..cfg.clone()
    };
    let msg = resume_error(&other, &dir);
    assert!(msg.contains("agent: \"sparse-lc-td3\" → \"td3\""), "{msg}");
    let mut other = cfg.clone();
    other.td3.batch_size = 32;
    other.constraint.beta = 1.0;
    let msg = resume_error(&other, &dir);
    assert!(
        msg.contains("td3.batch_size: 64 → 32") && msg.contains("constraint.beta"),
        "{msg}"
    );
    assert!(!msg.contains("steps"), "{msg}");

    // A flipped payload byte, a cut file, another file, another format version.
    let state_path = dir.join(checkpoint::STATE_FILE);
    let mut flipped = good.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x40;
    std::fs::write(&state_path, &flipped).expect("write");
    let msg = resume_error(&cfg, &dir);
    assert!(msg.contains("checksum mismatch"), "{msg}");
    std::fs::write(&state_path, &good[..good.len() - 100]).expect("write");
    let msg = resume_error(&cfg, &dir);
    assert!(msg.contains("truncated or corrupted"), "{msg}");
    std::fs::write(&state_path, b"[td3]\nbatch_size = 64\n").expect("write");
    let msg = resume_error(&cfg, &dir);
    assert!(msg.contains("not an lcrl training state"), "{msg}");
    let mut future = good.clone();
    future[8..12].copy_from_slice(&(checkpoint::FORMAT_VERSION + 1).to_le_bytes());
    std::fs::write(&state_path, &future).expect("write");
    match checkpoint::read_state(&dir) {
        Err(CheckpointError::Version { found, .. }) => {
            assert_eq!(found, checkpoint::FORMAT_VERSION + 1)
        }
        other => panic!("expected a version error, got {other:?}"),
    }
    std::fs::remove_file(&state_path).expect("rm");
    assert!(matches!(
        train_serial_with(&cfg, &dir, &mut CrashAt(None), &options(100, true)),
        Err(TrainError::State(CheckpointError::Io { .. }))
    ));

    // The intact file still resumes.
    std::fs::write(&state_path, &good).expect("write");
    train_serial_with(&cfg, &dir, &mut CrashAt(None), &options(100, true)).expect("resume");
}

/// The command line: a flag given with `--resume` is laid over the checkpoint's
/// configuration, so one that differs is refused (exit 2, naming it), not ignored.
#[test]
fn a_resume_with_a_different_flag_is_refused_naming_it() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let config = tmp.path().join("config.toml");
    std::fs::write(
        &config,
        "[td3]\nwarmup = 100\nbatch_size = 64\nhidden = [64, 64]\n\n[eval]\nevery = 100\nconfigurations = 4\n",
    )
    .expect("config");
    let dir = tmp.path().join("run");
    let learner = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
            .args(["train", "--serial"])
            .args(args)
            .output()
            .expect("learner")
    };
    let dir_arg = dir.to_str().expect("utf-8 path");
    let config_arg = config.to_str().expect("utf-8 path");
    let first = learner(&[
        "--problem",
        "8d",
        "--agent",
        "td3",
        "--steps",
        "200",
        "--seed",
        "3",
        "--checkpoint-every",
        "50",
        "--config",
        config_arg,
        "--out",
        dir_arg,
    ]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );

    let other_seed = learner(&["--resume", dir_arg, "--steps", "300", "--seed", "4"]);
    let stderr = String::from_utf8_lossy(&other_seed.stderr);
    assert_eq!(other_seed.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("seed: 3 → 4"), "{stderr}");
    // Nothing was changed by the refused resume: the same flags (or none) continue it, with
    // any threads per update (they change the time, not the results).
    let same = learner(&[
        "--resume",
        dir_arg,
        "--steps",
        "300",
        "--seed",
        "3",
        "--threads",
        "2",
    ]);
    assert!(
        same.status.success(),
        "{}",
        String::from_utf8_lossy(&same.stderr)
    );
    let summary = std::fs::read_to_string(dir.join("summary.json")).expect("summary");
    let summary: serde_json::Value = serde_json::from_str(&summary).expect("json");
    assert_eq!(summary["steps"], 300, "{summary}");
}

/// `learner train --serial ARGS` run in `cwd`.
fn learner_in(cwd: &Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
        .current_dir(cwd)
        .args(["train", "--serial"])
        .args(args)
        .output()
        .expect("learner")
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A small 8d configuration file (seconds per run) in `dir`.
const SMALL_8D: &str = "[td3]\nwarmup = 100\nbatch_size = 64\nhidden = [64, 64]\n\n[eval]\nevery = 100\nconfigurations = 4\n";

/// The checkpoint's options are kept by a resume that does not give them: a resume without
/// `--checkpoint-every` still writes checkpoints (it wrote none before, so a kill lost the
/// whole resumed stretch); a given `--problem` or `--agent` that differs is refused (exit 2)
/// before anything is touched; a finished run resumed without new `--steps` says so and
/// exits 0 without training.
#[test]
fn a_resume_keeps_the_checkpoints_options_and_refuses_another_problem_or_agent() {
    let tmp = tempfile::tempdir().expect("tempdir");
    std::fs::write(tmp.path().join("small.toml"), SMALL_8D).expect("config");
    let first = learner_in(
        tmp.path(),
        &[
            "--problem",
            "8d",
            "--agent",
            "td3",
            "--steps",
            "200",
            "--checkpoint-every",
            "50",
            "--config",
            "small.toml",
            "--out",
            "run",
        ],
    );
    assert!(first.status.success(), "{}", stderr(&first));
    let dir = tmp.path().join("run");
    assert_eq!(checkpoint::read_state(&dir).expect("state").step, 200);

    // Another problem or agent, given with --steps that would extend the run: refused.
    for (flag, value, says) in [
        ("--problem", "16d", "problem: \"8d\" → \"16d\""),
        ("--agent", "lc-td3", "agent: \"td3\" → \"lc-td3\""),
    ] {
        let refused = learner_in(
            tmp.path(),
            &["--resume", "run", "--steps", "300", flag, value],
        );
        assert_eq!(
            refused.status.code(),
            Some(2),
            "{flag}: {}",
            stderr(&refused)
        );
        assert!(
            stderr(&refused).contains(says),
            "{flag}: {}",
            stderr(&refused)
        );
        assert_eq!(checkpoint::read_state(&dir).expect("state").step, 200);
    }

    // Extended without --checkpoint-every: the checkpoint's interval still applies, so the
    // final state is at the new end (with none written, it would have stayed at 200).
    let extended = learner_in(tmp.path(), &["--resume", "run", "--steps", "300"]);
    assert!(extended.status.success(), "{}", stderr(&extended));
    let state = checkpoint::read_state(&dir).expect("state");
    assert_eq!(state.step, 300);
    assert!(
        state.config_toml.contains("checkpoint_every = 50"),
        "{}",
        state.config_toml
    );

    // Finished: said on stdout, exit 0, nothing rewritten.
    let summary = std::fs::read(dir.join("summary.json")).expect("summary");
    let metrics_before = metrics(&dir);
    let again = learner_in(tmp.path(), &["--resume", "run"]);
    let stdout = String::from_utf8_lossy(&again.stdout);
    assert_eq!(again.status.code(), Some(0), "{}", stderr(&again));
    assert!(
        stdout.contains("the run is finished (300 steps)"),
        "{stdout}"
    );
    assert_eq!(
        std::fs::read(dir.join("summary.json")).expect("summary"),
        summary
    );
    assert_eq!(metrics(&dir), metrics_before);
    // Fewer steps than done cannot be resumed: bad input.
    let shorter = learner_in(tmp.path(), &["--resume", "run", "--steps", "250"]);
    assert_eq!(shorter.status.code(), Some(2), "{}", stderr(&shorter));
}

/// A config file's `problem` and `agent` choose the run's problem and agent (and their
/// defaults); a command-line flag still wins over the file.
#[test]
fn a_config_files_problem_and_agent_are_honoured_below_the_flags() {
    let tmp = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        tmp.path().join("p.toml"),
        "problem = \"pendulum\"\nagent = \"td3\"\nsteps = 250\n\n[td3]\nwarmup = 100\nbatch_size = 32\nhidden = [16]\n\n[eval]\nevery = 250\nepisodes = 1\n",
    )
    .expect("config");
    let from_file = learner_in(tmp.path(), &["--config", "p.toml", "--out", "file"]);
    assert!(from_file.status.success(), "{}", stderr(&from_file));
    let cfg: TrainConfig =
        toml::from_str(&std::fs::read_to_string(tmp.path().join("file/config.toml")).expect("cfg"))
            .expect("parses");
    assert_eq!(
        (cfg.problem.as_str(), cfg.agent),
        ("pendulum", AgentKind::Td3)
    );
    // Pendulum's own defaults, not 8d's (its objective, its constraint library).
    assert_eq!(
        cfg.constraint.library,
        TrainConfig::defaults("pendulum", AgentKind::Td3)
            .constraint
            .library
    );
    let flag = learner_in(
        tmp.path(),
        &["--config", "p.toml", "--agent", "lc-td3", "--out", "flag"],
    );
    assert!(flag.status.success(), "{}", stderr(&flag));
    let text = std::fs::read_to_string(tmp.path().join("flag/config.toml")).expect("cfg");
    assert!(text.contains("agent = \"lc-td3\"") && text.contains("problem = \"pendulum\""));
}

/// A `state.bin` copied from another run is refused, naming what differs; so is a table
/// edited since the run started (its content hash is recorded), naming the table. The
/// table's path is recorded absolute, so a resume from another directory finds it.
#[test]
fn another_runs_state_and_an_edited_table_are_refused() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path();
    std::fs::write(root.join("small.toml"), SMALL_8D).expect("config");
    let shipped =
        lcrl_physics::registry::load_linac(lcrl_physics::Problem::by_name("8d").expect("8d"), None)
            .expect("shipped table");
    std::fs::create_dir(root.join("tables")).expect("mkdir");
    // As the learner sees its working directory (with any symlink resolved).
    let table = root.canonicalize().expect("root").join("tables/8d.csv");
    std::fs::write(&table, lcrl_physics::table::write_table(&shipped)).expect("table");
    let common = [
        "--steps",
        "200",
        "--checkpoint-every",
        "50",
        "--config",
        "small.toml",
    ];
    let with_table = learner_in(
        root,
        &[&common[..], &["--table", "tables/8d.csv", "--out", "a"]].concat(),
    );
    assert!(with_table.status.success(), "{}", stderr(&with_table));
    let cfg = checkpoint::resume_config(&root.join("a"), None).expect("config");
    assert_eq!(cfg.table.as_deref(), Some(table.as_path()));
    assert!(cfg.table_hash.is_some());

    // Another run's state.bin (of another seed) in this directory: refused, naming the key.
    let other = learner_in(
        root,
        &[&common[..], &["--seed", "9", "--out", "b"]].concat(),
    );
    assert!(other.status.success(), "{}", stderr(&other));
    let dir_a = root.join("a");
    let own = std::fs::read(dir_a.join(checkpoint::STATE_FILE)).expect("state");
    // Run `other`'s state.bin in a's directory: the resume is refused naming `key`, and
    // a's own state goes back.
    let refused_with_state_of = |other: &str, key: &str| {
        std::fs::copy(
            root.join(other).join(checkpoint::STATE_FILE),
            dir_a.join(checkpoint::STATE_FILE),
        )
        .expect("copy");
        let foreign = learner_in(root, &["--resume", "a", "--steps", "300"]);
        let e = stderr(&foreign);
        assert_eq!(foreign.status.code(), Some(2), "{e}");
        assert!(
            e.contains("is not the checkpoint of the run in") && e.contains(key),
            "{e}"
        );
        std::fs::write(dir_a.join(checkpoint::STATE_FILE), &own).expect("restore");
    };
    refused_with_state_of("b", "seed: 9 → 0");

    // Another run's state.bin with every setting the same (a twin of a, same seed and
    // steps): refused too, by the runs' identities.
    let twin = learner_in(root, &[&common[..], &["--out", "twin"]].concat());
    assert!(twin.status.success(), "{}", stderr(&twin));
    let id = |dir: &str| {
        let text = checkpoint::read_state(&root.join(dir))
            .expect("state")
            .config_toml;
        let line = text
            .lines()
            .find(|l| l.starts_with("run_id = "))
            .map(str::to_string);
        line.expect("a run id in the state's configuration")
    };
    assert_ne!(id("twin"), id("a"), "two runs, one identity");
    refused_with_state_of("twin", "run_id: ");

    // The table edited (one cavity's length): refused, naming the table.
    let mut edited = shipped.clone();
    edited.cavities[0].length *= 1.01;
    std::fs::write(&table, lcrl_physics::table::write_table(&edited)).expect("edit");
    let elsewhere = root.join("tables");
    let dir_arg = dir_a.to_str().expect("utf-8");
    let refused = learner_in(&elsewhere, &["--resume", dir_arg, "--steps", "300"]);
    assert_eq!(refused.status.code(), Some(2), "{}", stderr(&refused));
    assert!(
        stderr(&refused).contains(&format!("cavity table {}", table.display()))
            && stderr(&refused).contains("changed since the run started"),
        "{}",
        stderr(&refused)
    );
    // Restored, it resumes, from another working directory.
    std::fs::write(&table, lcrl_physics::table::write_table(&shipped)).expect("restore");
    let resumed = learner_in(&elsewhere, &["--resume", dir_arg, "--steps", "300"]);
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    assert_eq!(checkpoint::read_state(&dir_a).expect("state").step, 300);
}

/// Two learners on one run directory at once: the second, a resume or a new run, exits 2
/// naming the first one's pid and writes nothing; once the first has ended, a resume
/// goes ahead (the kernel released its lock).
#[test]
fn a_run_directory_in_use_by_a_learner_is_refused_to_a_second_one() {
    let tmp = tempfile::tempdir().expect("tempdir");
    std::fs::write(tmp.path().join("small.toml"), SMALL_8D).expect("config");
    let first = learner_in(
        tmp.path(),
        &[
            "--steps",
            "200",
            "--checkpoint-every",
            "50",
            "--config",
            "small.toml",
            "--out",
            "run",
        ],
    );
    assert!(first.status.success(), "{}", stderr(&first));
    let dir = tmp.path().join("run");
    // A long resume holds the directory...
    let mut holder = std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
        .current_dir(tmp.path())
        .args(["train", "--serial", "--resume", "run", "--steps", "2000000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("learner");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let held = || {
        std::fs::read_to_string(dir.join("learner.lock"))
            .is_ok_and(|t| t.trim() == holder.id().to_string())
    };
    while !held() {
        assert!(
            std::time::Instant::now() < deadline,
            "the resume never took the lock"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let rows = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    // ...so a second resume, and a new run there, are refused.
    let second = learner_in(tmp.path(), &["--resume", "run", "--steps", "400"]);
    let e = stderr(&second);
    assert_eq!(second.status.code(), Some(2), "{e}");
    assert!(
        e.contains(&format!("in use by another learner (pid {})", holder.id())),
        "{e}"
    );
    let fresh = learner_in(tmp.path(), &["--steps", "600", "--out", "run"]);
    assert_eq!(fresh.status.code(), Some(2), "{}", stderr(&fresh));
    let now = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    assert!(
        now.starts_with(&rows[..rows.len() / 2]),
        "the refused learners wrote in it"
    );
    // SIGTERM: the holder checkpoints and exits; its lock goes with it.
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &holder.id().to_string()])
        .status();
    let status = holder.wait().expect("wait");
    assert!(!status.success());
    // What a kill -9 between a checkpoint's temporary file and its rename leaves: the
    // resume, holding the lock, clears it.
    let stale = dir.join(".state.bin.Ab3dEf.tmp");
    std::fs::write(&stale, vec![0u8; 4096]).expect("stale temporary");
    let after = learner_in(tmp.path(), &["--resume", "run", "--steps", "2000"]);
    assert!(after.status.success(), "{}", stderr(&after));
    assert!(
        !stale.exists(),
        "the interrupted write's temporary file is still there"
    );
}
