//! The Python env-server (`deploy/python/lcrl_env`) wrapping Gymnasium's own `Pendulum-v1`:
//! it passes the conformance kit with every protection feature on, it refuses bad actions
//! without applying them, and a short TD3 training runs through it (`deploy/run_local.sh
//! --env-cmd`). Wrapping a toy machine whose state is its setting (`tests/python/
//! lcrl_knobs.py`), it passes the kit's reset-limit and interlock checks too, and a broken
//! sensor's NaN is a fault that restores the last safe setting. Each stops cleanly on
//! SIGTERM and leaves no file of its run.
//!
//! The interpreter is `$LCRL_PYTHON`, else `target/python-venv/bin/python`, made (or
//! checked) by running `deploy/python/setup_venv.sh` (pip, from PyPI). If that fails the
//! tests fail under CI (`$CI` set) and otherwise print a SKIP line and pass.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use lcrl_proto::{ClientError, EnvClient, RunId, Status};
use lcrl_tests::{
    Processes, assert_nothing_left, bin, log_of, processes_of, python, run_id, transport,
    workspace_root,
};

/// Python start-up (numpy, gymnasium, iceoryx2 imports) takes a second or two here.
const CONNECT: Duration = Duration::from_secs(30);

/// `python -m lcrl_env …` with the package (and the test machines of `tests/python`) on the
/// path even for a foreign interpreter.
fn lcrl_env(python: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(python);
    c.arg("-m").arg("lcrl_env").args(args);
    let root = workspace_root();
    let path = std::env::join_paths([root.join("deploy/python"), root.join("tests/python")])
        .expect("PYTHONPATH");
    c.env("PYTHONPATH", path);
    c
}

/// Start the toy machine of `tests/python/lcrl_knobs.py` as problem `knobs` in `run`.
fn start_knobs(procs: &mut Processes, python: &Path, run: &RunId, extra: &[&str], log: &Path) {
    let mut args = vec![
        "lcrl_knobs:Knobs-v0",
        "--run-id",
        run.as_str(),
        "--problem",
        "knobs",
        "--observables",
        "lcrl_knobs:observables",
        "--state",
        "lcrl_knobs:state",
        "--constraint-lower",
        "9.5",
        "--constraint-upper",
        "10.5",
    ];
    args.extend_from_slice(extra);
    procs.spawn("env-server", &mut lcrl_env(python, &args), log);
    if let Err(e) = EnvClient::connect(run, "knobs", 1, CONNECT) {
        panic!(
            "the Python env-server did not come up: {e}\n{}",
            log_of(log)
        );
    }
}

