//! `deploy/run_local.sh` end to end: a short 8d run that converges, Ctrl-C mid-run, a
//! learner that fails, and bad options. Each run must leave no process and no file behind.
//!
//! The script's build step is made a no-op (`CARGO=true`): the binaries are built first by
//! the README's test command, and a nested cargo would wait on the lock this test's cargo
//! holds. `CARGO_TARGET_DIR` points the script at the binaries this test was built with.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use lcrl_proto::RunId;
use lcrl_tests::{bin, log_of, processes_of, wait_until, workspace_root};

/// The quick 8d setting (Sparse-LC-TD3, heat, 5000 steps, a 0.2 MeV training margin).
const QUICK: &str = "deploy/configs/quick-8d.toml";
const QUICK_STEPS: u64 = 5000;

/// Largest heat gap to the reference optimum accepted for the quick run, in %. Measured
/// through this script with 2 actors, seeds 0-6: 3.9-4.8 % at step 5000 (the margin costs
/// 2-3 points against the defaults' 1.5-2.2 % after 8000 steps).
const MAX_GAP_PCT: f64 = 8.0;

/// One run of the script in a process group of its own, so that the test can signal it as a
/// terminal's Ctrl-C does, and kill everything it started on every exit path.
struct Script {
    child: Child,
    stdout: PathBuf,
    stderr: PathBuf,
    /// Once known: the script starts each process of the run in a group of its own.
    run: Option<RunId>,
}

impl Script {
    fn start(args: &[&str], logs: &Path) -> Self {
        Self::start_in(args, logs, &workspace_root())
    }

    /// As [`Script::start`], from the working directory `cwd` (where a default run
    /// directory, `runs/…`, goes).
    fn start_in(args: &[&str], logs: &Path, cwd: &Path) -> Self {
        Self::start_logging(args, logs, cwd, None)
    }

