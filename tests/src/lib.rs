//! Support for the cross-process tests in `tests/tests/`: finding the workspace's release
//! binaries, starting processes that are killed on every exit path, the commands of a small
//! 8d run (env-server, learner, actors), reading what a run wrote, and waiting on files and
//! logs with deadlines.
//!
//! It depends on the library crates as a user's program would, and on the release
//! binaries through the processes it starts.
//!
//! The binaries must be built first (`cargo build --release --workspace`, as the README's
//! test command does): a test crate cannot ask cargo for another package's binaries.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use lcrl_proto::RunId;
pub use lcrl_training::transport::TransportStats;

/// The workspace root (where `deploy/` and `target/` are).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lies in the workspace")
        .to_path_buf()
}

/// A release binary of the workspace, beside this test's own `deps/` directory (so a
/// custom `CARGO_TARGET_DIR` works too).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary's path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test binaries lie in <target>/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --release --workspace` before these tests",
        path.display()
    );
    path
}

/// A run id of this test process's own: `tag` (at most 6 characters) and the pid.
pub fn run_id(tag: &str) -> RunId {
    RunId::new(&format!("{tag}{}", std::process::id())).expect("valid run id")
}

/// The processes a test started: stopped (SIGTERM, then SIGKILL after [`TERM_GRACE`]) on
/// every exit path that did not stop them itself, after which the run's files of dead nodes
/// are removed.
pub struct Processes {
    /// Each process's name, handle and log file.
    children: Vec<(String, Child, PathBuf)>,
    run: RunId,
}

impl Processes {
    pub fn new(run: &RunId) -> Self {
        Self {
            children: Vec::new(),
            run: run.clone(),
        }
    }

    /// Start `command` as `name` with stdout and stderr into `log`; its pid.
    pub fn spawn(&mut self, name: &str, command: &mut Command, log: &Path) -> u32 {
        let file = std::fs::File::create(log).expect("log file");
        let child = command
            .stdout(Stdio::from(file.try_clone().expect("log file")))
            .stderr(Stdio::from(file))
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        let pid = child.id();
        // A restarted process takes the name of the one it replaces.
        self.children.retain(|(n, ..)| n != name);
        self.children
            .push((name.to_string(), child, log.to_path_buf()));
        pid
    }

    pub fn child(&mut self, name: &str) -> &mut Child {
        &mut self
            .children
            .iter_mut()
            .find(|(n, ..)| n == name)
            .unwrap_or_else(|| panic!("no process {name}"))
            .1
    }

    /// The last lines of every process's log, for a failure message: a test that timed out
    /// waiting shows what each process was doing (their temporary directory is gone after).
    pub fn log_tails(&self) -> String {
        const LINES: usize = 25;
        let mut text = String::new();
        for (name, _, log) in &self.children {
            let all = log_of(log);
            let lines: Vec<&str> = all.lines().collect();
            let tail = &lines[lines.len().saturating_sub(LINES)..];
            text.push_str(&format!(
                "--- {name} ({}):\n{}\n",
                log.display(),
                tail.join("\n")
            ));
        }
        text
    }

    /// Whether `name` is still running.
    pub fn running(&mut self, name: &str) -> bool {
        self.child(name).try_wait().expect("try_wait").is_none()
    }