/// `env-server conformance` against `problem` of `run`: its exit status and checklist.
fn conformance_kit(run: &RunId, problem: &str) -> (bool, String) {
    let out = Command::new("timeout")
        .arg("120")
        .arg(bin("env-server"))
        .args([
            "conformance",
            "--run-id",
            run.as_str(),
            "--problem",
            problem,
        ])
        .output()
        .expect("running env-server conformance");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

/// Start the Pendulum-v1 server of `run` and wait until its spec is out.
fn start_pendulum(procs: &mut Processes, python: &Path, run: &RunId, extra: &[&str], log: &Path) {
    let mut args = vec!["Pendulum-v1", "--run-id", run.as_str()];
    args.extend_from_slice(extra);
    procs.spawn("env-server", &mut lcrl_env(python, &args), log);
    if let Err(e) = EnvClient::connect(run, "pendulum", 1, CONNECT) {
        panic!(
            "the Python env-server did not come up: {e}\n{}",
            log_of(log)
        );
    }
}

/// SIGTERM the server: it must exit 0 and, as the run's last process, leave no file.
fn stop(procs: &mut Processes, run: &RunId, log: &Path) {
    procs.signal("env-server", "-TERM");
    let code = procs.wait("env-server", Duration::from_secs(10));
    assert_eq!(code, 0, "exit status on SIGTERM\n{}", log_of(log));
    // No release by the test: the server itself must have left nothing.
    assert_nothing_left(run);
}

#[test]
fn gymnasium_pendulum_passes_the_conformance_kit_with_protection_on() {
    let Some(python) = python("gymnasium_pendulum_passes_the_conformance_kit_with_protection_on")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let log = dir.path().join("server.log");
    let run = run_id("pyconf");
    let mut procs = Processes::new(&run);
    // Every optional protection on, under the flag names of `env-server serve`.
    let protection = [
        "--max-step-change",
        "0.5",
        "--max-change-per-s",
        "5",
        "--energy-interlock",
        "0.5",
        "--watchdog-ms",
        "150",
    ];
    start_pendulum(&mut procs, &python, &run, &protection, &log);

    let (ok, text) = conformance_kit(&run, "pendulum");
    assert!(ok, "{text}\nserver log:\n{}", log_of(&log));
    assert!(!text.contains("[FAIL]"), "{text}");
    // A pendulum's state is no setting, so no reset moves one; its kinetic energy may or
    // may not leave the band under the kit's torques. Nothing else is skipped.
    for line in text.lines().filter(|l| l.contains("[SKIP]")) {
        assert!(
            line.contains("reset change limit") || line.contains("energy interlock"),
            "{line}\n{text}"
        );
    }
    for check in [
        "handshake",
        "episode length",
        "bad actions refused",
        "change limit",
        "rate limit",
        "watchdog",
        "actor id in use",
        "concurrent actors",
    ] {
        assert!(
            text.contains(&format!("[PASS] {check}")),
            "{check}:\n{text}"
        );
    }
    // The spec is the one lcrl's own pendulum publishes, so the learner's handshake passes.
    assert!(
        text.contains(r#"observables ["kinetic_energy"], objectives ["reward"]"#),
        "{text}"
    );
    stop(&mut procs, &run, &log);
}

#[test]
fn a_machine_whose_state_is_its_setting_passes_every_protection_check() {
    let Some(python) = python("a_machine_whose_state_is_its_setting_passes_every_protection_check")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let log = dir.path().join("server.log");
    let run = run_id("pyknobs");
    let mut procs = Processes::new(&run);
    let protection = [
        "--max-step-change",
        "0.5",
        "--max-change-per-s",
        "5",
        "--energy-interlock=0.5",
        "--watchdog-ms",
        "150",
    ];
    start_knobs(&mut procs, &python, &run, &protection, &log);
    let (ok, text) = conformance_kit(&run, "knobs");
    assert!(ok, "{text}\nserver log:\n{}", log_of(&log));
    assert!(
        !text.contains("[FAIL]") && !text.contains("[SKIP]"),
        "{text}"
    );
    for check in [
        "reset change limit",
        "rate limit",
        "energy interlock",
        "actor id in use",
        "watchdog",
    ] {
        assert!(
            text.contains(&format!("[PASS] {check}")),
            "{check}:\n{text}"
        );
    }
    {
        // ResetTo(1, 1) from wherever the machine is, under the change limit: refused.
        let mut a = EnvClient::connect(&run, "knobs", 20, CONNECT).expect("actor");
        a.reset_to(&[0.0, 0.0]).expect("first reset_to");
        std::thread::sleep(Duration::from_millis(150));
        let (status, message) = refused(a.reset_to(&[1.0, 1.0]));
        assert_eq!(status, Status::ChangeLimited, "{message}");
        assert!(message.contains("reset_to"), "{message}");
    }
    stop(&mut procs, &run, &log);
}

#[test]
fn a_non_finite_measurement_is_a_fault_and_the_last_safe_setting_comes_back() {
    let Some(python) =
        python("a_non_finite_measurement_is_a_fault_and_the_last_safe_setting_comes_back")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let log = dir.path().join("server.log");
    let run = run_id("pynan");
    let mut procs = Processes::new(&run);
    // The sensor breaks once knob 0 passes 0.25.
    let extra = [
        "--env-kwargs",
        r#"{"nan_above": 0.25}"#,
        "--max-step-change",
        "0.2",
    ];
    start_knobs(&mut procs, &python, &run, &extra, &log);
    {
        let mut a = EnvClient::connect(&run, "knobs", 30, CONNECT).expect("actor");
        a.reset_to(&[0.0, 0.0]).expect("reset_to");
        let safe = a.step(&[0.15, 0.0]).expect("an in-band step");
        assert_eq!(safe.observables.len(), 1);
        let (status, message) = refused(a.step(&[0.3, 0.0]));
        assert_eq!(status, Status::MachineFault, "{message}");
        assert!(
            message.contains("energy") || message.contains("observables[0] = nan"),
            "{message}"
        );
        assert!(message.contains("restored"), "{message}");
        // The episode is over.
        let (status, message) = refused(a.step(&[0.15, 0.0]));
        assert_eq!(status, Status::NotReset, "{message}");
        // The machine is back at 0.15, not at 0.3: 0.45 is 0.15 from the faulty setting but
        // 0.3 from the safe one, more than the limit.
        let (status, message) = refused(a.reset_to(&[0.45, 0.0]));
        assert_eq!(status, Status::ChangeLimited, "{message}");
        assert!(message.contains("from 0.15"), "{message}");
        a.reset_to(&[0.15, 0.0])
            .expect("reset_to the restored setting");
    }
    stop(&mut procs, &run, &log);
}

fn refused(result: Result<lcrl_proto::Reply, ClientError>) -> (Status, String) {
    match result {
        Err(ClientError::Refused {
            status, message, ..
        }) => (status, message),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

/// Gymnasium's Pendulum-v1 step from `[θ, θ̇]` with torque `u` (g = 10, m = l = 1,
/// dt = 0.05), written out here: next `[cos θ, sin θ, θ̇]`, reward, kinetic energy.
fn pendulum_step(theta: f64, theta_dot: f64, u: f64) -> ([f64; 3], f64, f64) {
    let u = f64::from(u as f32); // the action space is float32
    let new_dot = (theta_dot + (15.0 * theta.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0);
    let new_theta = theta + new_dot * 0.05;
    let wrapped = (theta + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
        - std::f64::consts::PI;
    let cost = wrapped * wrapped + 0.1 * theta_dot * theta_dot + 0.001 * u * u;
    (
        [new_theta.cos(), new_theta.sin(), new_dot],
        -cost,
        new_dot * new_dot / 6.0,
    )
}

fn assert_close(got: &[f64], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: {got:?} vs {want:?}");
    for (g, w) in got.iter().zip(want) {
        // Gymnasium's observations are float32.
        assert!(
            (g - w).abs() <= 1e-6 * (1.0 + w.abs()),
            "{what}: {got:?} vs {want:?}"
        );
    }
}

#[test]
fn bad_actions_are_refused_with_their_status_and_nothing_is_applied() {
    let Some(python) = python("bad_actions_are_refused_with_their_status_and_nothing_is_applied")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let log = dir.path().join("server.log");
    let run = run_id("pyprot");
    let mut procs = Processes::new(&run);
    // The old flag names (--max-delta, --watchdog-s) still work.
    let old_names = ["--max-delta", "0.5", "--watchdog-s", "30"];
    start_pendulum(&mut procs, &python, &run, &old_names, &log);
    {
        let mut a = EnvClient::connect(&run, "pendulum", 10, CONNECT).expect("actor a");
        let mut b = EnvClient::connect(&run, "pendulum", 11, CONNECT).expect("actor b");
        let start = [0.5, 0.0];
        a.reset_to(&start).expect("reset_to");
        let bad = [
            (f64::NAN, Status::NonFiniteAction),
            (f64::NEG_INFINITY, Status::NonFiniteAction),
            (2.5, Status::OutOfRangeAction),
            (-1e300, Status::OutOfRangeAction),
        ];
        for (value, status) in bad {
            let (got, message) = refused(a.step(&[value]));
            assert_eq!(got, status, "action {value}: {message}");
            assert!(
                message.starts_with("env-server pendulum: action[0]")
                    && message.contains("nothing applied"),
                "{message}"
            );
        }
        // A pendulum has no torque set before its first step: that one is free of the limit.
        let first = a.step(&[0.3]).expect("a good step after the refusals");
        let (got, message) = refused(a.step(&[1.0]));
        assert_eq!(got, Status::ChangeLimited, "{message}");
        assert!(
            message.contains("0.3") && message.contains("0.5"),
            "{message}"
        );
        let second = a.step(&[0.7]).expect("a step within the change limit");

        // The refused actions moved nothing: actor b, never refused, takes the same path,
        // and both match Gymnasium's equations from the start state.
        b.reset_to(&start).expect("reset_to");
        let b_first = b.step(&[0.3]).expect("b step 1");
        let b_second = b.step(&[0.7]).expect("b step 2");
        assert_eq!((&first.obs, &second.obs), (&b_first.obs, &b_second.obs));
        let (obs, reward, energy) = pendulum_step(0.5, 0.0, 0.3);
        assert_close(&first.obs, &obs, "obs after 0.3");
        assert_close(&first.reward, &[reward], "reward");
        assert_close(&first.observables, &[energy], "kinetic energy");
        assert_eq!(
            first.constraint, 0.0,
            "kinetic energy {energy} is in the band"
        );

        let want = |s: &lcrl_proto::StatusInfo| {
            s.count(Status::NonFiniteAction) == 2
                && s.count(Status::OutOfRangeAction) == 2
                && s.count(Status::ChangeLimited) == 1
                && s.steps_served == 4
        };
        let status = a
            .wait_for_status(Duration::from_secs(5), want)
            .expect("status");
        assert!(
            status.is_some(),
            "counters: {:?}",
            a.status().expect("status")
        );
    }
    stop(&mut procs, &run, &log);
}

#[test]
fn td3_trains_through_the_python_server_with_run_local() {
    let Some(python) = python("td3_trains_through_the_python_server_with_run_local") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("config.toml");
    std::fs::write(
        &config,
        "[td3]\nwarmup = 200\nbatch_size = 64\nhidden = [64, 64]\n\n[eval]\nevery = 500\nepisodes = 2\n",
    )
    .expect("config");
    let run_dir = dir.path().join("run");
    let log = dir.path().join("run_local.log");
    let steps = 1500;
    let env_cmd = format!("{} -m lcrl_env Pendulum-v1", python.display());
    let mut command = Command::new("bash");
    command
        .arg(workspace_root().join("deploy/run_local.sh"))
        .args([
            "--env-cmd",
            &env_cmd,
            "--problem",
            "pendulum",
            "--agent",
            "td3",
        ])
        .args([
            "--steps",
            &steps.to_string(),
            "--actors",
            "1",
            "--seed",
            "3",
        ])
        .arg("--config")
        .arg(&config)
        .arg("--run-dir")
        .arg(&run_dir)
        // The binaries are built (see lcrl_tests::bin); cargo's lock is held while tests run.
        .env("CARGO", "true")
        .env("PYTHONPATH", workspace_root().join("deploy/python"));
    // run_local.sh makes its own run id; this one only names the processes' bookkeeping.
    let mut procs = Processes::new(&run_id("pytd3"));
    procs.spawn("run_local", &mut command, &log);
    let code = procs.wait("run_local", Duration::from_secs(120));
    let text = log_of(&log);
    let server_log = log_of(&run_dir.join("logs/env-server.log"));
    assert_eq!(code, 0, "{text}\nenv-server log:\n{server_log}");

    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("summary.json parses");
    assert_eq!(summary["problem"], "pendulum");
    assert_eq!(summary["agent"], "td3");
    assert_eq!(summary["steps"], steps);
    assert!(
        summary["final_eval"]["reward"]
            .as_f64()
            .is_some_and(f64::is_finite),
        "{summary}"
    );
    let t = transport(&run_dir);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates), (0, 0));

    // The transitions came from the Python server (it counted them), which then stopped on
    // run_local's SIGTERM and released the run.
    assert!(
        server_log.contains("logger=lcrl_env.server msg=\"env-server serving\""),
        "{server_log}"
    );
    assert!(
        server_log.contains("reason=\"termination signal (SIGTERM)\""),
        "{server_log}"
    );
    let served: u64 = server_log
        .lines()
        .filter(|l| l.contains("msg=served"))
        .filter_map(|l| l.split(" steps=").nth(1)?.split(' ').next()?.parse().ok())
        .next_back()
        .unwrap_or_else(|| panic!("no summary line in {server_log}"));
    assert!(served >= steps, "the Python server served {served} steps");

    let run = text
        .lines()
        .find_map(|l| l.strip_prefix("run ")?.split(':').next())
        .and_then(|id| RunId::new(id).ok())
        .unwrap_or_else(|| panic!("no run id in {text}"));
    assert_nothing_left(&run);
    let left = processes_of(&run);
    assert!(
        left.is_empty(),
        "processes of run {run} still running: {left:?}"
    );
}