    /// As [`Script::start_in`], with the processes' `RUST_LOG` (`None`: the script's own
    /// defaults).
    fn start_logging(args: &[&str], logs: &Path, cwd: &Path, rust_log: Option<&str>) -> Self {
        let stdout = logs.join("script.out");
        let stderr = logs.join("script.err");
        // <target>/release/learner → <target>
        let target = bin("learner")
            .parent()
            .and_then(Path::parent)
            .expect("binaries lie in <target>/release")
            .to_path_buf();
        let mut command = Command::new(workspace_root().join("deploy/run_local.sh"));
        // A test binary started in the background by a non-interactive shell inherits
        // SIGINT ignored, and a script cannot trap an ignored signal again: the Ctrl-C
        // tests would then test nothing. The script gets the default, as from a terminal.
        // SAFETY: `signal` is async-signal-safe, as code between fork and exec must be.
        unsafe {
            command.pre_exec(|| {
                if libc::signal(libc::SIGINT, libc::SIG_DFL) == libc::SIG_ERR {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        command.env_remove("RUST_LOG");
        if let Some(filter) = rust_log {
            command.env("RUST_LOG", filter);
        }
        let child = command
            .args(args)
            .current_dir(cwd)
            .env("CARGO", "true")
            .env("CARGO_TARGET_DIR", target)
            .process_group(0)
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr).expect("stderr file"))
            .spawn()
            .expect("starting deploy/run_local.sh");
        Self {
            child,
            stdout,
            stderr,
            run: None,
        }
    }

    /// A run of `config` into `run_dir`, with `extra` options.
    fn run(config: &Path, run_dir: &Path, extra: &[&str], logs: &Path) -> Self {
        let mut args = vec![
            "--config",
            config.to_str().expect("utf-8 path"),
            "--run-dir",
            run_dir.to_str().expect("utf-8 path"),
        ];
        args.extend_from_slice(extra);
        Self::start(&args, logs)
    }

    fn out(&self) -> String {
        log_of(&self.stdout)
    }

    fn err(&self) -> String {
        log_of(&self.stderr)
    }

    /// The run id the script printed first ("run <id>: …").
    fn run_id(&mut self) -> RunId {
        let mut id = None;
        wait_until("the script names its run", Duration::from_secs(30), || {
            id = self.out().lines().find_map(|l| {
                l.strip_prefix("run ")?
                    .split_once(':')
                    .map(|(r, _)| r.to_string())
            });
            id.is_some()
        });
        let run = RunId::new(&id.expect("run id")).expect("a valid run id");
        self.run = Some(run.clone());
        run
    }

    /// Send `signal` ("-INT", …) to the script's process group, as a terminal's Ctrl-C does.
    fn signal_group(&self, signal: &str) {
        let group = format!("-{}", self.child.id());
        let status = Command::new("kill")
            .args([signal, "--", &group])
            .status()
            .expect("kill");
        assert!(status.success(), "kill {signal} -- {group}");
    }

    /// The script's exit status (-1 when killed by a signal).
    fn wait(&mut self, timeout: Duration) -> i32 {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status.code().unwrap_or(-1);
            }
            assert!(
                Instant::now() < deadline,
                "deploy/run_local.sh did not end within {timeout:?}\nstdout:\n{}\nstderr:\n{}",
                self.out(),
                self.err()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Script {
    fn drop(&mut self) {
        // Nothing to do after a clean end; on a failure path, the script and then the
        // processes it started (the ones whose command line holds the run id).
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        if let Some(run) = &self.run {
            for pid in processes_of(run).iter().filter_map(|p| p.split(':').next()) {
                let _ = Command::new("kill")
                    .args(["-KILL", pid])
                    .stderr(Stdio::null())
                    .status();
            }
            // After they are gone: the run's files (the dead nodes' resources).
            std::thread::sleep(Duration::from_millis(100));
            let _ = run.release();
        }
    }
}

/// Nothing of the run is left: the script's own check passed and the test's agrees.
fn assert_nothing_left(script: &Script, run: &RunId) {
    let left = processes_of(run);
    assert!(left.is_empty(), "processes of run {run} left: {left:?}");
    let files = run.leftover_files();
    assert!(
        files.is_empty(),
        "{} files of run {run} left, e.g. {:?}\nstdout:\n{}\nstderr:\n{}",
        files.len(),
        &files[..files.len().min(5)],
        script.out(),
        script.err()
    );
    assert!(
        !run.root_dir().exists(),
        "{} is left",
        run.root_dir().display()
    );
    let clean = format!("run {run}: all ");
    assert!(
        script
            .out()
            .lines()
            .any(|l| l.starts_with(&clean)
                && l.ends_with("no process and no shared-memory file left")),
        "the script did not report a clean end:\n{}\n{}",
        script.out(),
        script.err()
    );
}

#[derive(serde::Deserialize)]
struct FinalEval {
    in_band: f64,
}

#[derive(serde::Deserialize)]
struct Summary {
    steps: u64,
    converged: bool,
    gap_pct: Option<f64>,
    final_eval: FinalEval,
}

#[test]
fn the_quick_8d_run_converges_and_leaves_nothing_behind() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let config = workspace_root().join(QUICK);
    let mut script = Script::run(&config, &run_dir, &["--seed", "0"], dir.path());
    let run = script.run_id();
    let code = script.wait(Duration::from_secs(240));
    assert_eq!(
        code,
        0,
        "stdout:\n{}\nstderr:\n{}",
        script.out(),
        script.err()
    );

    let results = format!(
        "results: {}",
        run_dir.canonicalize().expect("run dir").display()
    );
    assert!(
        script.out().lines().any(|l| l == results),
        "no {results:?} in\n{}",
        script.out()
    );
    // The progress line names every quantity.
    let progress = script
        .out()
        .lines()
        .find(|l| l.starts_with(&format!("step {QUICK_STEPS} ")))
        .map(str::to_string)
        .unwrap_or_else(|| panic!("no progress line for the last step in\n{}", script.out()));
    for part in ["updates/s", "heat ", "trip ", "energy ", "in-band 100%"] {
        assert!(progress.contains(part), "{part:?} not in {progress:?}");
    }

    let text = std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json");
    let summary: Summary = serde_json::from_str(&text).expect("summary.json parses");
    assert_eq!(summary.steps, QUICK_STEPS);
    assert!(summary.converged, "not converged: {text}");
    assert_eq!(summary.final_eval.in_band, 1.0);
    let gap = summary
        .gap_pct
        .expect("a heat run has a gap to the optimum");
    assert!(
        (0.0..MAX_GAP_PCT).contains(&gap),
        "gap {gap:.2} % outside [0, {MAX_GAP_PCT}) %"
    );
    assert_nothing_left(&script, &run);
}

#[test]
fn a_protected_machine_trains_through_ramps_and_the_run_counts_its_machine_steps() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let config = workspace_root().join(QUICK);
    let protection = [
        "--steps",
        "1500",
        "--max-step-change",
        "0.1",
        "--energy-interlock",
    ];
    let config = config.to_str().expect("utf-8 path");
    let run_dir_arg = run_dir.to_str().expect("utf-8 path");
    let mut args = vec!["--config", config, "--run-dir", run_dir_arg];
    args.extend_from_slice(&protection);
    // At info the actors say when their safety filter comes on, and count their trips.
    let mut script = Script::start_logging(&args, dir.path(), &workspace_root(), Some("info"));
    let run = script.run_id();
    let code = script.wait(Duration::from_secs(240));
    assert_eq!(
        code,
        0,
        "stdout:\n{}\nstderr:\n{}",
        script.out(),
        script.err()
    );
    let read = |name: &str| -> serde_json::Value {
        let text = std::fs::read_to_string(run_dir.join(name)).expect(name);
        serde_json::from_str(&text).expect("JSON")
    };
    let (summary, server) = (read("summary.json"), read("env-server.json"));
    // --steps counts transitions, and each setting a ramp applied is one: the machine took
    // one setting per transition, and at most the settings of one unfinished ramp per actor
    // more (20 steps of 0.1 cross the whole range).
    assert_eq!(summary["steps"], 1500, "{summary}");
    let machine_steps = summary["machine_steps"].as_u64().expect("machine_steps");
    assert!((1500..=1500 + 2 * 20).contains(&machine_steps), "{summary}");
    assert!(
        server["steps_applied"].as_u64().unwrap() >= machine_steps,
        "{server}"
    );
    // No move was refused for a limit: every one the interlock undid is counted, in the
    // run and by the server alike.
    let trips = summary["interlock_trips"]
        .as_u64()
        .expect("interlock_trips");
    assert_eq!(server["interlock_trips"], trips, "{server}");
    let refused = server["refused"].as_object().expect("refused");
    assert!(refused.keys().all(|k| k == "interlock_tripped"), "{server}");
    assert!(
        server["max_step_change_applied"].as_f64().unwrap() <= 0.1,
        "{server}"
    );
    // The run's directory and what the script writes in it are the user's alone.
    for path in [
        run_dir.clone(),
        run_dir.join("logs"),
        run_dir.join("logs/actor-0.log"),
    ] {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&path)
            .expect("exists")
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "{} is {mode:o}", path.display());
    }
    // The learner's energy model reached the actors, which filtered their targets with it.
    let logs: String = (0..2)
        .map(|k| std::fs::read_to_string(run_dir.join(format!("logs/actor-{k}.log"))).unwrap())
        .collect();
    assert!(logs.contains("safety filter on"), "{logs}");
    let moved = logs
        .lines()
        .filter_map(|l| {
            l.split(" targets moved by the safety filter")
                .next()?
                .rsplit(' ')
                .next()
        })
        .filter_map(|n| n.parse::<u64>().ok())
        .max();
    assert!(moved.is_some_and(|n| n > 0), "{logs}");
    assert_nothing_left(&script, &run);
}

