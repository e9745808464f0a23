//! The linac as an EPICS soft IOC (`deploy/epics/ioc.py`, caproto) driven over Channel
//! Access by the EPICS env-server (`python -m lcrl_env.epics`): the conformance kit passes
//! every check through it with every protection on, a step's numbers are lcrl's physics,
//! read-only mode never writes, and a short training through it survives a stuck cavity
//! and a killed IOC (the actors wait, then carry on) with no transition lost. Nothing is
//! left afterwards: processes, shared memory, the IOC's sockets.
//!
//! Channel Access stays on loopback: the IOC binds 127.0.0.1, clients search only
//! 127.0.0.1 (`EPICS_CA_AUTO_ADDR_LIST=NO`), and every test takes free ports of its own, so
//! parallel runs never see each other's PVs. The interpreter is [`lcrl_tests::python`]'s.

use std::net::{TcpListener, UdpSocket};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use lcrl_proto::{ClientError, EnvClient, RunId, Status};
use lcrl_tests::{
    Processes, assert_nothing_left, bin, log_of, processes_of, python, run_id, small_config,
    transport, wait_until, workspace_root,
};

/// Python start-up (caproto, numpy, iceoryx2 imports) and the first CA search.
const CONNECT: Duration = Duration::from_secs(30);

/// The Channel Access ports of one test: the server port (UDP searches, first TCP try) and
/// the repeater/beacon port, both free on 127.0.0.1 when chosen.
struct Ca {
    server: u16,
    beacon: u16,
}

