//! Step round-trip time over the protocol next to the simulator's own step time, so the
//! protocol's overhead is visible: `cargo bench -p lcrl-env-server`.
//!
//! For 8d and north-linac it times, one step at a time, with random in-range actions:
//! 1. the simulator's `Env::step`, in-process;
//! 2. `EnvService::handle` (protection + bookkeeping + the step), in-process, no IPC;
//! 3. a step request from an `EnvClient` to an `env-server serve` child process and back.
//!
//! Prints median and p99 of each. Environment variable `LCRL_BENCH_STEPS` sets the number of
//! timed steps (default 20000).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use lcrl_env_server::serve::{EnvService, ServiceConfig};
use lcrl_env_server::simulator::Simulator;
use lcrl_proto::{EnvClient, EnvRequest, Envelope, RequestKind, RunId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const BIN: &str = env!("CARGO_BIN_EXE_env-server");

fn actions(n: usize, dim: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| (0..dim).map(|_| rng.random_range(-1.0..=1.0)).collect())
        .collect()
}

/// Median and 99th percentile, in microseconds.
fn quantiles(mut samples: Vec<Duration>) -> (f64, f64) {
    samples.sort();
    let at =
        |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e6;
    (at(0.5), at(0.99))
}

fn time_each(actions: &[Vec<f64>], mut f: impl FnMut(&[f64])) -> Vec<Duration> {
    // Warm caches and branch predictors with the first tenth, untimed.
    for a in &actions[..actions.len() / 10] {
        f(a);
    }
    actions
        .iter()
        .map(|a| {
            let t = Instant::now();
            f(a);
            t.elapsed()
        })
        .collect()
}

struct ServerProcess {
    child: Child,
    run: RunId,
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        // SIGTERM by PID for a clean exit; SIGKILL if it does not come.
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = self.run.release();
    }
}

fn bench(problem: &str, steps: usize) -> Result<Vec<(String, f64, f64)>, String> {
    let simulator = Simulator::new(problem, None, None).map_err(|e| e.to_string())?;
    let dim = simulator.spec().action_dim;
    let actions = actions(steps + steps / 10, dim, 1);
    let mut rows = Vec::new();

    let mut env = simulator.make_env(0).map_err(|e| e.to_string())?;
    env.reset(Some(1)).map_err(|e| e.to_string())?;
    let direct = time_each(&actions, |a| {
        std::hint::black_box(env.step(a).ok());
    });
    let (m, p) = quantiles(direct);
    rows.push(("simulator Env::step, in-process".to_string(), m, p));

    let mut service =
        EnvService::new(simulator, ServiceConfig::default(), 1).map_err(|e| e.to_string())?;
    let mut sequence = 1;
    let reset = EnvRequest::new(Envelope::request(RequestKind::Reset, 1, 1, sequence));
    service.handle(&reset, Instant::now());
    let handled = time_each(&actions, |a| {
        sequence += 1;
        let request =
            EnvRequest::with_values(Envelope::request(RequestKind::Step, 1, 1, sequence), a)
                .expect("bench actions fit");
        std::hint::black_box(service.handle(&request, Instant::now()));
    });
    let (m, p) = quantiles(handled);
    rows.push(("EnvService::handle, in-process".to_string(), m, p));

    // Run ids are short (at most 16 characters).
    let short = if problem == "north-linac" {
        "nl"
    } else {
        problem
    };
    let run = RunId::new(&format!("b{}-{short}", std::process::id())).map_err(|e| e.to_string())?;
    let child = Command::new(BIN)
        .args(["serve", "--problem", problem, "--run-id", run.as_str()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .map_err(|e| format!("starting {BIN}: {e}"))?;
    let server = ServerProcess {
        child,
        run: run.clone(),
    };
    let outcome = (|| {
        let mut client = EnvClient::connect(&run, problem, 1, Duration::from_secs(20))
            .map_err(|e| e.to_string())?;
        client.reset(Some(1)).map_err(|e| e.to_string())?;
        let mut failure = None;
        let round_trips = time_each(&actions, |a| {
            if let Err(e) = client.step(a) {
                failure.get_or_insert(e.to_string());
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        Ok(round_trips)
    })();
    drop(server);
    let (m, p) = quantiles(outcome?);
    rows.push(("step round trip over iceoryx2".to_string(), m, p));
    Ok(rows)
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` would pass other flags: run
    // only when benchmarking.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let steps = std::env::var("LCRL_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000);
    println!("step time, {steps} steps each, random in-range actions (µs)");
    println!(
        "{:<12} {:<36} {:>9} {:>9}",
        "problem", "path", "median", "p99"
    );
    let mut failed = false;
    for problem in ["8d", "north-linac"] {
        match bench(problem, steps) {
            Ok(rows) => {
                for (path, median, p99) in rows {
                    println!("{problem:<12} {path:<36} {median:>9.2} {p99:>9.2}");
                }
            }
            Err(e) => {
                eprintln!("{problem}: {e}");
                failed = true;
            }
        }
    }
    if failed {
        std::process::exit(1);
    }
}