/// Start a long run, wait until it trains (its first evaluation is written), interrupt it.
fn interrupt_mid_run(signal_the_group: bool) {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let config = workspace_root().join(QUICK);
    let mut script = Script::run(&config, &run_dir, &["--steps", "100000"], dir.path());
    let run = script.run_id();
    wait_until("the first evaluation", Duration::from_secs(120), || {
        log_of(&run_dir.join("metrics.csv")).lines().count() >= 2
    });
    assert!(
        !processes_of(&run).is_empty(),
        "the run's processes are running"
    );
    if signal_the_group {
        script.signal_group("-INT");
    } else {
        let status = Command::new("kill")
            .args(["-INT", &script.child.id().to_string()])
            .status()
            .expect("kill");
        assert!(status.success());
    }
    let code = script.wait(Duration::from_secs(30));
    assert_eq!(
        code,
        130,
        "stdout:\n{}\nstderr:\n{}",
        script.out(),
        script.err()
    );
    assert!(
        script.err().contains("interrupted; stopping run"),
        "{}",
        script.err()
    );
    assert!(!script.out().contains("results: "), "{}", script.out());
    assert_nothing_left(&script, &run);
}

#[test]
fn ctrl_c_mid_run_stops_every_process_and_exits_130() {
    interrupt_mid_run(true);
}

