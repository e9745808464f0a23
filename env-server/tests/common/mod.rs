//! Helpers of the cross-process tests: unique run ids, an env-server child process that is
//! always killed by its PID, and waits with deadlines so no test can hang.

#![allow(dead_code)] // each test file uses a different subset

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use lcrl_proto::{EnvClient, RunId};

pub const BIN: &str = env!("CARGO_BIN_EXE_env-server");
/// The template server of `src/bin/example-env-server.rs` (problem "toy").
pub const EXAMPLE_BIN: &str = env!("CARGO_BIN_EXE_example-env-server");

/// Generous: the machine is shared and a test's server may start while others build.
pub const TIMEOUT: Duration = Duration::from_secs(20);

/// A run id no other test (in this or a parallel test process) uses.
pub fn unique_run(tag: &str) -> RunId {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    // Run ids are short (at most 16 characters): five of the tag, the pid, the counter.
    let tag: String = tag.chars().take(5).collect();
    RunId::new(&format!("{tag}{}-{n}", std::process::id())).expect("test run ids are valid")
}

/// A run of a test: a unique id, and on drop the removal of whatever the run left behind,
/// so a failing test leaves nothing lying around. Declare it before the run's servers and
/// clients, so they are dropped (killed, closed) first.
pub struct Run(pub RunId);

impl Run {
    pub fn new(tag: &str) -> Self {
        Self(unique_run(tag))
    }
}

impl std::ops::Deref for Run {
    type Target = RunId;
    fn deref(&self) -> &RunId {
        &self.0
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        remove_run_files(&self.0);
    }
}

/// An env-server child process. Dropping it kills it (SIGKILL, by PID), so a failing test
/// leaves nothing running.
pub struct Server {
    pub run: RunId,
    pub problem: String,
    child: Option<Child>,
    log: PathBuf,
}

impl Server {
    pub fn start(run: &RunId, problem: &str, extra: &[&str]) -> Self {
        let mut args = vec!["serve", "--problem", problem, "--run-id", run.as_str()];
        args.extend_from_slice(extra);
        Self::spawn(BIN, &args, run, problem)
    }

    /// Any server program: `args` must make it serve `problem` in `run`.
    pub fn spawn(program: &str, args: &[&str], run: &RunId, problem: &str) -> Self {
        let log = std::env::temp_dir().join(format!(
            "lcrl-test-{}-{problem}-{}.log",
            run,
            std::process::id()
        ));
        let log_file = std::fs::File::create(&log).expect("creating the server log");
        let child = Command::new(program)
            .args(args)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log_file)
            .spawn()
            .expect("starting env-server serve");
        Self {
            run: run.clone(),
            problem: problem.to_string(),
            child: Some(child),
            log,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    pub fn connect(&self, actor: u64) -> EnvClient {
        EnvClient::connect(&self.run, &self.problem, actor, TIMEOUT).unwrap_or_else(|e| {
            panic!(
                "connecting to {}: {e}\nserver log:\n{}",
                self.problem,
                self.log_text()
            )
        })
    }

    pub fn log_text(&self) -> String {
        let mut text = String::new();
        if let Ok(mut f) = std::fs::File::open(&self.log) {
            let _ = f.read_to_string(&mut text);
        }
        text
    }

    /// Send `signal` (e.g. "-TERM", "-KILL") to the server's PID.
    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([signal, &self.pid().to_string()])
            .status()
            .expect("running kill");
        assert!(status.success(), "kill {signal} {} failed", self.pid());
    }

    /// Wait for the server to exit, at most `timeout`; kills it and panics on a timeout.
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let child = self.child.as_mut().expect("server already waited for");
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = child.try_wait().expect("waiting for the server") {
                self.child = None;
                return status;
            }
            if Instant::now() >= deadline {
                let _ = child.kill();
                let _ = child.wait();
                self.child = None;
                panic!(
                    "env-server did not exit within {timeout:?}\nlog:\n{}",
                    self.log_text()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// SIGTERM and wait for a clean exit.
    pub fn terminate(&mut self) -> ExitStatus {
        self.signal("-TERM");
        self.wait(TIMEOUT)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
        let _ = std::fs::remove_file(&self.log);
    }
}

/// Remove every file of a run (for cleanup after a failed test only; the tests check that a
/// clean shutdown needs none of this).
pub fn remove_run_files(run: &RunId) {
    let _ = run.release();
    for f in run.leftover_files() {
        let _ = std::fs::remove_file(f);
    }
    let _ = std::fs::remove_dir_all(run.root_dir());
}

/// Poll `f` until it returns `Some` or `timeout` passes.
pub fn eventually<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() >= deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}