    /// Wait for `name` to exit; its exit status code (-1 when killed by a signal).
    pub fn wait(&mut self, name: &str, timeout: Duration) -> i32 {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child(name).try_wait().expect("try_wait") {
                return status.code().unwrap_or(-1);
            }
            assert!(
                Instant::now() < deadline,
                "{name} did not exit within {timeout:?}\n{}",
                self.log_tails()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Send `signal` (as `kill` spells it: "-TERM", "-KILL", …) to `name`.
    pub fn signal(&mut self, name: &str, signal: &str) {
        let pid = self.child(name).id();
        let status = Command::new("kill")
            .args([signal, &pid.to_string()])
            .status()
            .expect("kill");
        assert!(status.success(), "kill {signal} {name}");
    }
}

impl Drop for Processes {
    /// SIGTERM first, so that a script such as `run_local.sh` stops the processes it started
    /// (a failed test would otherwise leave them running); SIGKILL what is left after
    /// [`TERM_GRACE`].
    fn drop(&mut self) {
        let mut live: Vec<&mut Child> = self
            .children
            .iter_mut()
            .map(|(_, child, _)| child)
            .collect();
        live.retain_mut(|child| child.try_wait().ok().flatten().is_none());
        for child in &live {
            let _ = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
        }
        let deadline = Instant::now() + TERM_GRACE;
        while !live.is_empty() && Instant::now() < deadline {
            live.retain_mut(|child| child.try_wait().ok().flatten().is_none());
            std::thread::sleep(Duration::from_millis(20));
        }
        for child in live {
            let _ = child.kill();
            let _ = child.wait();
        }
        let _ = self.run.release();
    }
}

/// How long a process left running at the end of a test has to stop after SIGTERM.
pub const TERM_GRACE: Duration = Duration::from_secs(10);

/// A file's text, or "" while it does not exist.
pub fn log_of(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Poll `ready` every 10 ms until it holds; panics with `what` after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut ready: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !ready() {
        assert!(Instant::now() < deadline, "{what} within {timeout:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A small, fast training configuration for the cross-process tests: short warm-up, small
/// networks and batches, an evaluation every 500 steps (metrics.csv grows mid-run).
pub const SMALL_CONFIG: &str = "[td3]\nwarmup = 100\nbatch_size = 64\nhidden = [64, 64]\n\n\
                                [eval]\nevery = 500\nconfigurations = 10\n";

/// Write [`SMALL_CONFIG`] to `dir/config.toml`; its path.
pub fn small_config(dir: &Path) -> PathBuf {
    let path = dir.join("config.toml");
    std::fs::write(&path, SMALL_CONFIG).expect("writing the config");
    path
}

/// `env-server serve` of the 8d problem in `run`.
pub fn env_server(run: &RunId) -> Command {
    let mut c = Command::new(bin("env-server"));
    c.args(["serve", "--problem", "8d", "--run-id", run.as_str()]);
    c
}

/// `learner train` of Sparse-LC-TD3 on 8d: distributed in `run`, or `--serial` for `None`.
pub fn learner(run: Option<&RunId>, steps: u64, seed: u64, config: &Path, out: &Path) -> Command {
    let mut c = Command::new(bin("learner"));
    c.args(["train", "--problem", "8d", "--agent", "sparse-lc-td3"]);
    c.args(["--steps", &steps.to_string(), "--seed", &seed.to_string()]);
    c.arg("--config").arg(config).arg("--out").arg(out);
    match run {
        Some(run) => c.args(["--run-id", run.as_str()]),
        None => c.arg("--serial"),
    };
    c
}

/// The checkpoint of run directory `run` with its actor's last layer replaced: weights 0
/// and every bias `bias`, so that every output is `tanh(bias)` whatever the input. Written
/// as `dir/constant/checkpoint.safetensors`; the run directory `dir/constant`.
pub fn constant_policy(run: &Path, bias: f32, dir: &Path) -> PathBuf {
    use lcrl_nn::policy_file::{TensorFile, write_tensors};
    let original = TensorFile::read(&run.join("checkpoint.safetensors")).expect("read");
    let last = original
        .names()
        .filter_map(|n| n.strip_prefix("actor.layers.")?.strip_suffix(".bias"))
        .filter_map(|i| i.parse::<usize>().ok())
        .max()
        .expect("actor layers");
    let (weight, bias_name) = (
        format!("actor.layers.{last}.weight"),
        format!("actor.layers.{last}.bias"),
    );
    let tensors: Vec<_> = original
        .names()
        .map(|n| {
            let (shape, values) = original.tensor(n).expect("tensor");
            let values = if n == weight {
                vec![0.0; values.len()]
            } else if n == bias_name {
                vec![bias; values.len()]
            } else {
                values.to_vec()
            };
            (n.to_string(), shape.to_vec(), values)
        })
        .collect();
    let out = dir.join("constant");
    std::fs::create_dir_all(&out).expect("creating the policy's directory");
    let meta = original.metadata.clone().into_iter().collect();
    std::fs::write(
        out.join("checkpoint.safetensors"),
        write_tensors(&tensors, meta).expect("write"),
    )
    .expect("writing the policy");
    out
}

/// An actor of the 8d env-server in `run`.
pub fn actor(run: &RunId, id: u64) -> Command {
    let mut c = Command::new(bin("actor"));
    c.args(["--run-id", run.as_str(), "--problem", "8d"]);
    c.args(["--actor-id", &id.to_string()]);
    c
}

/// The run directory's `transport.json`: what reached the learner from each actor.
pub fn transport(out: &Path) -> TransportStats {
    let text = std::fs::read_to_string(out.join("transport.json")).expect("transport.json");
    serde_json::from_str(&text).expect("transport.json parses")
}

/// Evaluations written to the run directory's `metrics.csv` so far (rows after its header).
pub fn evaluations(out: &Path) -> usize {
    log_of(&out.join("metrics.csv"))
        .lines()
        .count()
        .saturating_sub(1)
}

/// Wait (up to a minute) for the first evaluation in the run directory's `metrics.csv`:
/// the run is under way.
pub fn wait_for_first_evaluation(out: &Path) {
    wait_until("the first evaluation", Duration::from_secs(60), || {
        evaluations(out) >= 1
    });
}

/// The processes whose command line holds `run`'s id (scripts pass it to every process of
/// a run), each as "pid: command line".
pub fn processes_of(run: &RunId) -> Vec<String> {
    let needle = run.as_str().as_bytes();
    std::fs::read_dir("/proc")
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().parse::<u32>().is_ok())
        .filter_map(|e| {
            let cmdline = std::fs::read(e.path().join("cmdline")).ok()?;
            cmdline.windows(needle.len()).any(|w| w == needle).then(|| {
                format!(
                    "{}: {}",
                    e.file_name().to_string_lossy(),
                    String::from_utf8_lossy(&cmdline).replace('\0', " ")
                )
            })
        })
        .collect()
}

/// SIGTERM the process named "env-server": it must exit 0, and (as the run's last
/// process) release the run.
pub fn stop_env_server(procs: &mut Processes, run: &RunId) {
    procs.signal("env-server", "-TERM");
    assert_eq!(procs.wait("env-server", Duration::from_secs(10)), 0);
    let _ = run.release();
}

/// Nothing of the run is left: no shared-memory file and no root directory, even after a
/// process of the run was killed (the last release removes a dead node's files).
pub fn assert_nothing_left(run: &RunId) {
    let leftovers = run.leftover_files();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
    assert!(
        !run.root_dir().exists(),
        "{} remains",
        run.root_dir().display()
    );
}

/// The Python interpreter with `lcrl_env`'s requirements (`deploy/python/requirements.txt`),
/// or `None` (after a SKIP line) when there is none and none can be made outside CI.
///
/// It is `$LCRL_PYTHON`, else `target/python-venv/bin/python`, made (or checked) by running
/// `deploy/python/setup_venv.sh` (pip, from PyPI) once per test binary. If that fails the
/// caller's test fails under CI (`$CI` set) and otherwise passes after the SKIP line.
pub fn python(test: &str) -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("LCRL_PYTHON") {
        return Some(PathBuf::from(path));
    }
    static VENV: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    venv_python(
        &VENV,
        "deploy/python/setup_venv.sh",
        "target/python-venv",
        test,
    )
}

/// The interpreter of `target/gym-venv`, where `deploy/python/lcrl_gym/setup_venv.sh` builds
/// the Gymnasium package's wheel from this checkout (maturin, sharing `target/`) and installs
/// it; `None` after a SKIP line as for [`python`].
pub fn gym_python(test: &str) -> Option<PathBuf> {
    static VENV: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    venv_python(
        &VENV,
        "deploy/python/lcrl_gym/setup_venv.sh",
        "target/gym-venv",
        test,
    )
}

/// The interpreter of `target/tensorboard-venv`, with TensorBoard
/// (`deploy/python/requirements-tensorboard.txt`, installed by
/// `deploy/python/setup_tensorboard_venv.sh`); `None` after a SKIP line as for [`python`].
pub fn tensorboard_python(test: &str) -> Option<PathBuf> {
    static VENV: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    venv_python(
        &VENV,
        "deploy/python/setup_tensorboard_venv.sh",
        "target/tensorboard-venv",
        test,
    )
}

/// Runs `script` once per test binary (the README's test command alone sets the venvs up;
/// each script is quick when its venv is already there) and gives `dir`'s interpreter.
fn venv_python(
    venv: &OnceLock<Result<PathBuf, String>>,
    script: &str,
    dir: &str,
    test: &str,
) -> Option<PathBuf> {
    let venv = venv.get_or_init(|| {
        let root = workspace_root();
        let out = Command::new("bash")
            .arg(root.join(script))
            // The workspace's target directory: maturin reuses its compiled crates.
            .env("CARGO_TARGET_DIR", root.join("target"))
            .output()
            .map_err(|e| format!("running {script}: {e}"))?;
        let python = root.join(dir).join("bin/python");
        if out.status.success() && python.exists() {
            Ok(python)
        } else {
            Err(format!(
                "{script} failed ({}): {}{}",
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            ))
        }
    });
    match venv {
        Ok(python) => Some(python.clone()),
        Err(why) => {
            assert!(std::env::var_os("CI").is_none(), "{test}: {why}");
            // Straight to stderr, past the test harness's capture, so the skip is seen.
            let _ = writeln!(std::io::stderr(), "SKIP {test}: {why}");
            None
        }
    }
}

/// Whether `pid` is running (a zombie has exited; only its parent's wait is missing).
pub fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|stat| {
            !stat
                .rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
        .unwrap_or(false)
}