#[test]
fn sigint_to_the_script_alone_stops_every_process_and_exits_130() {
    interrupt_mid_run(false);
}

/// A run stopped with Ctrl-C is continued with `--resume RUN_DIR` (the script checkpoints
/// by default) to its end; resumed once more it says it is finished and exits 0.
#[test]
fn an_interrupted_run_is_resumed_to_its_end() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let config = workspace_root().join(QUICK);
    let steps = 3000;
    let mut script = Script::run(
        &config,
        &run_dir,
        &["--steps", &steps.to_string(), "--checkpoint-every", "200"],
        dir.path(),
    );
    let run = script.run_id();
    wait_until("the first evaluation", Duration::from_secs(120), || {
        log_of(&run_dir.join("metrics.csv")).lines().count() >= 2
    });
    script.signal_group("-INT");
    assert_eq!(
        script.wait(Duration::from_secs(30)),
        130,
        "{}",
        script.err()
    );
    assert_nothing_left(&script, &run);
    assert!(
        !run_dir.join("summary.json").exists(),
        "the run ended before the interrupt: make it longer"
    );
    assert!(run_dir.join("state.bin").exists(), "no checkpoint written");
    drop(script);

    let run_dir_arg = run_dir.to_str().expect("utf-8 path");
    let resume_logs = dir.path().join("resume");
    std::fs::create_dir(&resume_logs).expect("mkdir");
    let mut resumed = Script::start(&["--resume", run_dir_arg], &resume_logs);
    let run = resumed.run_id();
    let code = resumed.wait(Duration::from_secs(240));
    assert_eq!(
        code,
        0,
        "stdout:\n{}\nstderr:\n{}",
        resumed.out(),
        resumed.err()
    );
    let text = std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json");
    let summary: Summary = serde_json::from_str(&text).expect("summary.json parses");
    assert_eq!(summary.steps, steps);
    assert_nothing_left(&resumed, &run);
    drop(resumed);

    let again_logs = dir.path().join("again");
    std::fs::create_dir(&again_logs).expect("mkdir");
    let mut again = Script::start(&["--resume", run_dir_arg], &again_logs);
    let run = again.run_id();
    assert_eq!(again.wait(Duration::from_secs(60)), 0, "{}", again.err());
    assert!(
        log_of(&run_dir.join("logs/learner.log")).contains("the run is finished"),
        "{}",
        again.out()
    );
    assert_nothing_left(&again, &run);
    // Other settings come from the run itself.
    let mut refused = Script::start(&["--resume", run_dir_arg, "--seed", "3"], dir.path());
    assert_eq!(refused.wait(Duration::from_secs(10)), 2);
    assert!(refused.err().contains("drop --seed"), "{}", refused.err());
}