/// A port free for both TCP and UDP on 127.0.0.1 (CA uses the same number for both).
fn free_port() -> u16 {
    loop {
        let tcp = TcpListener::bind("127.0.0.1:0").expect("bind a TCP port");
        let port = tcp.local_addr().expect("local address").port();
        if UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
}

/// Whether nothing holds `port` on 127.0.0.1 any more (TCP and UDP).
fn port_free(port: u16) -> bool {
    TcpListener::bind(("127.0.0.1", port)).is_ok() && UdpSocket::bind(("127.0.0.1", port)).is_ok()
}

impl Ca {
    fn new() -> Self {
        let server = free_port();
        let mut beacon = free_port();
        while beacon == server {
            beacon = free_port();
        }
        Self { server, beacon }
    }

    /// The environment of both the IOC and its clients: loopback only, this test's ports.
    fn env(&self, c: &mut Command) {
        let server = self.server.to_string();
        let beacon = self.beacon.to_string();
        for (k, v) in [
            ("EPICS_CA_SERVER_PORT", server.as_str()),
            ("EPICS_CAS_INTF_ADDR_LIST", "127.0.0.1"),
            ("EPICS_CAS_BEACON_ADDR_LIST", "127.0.0.1"),
            ("EPICS_CAS_AUTO_BEACON_ADDR_LIST", "NO"),
            ("EPICS_CAS_BEACON_PORT", beacon.as_str()),
            ("EPICS_CA_REPEATER_PORT", beacon.as_str()),
            ("EPICS_CA_ADDR_LIST", "127.0.0.1"),
            ("EPICS_CA_AUTO_ADDR_LIST", "NO"),
        ] {
            c.env(k, v);
        }
        c.env("PYTHONPATH", workspace_root().join("deploy/python"));
        c.env("LCRL_ENV_SERVER", bin("env-server"));
    }
}

/// Start the IOC of the 8d linac as `name`; the pid of its physics (`env-server step`).
fn start_ioc(
    procs: &mut Processes,
    python: &Path,
    ca: &Ca,
    name: &str,
    extra: &[&str],
    log: &Path,
) -> u32 {
    let mut c = Command::new(python);
    c.arg(workspace_root().join("deploy/epics/ioc.py"))
        .args(["--problem", "8d", "--settle-ms", "2"])
        .args(extra);
    ca.env(&mut c);
    procs.spawn(name, &mut c, log);
    let deadline = Instant::now() + CONNECT;
    loop {
        let text = log_of(log);
        if let Some(pid) = text
            .lines()
            .find_map(|l| l.strip_prefix("ioc ready (physics pid ")?.strip_suffix(')'))
        {
            return pid.parse().expect("physics pid");
        }
        assert!(
            procs.running(name),
            "the IOC exited:\n{}",
            procs.log_tails()
        );
        assert!(
            Instant::now() < deadline,
            "the IOC did not come up:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `python -m lcrl_env.epics …` for `run` with this test's CA environment.
fn epics_server(python: &Path, ca: &Ca, run: &RunId, extra: &[&str]) -> Command {
    let mut c = Command::new(python);
    c.args(["-m", "lcrl_env.epics", "--run-id", run.as_str()])
        .args(["--problem", "8d", "--settle-timeout-ms", "1000"])
        .args(extra);
    ca.env(&mut c);
    c
}

fn start_epics_server(
    procs: &mut Processes,
    python: &Path,
    ca: &Ca,
    run: &RunId,
    extra: &[&str],
    log: &Path,
) {
    procs.spawn("env-server", &mut epics_server(python, ca, run, extra), log);
    if let Err(e) = EnvClient::connect(run, "8d", 1, CONNECT) {
        panic!(
            "the EPICS env-server did not come up: {e}\n{}",
            procs.log_tails()
        );
    }
}

/// Write `value` to `pv` with caproto's command-line client.
fn caput(python: &Path, ca: &Ca, pv: &str, value: &str) {
    let mut c = Command::new(python);
    // No repeater: caproto would spawn one that outlives the command.
    c.args([
        "-m",
        "caproto.commandline.put",
        "--no-repeater",
        "--timeout",
        "5",
        pv,
        value,
    ]);
    ca.env(&mut c);
    let out = c.output().expect("caproto put");
    assert!(
        out.status.success(),
        "caput {pv} {value}: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// SIGTERM `name`: it must exit 0.
fn stop(procs: &mut Processes, name: &str) {
    procs.signal(name, "-TERM");
    let code = procs.wait(name, Duration::from_secs(10));
    assert_eq!(
        code,
        0,
        "{name}'s exit status on SIGTERM\n{}",
        procs.log_tails()
    );
}

/// The IOC is gone and took its sockets and its physics process with it.
fn assert_ioc_gone(ca: &Ca, physics: &[u32]) {
    wait_until("the IOC's port to be free", Duration::from_secs(5), || {
        port_free(ca.server)
    });
    for pid in physics {
        wait_until(
            &format!("the physics process {pid} to end"),
            Duration::from_secs(5),
            || !Path::new(&format!("/proc/{pid}")).exists(),
        );
    }
}

fn refused(result: Result<lcrl_proto::Reply, ClientError>) -> (Status, String) {
    match result {
        Err(ClientError::Refused {
            status, message, ..
        }) => (status, message),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

/// `env-server step --problem 8d`: from `state`, the answer to `action`.
fn lcrl_step(state: &[f64], action: &[f64]) -> serde_json::Value {
    let input = format!(
        "{}\n{}\n",
        serde_json::json!({"reset": {"state": state}}),
        serde_json::json!({ "action": action })
    );
    let mut child = Command::new(bin("env-server"))
        .args(["step", "--problem", "8d"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("env-server step");
    use std::io::Write as _;
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(input.as_bytes())
        .expect("writing to env-server step");
    let out = child.wait_with_output().expect("env-server step output");
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().nth(1).expect("an answer to the action");
    serde_json::from_str(line).expect("JSON")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * b.abs().max(1.0)
}

/// `request` again, up to 10 times 30 ms apart, while the rate limit refuses it (the
/// watchdog's restores move the linac too, at times the test does not choose).
fn past_the_rate_limit<T>(
    mut request: impl FnMut() -> Result<T, ClientError>,
) -> Result<T, ClientError> {
    for _ in 0..10 {
        match request() {
            Err(ClientError::Refused {
                status: Status::ChangeLimited,
                ..
            }) => std::thread::sleep(Duration::from_millis(30)),
            other => return other,
        }
    }
    request()
}

#[test]
fn the_epics_server_passes_the_conformance_kit_and_steps_with_lcrls_physics() {
    let Some(python) =
        python("the_epics_server_passes_the_conformance_kit_and_steps_with_lcrls_physics")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let (ioc_log, log) = (dir.path().join("ioc.log"), dir.path().join("server.log"));
    let run = run_id("epconf");
    let ca = Ca::new();
    let mut procs = Processes::new(&run);
    // The shipped map file (the others take the same names from the default).
    let map = workspace_root().join("deploy/epics/pvmap-8d.json");
    let map = ["--map", map.to_str().expect("utf-8 path")];
    let physics = start_ioc(&mut procs, &python, &ca, "ioc", &map, &ioc_log);
    // Every protection on, under the flag names of `env-server serve`; one actor per
    // check of the kit, all on the one linac.
    let protection = [
        "--max-step-change",
        "0.5",
        "--max-change-per-s",
        "5",
        "--energy-interlock",
        "0.5",
        "--watchdog-ms",
        "150",
        "--max-actors",
        "64",
        map[0],
        map[1],
    ];
    start_epics_server(&mut procs, &python, &ca, &run, &protection, &log);

    let out = Command::new("timeout")
        .arg("120")
        .arg(bin("env-server"))
        .args(["conformance", "--run-id", run.as_str(), "--problem", "8d"])
        .args(["--episodes", "5"])
        .output()
        .expect("running env-server conformance");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}\n{}", procs.log_tails());
    assert!(
        !text.contains("[FAIL]") && !text.contains("[SKIP]"),
        "{text}"
    );
    for check in [
        "handshake",
        "read round trip",
        "step round trip",
        "bad actions refused",
        "change limit",
        "reset change limit",
        "rate limit",
        "energy interlock",
        "watchdog",
        "actor id in use",
        "concurrent actors",
    ] {
        assert!(
            text.contains(&format!("[PASS] {check}")),
            "{check}:\n{text}"
        );
    }
    // The learner's handshake compares this hash with its own table's.
    let table = lcrl_physics::problem::Problem::by_name("8d")
        .expect("8d")
        .shipped_table()
        .expect("table");
    let hash = format!("{:016x}", lcrl_physics::table::table_hash(&table));
    assert!(text.contains(&format!("table {hash}")), "{hash}\n{text}");

    {
        // A step through Channel Access is lcrl's physics: the same numbers as
        // `env-server step` (the IOC's readbacks are noiseless here).
        let mut a = EnvClient::connect(&run, "8d", 40, CONNECT).expect("actor");
        // Both in the energy band (the interlock is on).
        let start = [0.1, -0.1, 0.2, 0.0, -0.1, 0.1, 0.0, -0.1];
        let action = [0.2, -0.2, 0.1, 0.1, -0.1, 0.0, 0.1, -0.2];
        // The rate limit is the linac's, whoever moved it last: the kit just now, or the
        // watchdog, which restores the last safe setting each time the linac has been idle
        // for 150 ms. A move refused for the rate limit is tried again a little later.
        std::thread::sleep(Duration::from_millis(100));
        let reply = past_the_rate_limit(|| a.reset_to(&start)).expect("reset_to");
        for (o, s) in reply.obs.iter().zip(&start) {
            assert!(close(*o, *s), "{:?} vs {start:?}", reply.obs);
        }
        // Within the rate limit (5 per second) for a move of 0.2.
        std::thread::sleep(Duration::from_millis(100));
        let step = past_the_rate_limit(|| a.step(&action)).expect("step");
        let want = lcrl_step(&start, &action);
        let f = |v: &serde_json::Value| v.as_f64().expect("number");
        let observables: Vec<f64> = want["observables"]
            .as_array()
            .expect("observables")
            .iter()
            .map(f)
            .collect();
        assert_eq!(step.observables.len(), 3);
        for (got, want) in step.observables.iter().zip(&observables) {
            assert!(
                close(*got, *want),
                "{:?} vs {observables:?}",
                step.observables
            );
        }
        assert!(
            close(step.reward[0], f(&want["reward"])),
            "{step:?} vs {want}"
        );
        assert!(
            close(step.constraint, f(&want["constraint"])),
            "{step:?} vs {want}"
        );
        for (o, s) in step.obs.iter().zip(&action) {
            assert!(close(*o, *s), "next obs {:?} vs {action:?}", step.obs);
        }
        // A far step is refused by the protection and never reaches the IOC.
        let (status, message) = refused(a.step(&[1.0; 8]));
        assert_eq!(status, Status::ChangeLimited, "{message}");
    }
    stop(&mut procs, "env-server");
    assert_nothing_left(&run);
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &[physics]);
}

#[test]
fn python_problem_constants_are_lcrls() {
    let Some(python) = python("python_problem_constants_are_lcrls") else {
        return;
    };
    let out = Command::new(&python)
        .args([
            "-c",
            "import json; from lcrl_env import linac as l; print(json.dumps({k: [p.cavities, \
             p.energy_target, p.energy_half_width, list(p.hv_ref), list(p.hv_ideal)] for k, p \
             in l.PROBLEMS.items()}))",
        ])
        .env("PYTHONPATH", workspace_root().join("deploy/python"))
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let problems = lcrl_physics::problem::PROBLEMS;
    assert_eq!(
        got.as_object().expect("object").len(),
        problems.len(),
        "{got}"
    );
    for p in problems {
        let want = serde_json::json!([
            p.cavities,
            p.energy_target,
            p.energy_half_width,
            p.hv_ref,
            p.hv_ideal
        ]);
        assert_eq!(got[p.name], want, "problem {}", p.name);
    }
}

#[test]
fn read_only_mode_reads_the_machine_and_never_writes() {
    let Some(python) = python("read_only_mode_reads_the_machine_and_never_writes") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let (ioc_log, log) = (dir.path().join("ioc.log"), dir.path().join("server.log"));
    let run = run_id("epro");
    let ca = Ca::new();
    let mut procs = Processes::new(&run);
    let physics = start_ioc(&mut procs, &python, &ca, "ioc", &[], &ioc_log);
    // Set by an operator: the read-only server must report it, and leave it.
    caput(&python, &ca, "R1A3GSET", "8.0");
    start_epics_server(&mut procs, &python, &ca, &run, &["--read-only"], &log);
    {
        let mut a = EnvClient::connect(&run, "8d", 50, CONNECT).expect("actor");
        let table = lcrl_physics::problem::Problem::by_name("8d")
            .expect("8d")
            .shipped_table()
            .expect("table");
        let third = table.cavities[2].action_from_gradient(8.0);
        let wait_for_setting = Instant::now() + Duration::from_secs(5);
        let obs = loop {
            let obs = a
                .reset(None)
                .expect("a reset reads where the machine is")
                .obs;
            if close(obs[2], third) || Instant::now() > wait_for_setting {
                break obs;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        // The IOC starts every cavity at mid-range: normalised 0.
        let mut want = vec![0.0; 8];
        want[2] = third;
        for (o, w) in obs.iter().zip(&want) {
            assert!((o - w).abs() < 1e-9, "{obs:?} vs {want:?}");
        }
        let (status, message) = refused(a.step(&[0.1; 8]));
        assert_eq!(status, Status::ChangeLimited, "{message}");
        assert!(message.contains("read-only"), "{message}");
        let (status, message) = refused(a.reset_to(&[0.0; 8]));
        assert_eq!(status, Status::InvalidState, "{message}");
        // Nothing moved.
        let again = a.reset(None).expect("reset").obs;
        assert_eq!(again, obs);
    }
    // Bad input is exit 2 naming it: --read-only cannot restore, so no watchdog.
    let out = epics_server(
        &python,
        &ca,
        &run_id("epbad"),
        &["--read-only", "--watchdog-ms", "100"],
    )
    .output()
    .expect("epics server");
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--watchdog-ms"),
        "{out:?}"
    );
    stop(&mut procs, "env-server");
    assert_nothing_left(&run);
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &[physics]);
}

#[test]
fn the_shared_linac_is_protected_as_one_machine_whoever_moves_it() {
    let Some(python) = python("the_shared_linac_is_protected_as_one_machine_whoever_moves_it")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let (ioc_log, log) = (dir.path().join("ioc.log"), dir.path().join("server.log"));
    let stats = dir.path().join("stats.json");
    let run = run_id("epsh");
    let ca = Ca::new();
    let mut procs = Processes::new(&run);
    let physics = start_ioc(&mut procs, &python, &ca, "ioc", &[], &ioc_log);
    let stats_arg = stats.to_str().expect("utf-8 path");
    let protection = [
        "--max-step-change",
        "0.1",
        "--energy-interlock",
        "--max-actors",
        "2",
        "--stats-file",
        stats_arg,
    ];
    start_epics_server(&mut procs, &python, &ca, &run, &protection, &log);
    let band = lcrl_physics::problem::Problem::by_name("8d")
        .expect("8d")
        .band();
    let in_band = |e: f64| band.lower <= e && e <= band.upper;
    {
        let mut a = EnvClient::connect(&run, "8d", 1, CONNECT).expect("actor 1");
        let start = a.read().expect("a read moves nothing");
        assert!(in_band(start.observables[0]), "{:?}", start.observables);
        // A new actor id's first reset_to is a move of the one linac, from where it stands.
        let mut newcomer = EnvClient::connect(&run, "8d", 7, CONNECT).expect("actor 7");
        let (status, message) = refused(newcomer.reset_to(&[0.6; 8]));
        assert_eq!(status, Status::ChangeLimited, "{message}");
        let after = a.read().expect("read").observables[0];
        assert!(
            close(after, start.observables[0]),
            "{after} MeV: the IOC moved"
        );
        // Resets cannot walk the linac out of its band: each is measured and interlocked.
        let mut target = start.obs.clone();
        a.reset_to(&target).expect("a reset where the linac stands");
        let mut faults = 0;
        for _ in 0..12 {
            target.iter_mut().for_each(|x| *x = (*x + 0.09).min(1.0));
            let answer = a.reset_to(&target);
            let here = a.read().expect("read");
            assert!(
                in_band(here.observables[0]),
                "{} MeV after {answer:?}",
                here.observables[0]
            );
            if let Err(e) = answer {
                let (status, message) = refused(Err(e));
                assert_eq!(status, Status::InterlockTripped, "{message}");
                assert!(message.contains("interlock"), "{message}");
                faults += 1;
                target = here.obs;
            }
        }
        assert!(faults > 0, "the walk never reached the interlock");
    }
    stop(&mut procs, "env-server");
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("--stats-file written"))
            .expect("JSON");
    assert!(record["interlock_trips"].as_u64().unwrap() > 0, "{record}");
    assert_eq!(record["refused"]["change_limited"], 1, "{record}");
    assert!(
        record["max_step_change_applied"].as_f64().unwrap() <= 0.1,
        "{record}"
    );
    assert_nothing_left(&run);
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &[physics]);
}

#[test]
fn training_through_the_ioc_under_protection_ramps_every_move_and_only_the_interlock_refuses() {
    let Some(python) = python(
        "training_through_the_ioc_under_protection_ramps_every_move_and_only_the_interlock_refuses",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let ioc_log = dir.path().join("ioc.log");
    let ca = Ca::new();
    let mut procs = Processes::new(&run_id("epprot"));
    let physics = start_ioc(&mut procs, &python, &ca, "ioc", &[], &ioc_log);
    let config = dir.path().join("config.toml");
    std::fs::write(
        &config,
        "[td3]\nwarmup = 50\nbatch_size = 32\nhidden = [32, 32]\n\n\
         [eval]\nevery = 50\nconfigurations = 3\n",
    )
    .expect("config");
    let (run_dir, log) = (dir.path().join("run"), dir.path().join("run_local.log"));
    let steps = 150u64;
    let env_cmd = format!("{} -m lcrl_env.epics --problem 8d", python.display());
    let mut command = Command::new("bash");
    command
        .arg(workspace_root().join("deploy/run_local.sh"))
        .args(["--env-cmd", &env_cmd, "--problem", "8d", "--actors", "1"])
        .args(["--steps", &steps.to_string(), "--seed", "3"])
        .args(["--max-step-change", "0.1", "--energy-interlock"])
        .arg("--config")
        .arg(&config)
        .arg("--run-dir")
        .arg(&run_dir)
        .env("CARGO", "true");
    ca.env(&mut command);
    let pid = procs.spawn("run_local", &mut command, &log);
    let _stop_run = StopOnDrop(pid);
    let server_log = run_dir.join("logs/env-server.log");
    assert_eq!(
        procs.wait("run_local", Duration::from_secs(180)),
        0,
        "{}\n{}",
        log_of(&log),
        log_of(&server_log)
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    // Transitions counted by --steps, each setting a ramp applied among them: the linac
    // took one setting per transition, and at most one unfinished ramp's more (20 steps of
    // 0.1 cross the whole range).
    assert_eq!(summary["steps"], steps, "{summary}");
    let machine_steps = summary["machine_steps"].as_u64().expect("machine_steps");
    assert!((steps..=steps + 20).contains(&machine_steps), "{summary}");
    // Nothing was refused for a limit: the ramps kept to it. The only refusals are the
    // interlock's, which undid the exploration's moves out of the band.
    let text = log_of(&server_log);
    let refusals: Vec<&str> = text.lines().filter(|l| l.contains("refused:")).collect();
    assert!(
        refusals
            .iter()
            .all(|l| l.contains("status=interlock_tripped")),
        "{refusals:?}"
    );
    assert!(summary["interlock_trips"].as_u64().is_some(), "{summary}");
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &[physics]);
}

#[test]
fn a_policy_deploys_through_the_ioc_in_ramps_never_refused_always_in_band() {
    let Some(python) =
        python("a_policy_deploys_through_the_ioc_in_ramps_never_refused_always_in_band")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let (ioc_log, log) = (dir.path().join("ioc.log"), dir.path().join("server.log"));
    let (stats, deploy) = (dir.path().join("stats.json"), dir.path().join("deploy.csv"));
    // A policy that sets every cavity to 0.02 (20.19 MeV, in band), from a tiny run's
    // checkpoint; the linac starts at -0.04 (19.71 MeV, in band too), 0.06 away.
    let trained = dir.path().join("run");
    let status = lcrl_tests::learner(None, 200, 1, &small_config(dir.path()), &trained)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .expect("learner");
    assert!(status.success(), "training the policy");
    let policy = lcrl_tests::constant_policy(&trained, 0.02f32.atanh(), dir.path());
    let run = run_id("epdep");
    let ca = Ca::new();
    let mut procs = Processes::new(&run);
    let physics = start_ioc(
        &mut procs,
        &python,
        &ca,
        "ioc",
        &["--start", "-0.04"],
        &ioc_log,
    );
    let stats_arg = stats.to_str().expect("utf-8 path");
    let protection = [
        "--max-step-change",
        "0.05",
        "--energy-interlock",
        "--stats-file",
        stats_arg,
    ];
    start_epics_server(&mut procs, &python, &ca, &run, &protection, &log);
    let began = Instant::now();
    let out = Command::new(bin("actor"))
        .args(["--run-id", run.as_str(), "--problem", "8d", "--policy"])
        .arg(&policy)
        .args(["--episodes", "3", "--timeout-s", "20", "--log"])
        .arg(&deploy)
        .output()
        .expect("actor --policy");
    let wall = began.elapsed();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{text}
{}",
        procs.log_tails()
    );
    assert!(text.contains("3 episodes completed, 0 refused"), "{text}");
    let mut reader = csv::Reader::from_path(&deploy).expect("the deploy log");
    let header = reader.headers().expect("header").clone();
    let (status_at, in_band_at) = (
        header.iter().position(|h| h == "status").expect("status"),
        header.iter().position(|h| h == "in_band").expect("in_band"),
    );
    let rows: Vec<csv::StringRecord> = reader.records().map(|r| r.expect("row")).collect();
    let ramps = rows.iter().filter(|r| &r[status_at] == "ramp").count();
    // 0.06 in steps of at most 0.045: one step on the way, then the policy's own.
    assert_eq!(ramps, 1, "{rows:?}");
    // Measured by the IOC's PVs at every applied step: in band all the way.
    assert!(rows.iter().all(|r| &r[in_band_at] == "1"), "{rows:?}");
    stop(&mut procs, "env-server");
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("--stats-file"))
            .expect("JSON");
    assert_eq!(record["refused"], serde_json::json!({}), "{record}");
    assert_eq!(record["interlock_trips"], 0, "{record}");
    assert!(
        record["max_step_change_applied"].as_f64().unwrap() <= 0.05,
        "{record}"
    );
    eprintln!("deployment through the IOC: 3 episodes, {ramps} ramp step(s), {wall:.2?}");
    assert_nothing_left(&run);
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &[physics]);
}

/// Sends SIGTERM to a process when dropped, and waits (up to 20 s) for it to go.
struct StopOnDrop(u32);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        let proc = format!("/proc/{}", self.0);
        if Path::new(&proc).exists() {
            let _ = Command::new("kill")
                .args(["-TERM", &self.0.to_string()])
                .status();
            let deadline = Instant::now() + Duration::from_secs(20);
            // A zombie (state Z) has exited: its parent, the test, reaps it later.
            while Instant::now() < deadline
                && std::fs::read_to_string(format!("{proc}/stat"))
                    .is_ok_and(|s| !s.contains(") Z "))
            {
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// The lines of `path` holding `needle`.
fn count_in(path: &Path, needle: &str) -> usize {
    log_of(path).lines().filter(|l| l.contains(needle)).count()
}

#[test]
fn training_through_epics_survives_a_stuck_cavity_and_a_killed_ioc() {
    let Some(python) = python("training_through_epics_survives_a_stuck_cavity_and_a_killed_ioc")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let ioc_log = dir.path().join("ioc.log");
    let ca = Ca::new();
    // The learner's bookkeeping only; run_local.sh makes the run id.
    let mut procs = Processes::new(&run_id("eptrain"));
    let mut physics = vec![start_ioc(&mut procs, &python, &ca, "ioc", &[], &ioc_log)];

    let config = dir.path().join("config.toml");
    std::fs::write(
        &config,
        "[td3]\nwarmup = 100\nbatch_size = 32\nhidden = [32, 32]\n\n\
         [eval]\nevery = 100\nconfigurations = 5\n",
    )
    .expect("config");
    let run_dir = dir.path().join("run");
    let log = dir.path().join("run_local.log");
    let steps = 300;
    let env_cmd = format!(
        "{} -m lcrl_env.epics --problem 8d --settle-timeout-ms 250 --ca-timeout-s 1",
        python.display()
    );
    let mut command = Command::new("bash");
    command
        .arg(workspace_root().join("deploy/run_local.sh"))
        .args(["--env-cmd", &env_cmd, "--problem", "8d"])
        .args([
            "--steps",
            &steps.to_string(),
            "--actors",
            "1",
            "--seed",
            "5",
        ])
        .arg("--config")
        .arg(&config)
        .arg("--run-dir")
        .arg(&run_dir)
        // The binaries are built (see lcrl_tests::bin); cargo's lock is held while tests run.
        .env("CARGO", "true")
        // The actor's "the machine answers again" is at info.
        .env("RUST_LOG", "info");
    ca.env(&mut command);
    let pid = procs.spawn("run_local", &mut command, &log);
    // On a failure, SIGTERM run_local first: it stops every process of its run (a SIGKILL,
    // as Processes gives, would leave them running).
    let _stop_run = StopOnDrop(pid);
    let server_log = run_dir.join("logs/env-server.log");
    let actor_log = run_dir.join("logs/actor-0.log");
    let training = |procs: &mut Processes| {
        assert!(
            procs.running("run_local"),
            "training ended early:\n{}\n{}\n{}",
            log_of(&log),
            log_of(&server_log),
            log_of(&actor_log)
        );
    };
    wait_until("the first evaluation", Duration::from_secs(60), || {
        lcrl_tests::evaluations(&run_dir) >= 1
    });
    training(&mut procs);

    // A stuck cavity: the server answers MachineFault, the actor waits (and does not give up).
    caput(&python, &ca, "R1XSTUCK", "3");
    wait_until(
        "MachineFault answers and a waiting actor",
        Duration::from_secs(20),
        || {
            count_in(&server_log, "status=machine_fault") >= 2
                && count_in(&actor_log, "waiting for the machine") >= 2
        },
    );
    assert!(
        log_of(&server_log).contains("cavity 1L10-3: R1A3GMES reads"),
        "{}",
        log_of(&server_log)
    );
    caput(&python, &ca, "R1XSTUCK", "0");
    wait_until("the actor to carry on", Duration::from_secs(20), || {
        count_in(&actor_log, "the machine answers again") >= 1
    });
    training(&mut procs);

    // The IOC killed mid-run: the server reports the disconnect, the actor waits; a new
    // IOC on the same port and everything carries on.
    procs.signal("ioc", "-KILL");
    procs.wait("ioc", Duration::from_secs(5));
    wait_until(
        "the server to report the lost IOC",
        Duration::from_secs(20),
        || log_of(&server_log).contains("the IOC is gone"),
    );
    let before = count_in(&actor_log, "the machine answers again");
    wait_until(
        "the actor to wait for the IOC",
        Duration::from_secs(20),
        || log_of(&actor_log).contains("the IOC is disconnected"),
    );
    assert!(port_free(ca.server), "the killed IOC's port is held");
    training(&mut procs);
    physics.push(start_ioc(&mut procs, &python, &ca, "ioc", &[], &ioc_log));
    wait_until(
        "the server to see the IOC back",
        Duration::from_secs(30),
        || log_of(&server_log).contains("the IOC is back"),
    );
    wait_until("the actor to carry on", Duration::from_secs(30), || {
        count_in(&actor_log, "the machine answers again") > before
    });

    let code = procs.wait("run_local", Duration::from_secs(120));
    let text = log_of(&log);
    assert_eq!(code, 0, "{text}\n{}", log_of(&server_log));
    let t = transport(&run_dir);
    assert_eq!(t.inserted, steps);
    assert_eq!((t.gaps, t.duplicates), (0, 0));
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("summary.json parses");
    assert_eq!(summary["steps"], steps);
    let server = log_of(&server_log);
    assert!(
        server.contains("reason=\"termination signal (SIGTERM)\""),
        "{server}"
    );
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
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &physics);
}

#[test]
fn an_actor_gives_up_on_a_machine_faulty_for_longer_than_env_wait() {
    let Some(python) = python("an_actor_gives_up_on_a_machine_faulty_for_longer_than_env_wait")
    else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let (ioc_log, log) = (dir.path().join("ioc.log"), dir.path().join("server.log"));
    let run = run_id("epwait");
    let ca = Ca::new();
    let mut procs = Processes::new(&run);
    let physics = start_ioc(&mut procs, &python, &ca, "ioc", &[], &ioc_log);
    // Stuck before anyone moves the machine: every request that moves it is a fault.
    caput(&python, &ca, "R1XSTUCK", "1");
    start_epics_server(
        &mut procs,
        &python,
        &ca,
        &run,
        &["--settle-timeout-ms", "100"],
        &log,
    );
    let config = lcrl_tests::small_config(dir.path());
    procs.spawn(
        "learner",
        &mut lcrl_tests::learner(Some(&run), 4000, 1, &config, &dir.path().join("run")),
        &dir.path().join("learner.log"),
    );
    let actor_log = dir.path().join("actor.log");
    let started = Instant::now();
    procs.spawn(
        "actor",
        lcrl_tests::actor(&run, 0).args(["--env-wait-s", "2"]),
        &actor_log,
    );
    assert_eq!(
        procs.wait("actor", Duration::from_secs(60)),
        1,
        "{}",
        procs.log_tails()
    );
    let text = log_of(&actor_log);
    assert!(
        text.contains("waiting for the machine")
            && text.contains("longer than --env-wait-s")
            && text.contains("R1A1GMES reads"),
        "{text}"
    );
    // It waited (more than the 2 s), and its faults did not count as refusals in a row.
    assert!(started.elapsed() > Duration::from_secs(2));
    assert!(!text.contains("--max-consecutive-refusals)"), "{text}");
    procs.signal("learner", "-TERM");
    procs.wait("learner", Duration::from_secs(30));
    stop(&mut procs, "env-server");
    assert_nothing_left(&run);
    stop(&mut procs, "ioc");
    assert_ioc_gone(&ca, &[physics]);
}