#[test]
fn a_failing_learner_fails_the_script_and_is_named_with_its_log() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("bad.toml");
    std::fs::write(&config, "[td3]\nbatch_size = 0\n").expect("config");
    let run_dir = dir.path().join("run");
    let mut script = Script::run(&config, &run_dir, &[], dir.path());
    let run = script.run_id();
    let code = script.wait(Duration::from_secs(60));
    // The script exits with the learner's status (here that of an invalid configuration).
    assert_ne!(code, 0, "{}", script.err());
    let err = script.err();
    assert!(
        err.contains("the learner (pid ") && err.contains(&format!("failed with status {code}")),
        "{err}"
    );
    // The tail of the learner's log: its reason.
    assert!(err.contains("td3.batch_size must be at least 1"), "{err}");
    assert!(!script.out().contains("results: "), "{}", script.out());
    assert_nothing_left(&script, &run);
}

#[test]
fn a_bad_option_exits_2_with_the_usage_naming_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (args, says) in [
        (&["--stepz", "10"][..], "unknown option --stepz"),
        (&["--steps"][..], "--steps needs a value"),
        (
            &["--actors", "0"][..],
            "--actors must be a positive integer",
        ),
        // Zero however it is written: bash would read 00 as 0 actors and wait for none.
        (
            &["--actors", "00"][..],
            "--actors must be a positive integer",
        ),
        (
            &["--no-safety-filter", "--serial"][..],
            "--no-safety-filter is for training actors",
        ),
        (
            &["--no-ramp-transitions", "--policy", "somewhere"][..],
            "--no-ramp-transitions is for training actors",
        ),
    ] {
        let mut script = Script::start(args, dir.path());
        assert_eq!(script.wait(Duration::from_secs(10)), 2, "{args:?}");
        let err = script.err();
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(script.out().is_empty(), "{args:?}: {}", script.out());
    }
    let mut script = Script::start(&["--stepz"], dir.path());
    assert_eq!(script.wait(Duration::from_secs(10)), 2);
    let err = script.err();
    // The usage text explains every flag: a line that starts with it and goes on to say more.
    for flag in [
        "--problem",
        "--agent",
        "--objective",
        "--steps",
        "--actors",
        "--seed",
        "--run-dir",
        "--config",
        "--serial",
        "-h, --help",
    ] {
        assert!(
            err.lines().any(|l| l
                .trim_start()
                .strip_prefix(flag)
                .is_some_and(|rest| rest.starts_with(' ') && rest.trim().len() >= 8)),
            "{flag} is not explained in the usage:\n{err}"
        );
    }
    assert!(err.contains("Usage: deploy/run_local.sh"), "{err}");
}

#[test]
fn killing_every_actor_ends_the_script_naming_them_instead_of_hanging() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let config = workspace_root().join(QUICK);
    let mut script = Script::run(&config, &run_dir, &["--steps", "100000"], dir.path());
    let run = script.run_id();
    wait_until("the first evaluation", Duration::from_secs(120), || {
        log_of(&run_dir.join("metrics.csv")).lines().count() >= 2
    });
    let actors: Vec<String> = processes_of(&run)
        .into_iter()
        .filter(|p| p.contains("/actor --run-id"))
        .filter_map(|p| p.split(':').next().map(str::to_string))
        .collect();
    assert_eq!(actors.len(), 2, "{:?}", processes_of(&run));
    for pid in &actors {
        let status = Command::new("kill")
            .args(["-KILL", pid])
            .status()
            .expect("kill");
        assert!(status.success(), "kill -KILL {pid}");
    }
    let code = script.wait(Duration::from_secs(60));
    let err = script.err();
    assert_eq!(code, 4, "stdout:\n{}\nstderr:\n{err}", script.out());
    assert!(
        err.contains(&format!("every actor of run {run} has failed"))
            && err.contains("actor-0 (pid ")
            && err.contains("actor-1 (pid ")
            && err.contains("status 137"),
        "{err}"
    );
    assert!(!script.out().contains("results: "), "{}", script.out());
    assert_nothing_left(&script, &run);
}

/// A tiny serial 8d run into `dir/trained`: its run directory.
fn train_tiny(dir: &Path) -> PathBuf {
    let out = dir.join("trained");
    let config = lcrl_tests::small_config(dir);
    let status = lcrl_tests::learner(None, 300, 2, &config, &out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("learner");
    assert!(status.success(), "training the tiny policy");
    out
}

#[test]
fn policy_runs_the_trained_policy_against_the_simulator_without_a_learner() {
    let dir = tempfile::tempdir().expect("tempdir");
    let trained = train_tiny(dir.path());
    let trained_arg = trained.to_str().expect("utf-8 path");
    let mut script = Script::start_in(
        &["--policy", trained_arg, "--episodes", "3", "--no-build"],
        dir.path(),
        dir.path(),
    );
    let run = script.run_id();
    let code = script.wait(Duration::from_secs(60));
    let out = script.out();
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{}", script.err());
    assert!(out.contains("no learner"), "{out}");
    assert!(
        out.contains("frozen policy on 8d: 3 episodes completed, 0 refused, 3 steps applied"),
        "{out}"
    );
    // The deployment has a directory of its own, runs/deploy-<trained run's name>-<time>:
    // its deploy.csv (a header and one row per setting) and its logs.
    let name = trained
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    let own: Vec<PathBuf> = std::fs::read_dir(dir.path().join("runs"))
        .expect("runs/")
        .map(|e| e.expect("entry").path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with(&format!("deploy-{name}-")))
        })
        .collect();
    assert_eq!(own.len(), 1, "{own:?}");
    let deploy = &own[0];
    assert!(
        out.contains(&format!("logs in {}", deploy.join("logs").display()))
            || out.contains("logs in runs/deploy-"),
        "{out}"
    );
    let csv = log_of(&deploy.join("deploy.csv"));
    assert_eq!(csv.lines().count(), 4, "{csv}");
    // Only the env-server and the frozen-policy actor ran.
    let actor_log = log_of(&deploy.join("logs/actor-policy.log"));
    assert!(actor_log.contains("3 episodes completed"), "{actor_log}");
    assert!(!deploy.join("logs/learner.log").exists());
    // The trained run is left as it was.
    assert!(!trained.join("logs").exists() && !trained.join("deploy").exists());
    assert_nothing_left(&script, &run);

    // Settings of the training run are the checkpoint's, not the command line's.
    let mut script = Script::start(&["--policy", trained_arg, "--problem", "16d"], dir.path());
    assert_eq!(script.wait(Duration::from_secs(10)), 2);
    assert!(script.err().contains("drop --problem"), "{}", script.err());
}

#[test]
fn no_build_uses_the_binaries_as_they_are_and_fails_without_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    // CARGO fails if called: with --no-build the script must not call it, even for
    // binaries older than the sources.
    let empty = dir.path().join("empty-target");
    std::fs::create_dir_all(empty.join("release")).expect("mkdir");
    let out = Command::new(workspace_root().join("deploy/run_local.sh"))
        .args(["--no-build", "--steps", "10"])
        .current_dir(dir.path())
        .env("CARGO", "false")
        .env("CARGO_TARGET_DIR", &empty)
        .output()
        .expect("run_local.sh");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--no-build") && err.contains("release/learner is missing"),
        "{err}"
    );
    // Without --no-build a missing binary means a build, and a failing one is reported.
    let out = Command::new(workspace_root().join("deploy/run_local.sh"))
        .args(["--steps", "10"])
        .current_dir(dir.path())
        .env("CARGO", "false")
        .env("CARGO_TARGET_DIR", &empty)
        .output()
        .expect("run_local.sh");
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("the build failed"));
}

#[test]
fn one_actor_is_one_actor_and_the_run_is_named_by_its_resolved_objective() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = lcrl_tests::small_config(dir.path());
    let config = config.to_str().expect("utf-8 path");
    // Up-to-date binaries and --no-build: no cargo at all (CARGO would fail).
    let mut script = Script::start_in(
        &[
            "--config",
            config,
            "--actors",
            "1",
            "--steps",
            "300",
            "--no-build",
        ],
        dir.path(),
        dir.path(),
    );
    let run = script.run_id();
    let code = script.wait(Duration::from_secs(120));
    let out = script.out();
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{}", script.err());
    assert!(
        out.contains(": 8d, sparse-lc-td3, heat, 1 actor; logs in runs/8d-sparse-lc-td3-heat-s0-"),
        "{out}"
    );
    assert!(out.contains("transitions from 1 actor,"), "{out}");
    assert!(!out.contains(" 1 actors"), "{out}");
    let runs: Vec<String> = std::fs::read_dir(dir.path().join("runs"))
        .expect("runs/")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    assert!(runs[0].starts_with("8d-sparse-lc-td3-heat-s0-"), "{runs:?}");
    assert_nothing_left(&script, &run);
}

/// An edit under any workspace member rebuilds, wherever the crate sits in the list (the
/// script reads the members from Cargo.toml); an edit outside them does not.
#[test]
fn an_edit_in_any_workspace_crate_rebuilds_and_one_elsewhere_does_not() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("ws");
    std::fs::create_dir_all(root.join("deploy")).expect("mkdir");
    std::fs::copy(
        workspace_root().join("deploy/run_local.sh"),
        root.join("deploy/run_local.sh"),
    )
    .expect("copy the script");
    std::fs::write(
        root.join("Cargo.toml"),
        "[workspace]\nmembers = [\n    \"learner\",\n    \"agents\",\n    \"deploy/python/gym\",\n]\n",
    )
    .expect("manifest");
    std::fs::write(root.join("Cargo.lock"), "").expect("lock");
    for source in [
        "learner/src/main.rs",
        "agents/src/lib.rs",
        "deploy/python/gym/src/lib.rs",
        "notes/scratch.rs",
    ] {
        let path = root.join(source);
        std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
        std::fs::write(&path, "").expect("source");
    }
    // Binaries newer than every source: each a script that fails, so the run stops at once.
    let release = root.join("target/release");
    std::fs::create_dir_all(&release).expect("mkdir");
    std::thread::sleep(Duration::from_millis(1100));
    for b in ["learner", "actor", "env-server"] {
        let path = release.join(b);
        std::fs::write(&path, "#!/bin/sh\nexit 3\n").expect("binary");
        let mut perms = std::fs::metadata(&path).expect("meta").permissions();
        std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
        std::fs::set_permissions(&path, perms).expect("chmod");
    }
    // CARGO records each call and fails, so a build attempt ends the script.
    let called = dir.path().join("cargo-called");
    let cargo = dir.path().join("cargo.sh");
    std::fs::write(
        &cargo,
        format!("#!/bin/sh\ntouch '{}'\nexit 1\n", called.display()),
    )
    .expect("cargo stand-in");
    let mut perms = std::fs::metadata(&cargo).expect("meta").permissions();
    std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
    std::fs::set_permissions(&cargo, perms).expect("chmod");
    let run = || {
        let _ = std::fs::remove_file(&called);
        let out = Command::new(root.join("deploy/run_local.sh"))
            .args(["--steps", "10"])
            .current_dir(dir.path())
            .env("CARGO", &cargo)
            .env_remove("CARGO_TARGET_DIR")
            .output()
            .expect("run_local.sh");
        (
            called.exists(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let touch = |source: &str| {
        std::thread::sleep(Duration::from_millis(1100));
        std::fs::write(root.join(source), "// edited\n").expect("edit");
    };
    let (built, err) = run();
    assert!(!built, "binaries newer than every source: no build\n{err}");
    touch("notes/scratch.rs");
    let (built, err) = run();
    assert!(
        !built,
        "an edit outside the workspace's crates: no build\n{err}"
    );
    touch("agents/src/lib.rs");
    let (built, err) = run();
    assert!(built, "an edit under agents/ must rebuild\n{err}");
    assert!(
        err.contains("building") && err.contains("the build failed"),
        "{err}"
    );
}
