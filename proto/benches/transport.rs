//! Transport benchmarks of the distributed runtime, over the real services of
//! `lcrl_proto::runtime`, between separate processes as in a deployment:
//! `cargo bench -p lcrl-proto --bench transport`.
//!
//! 1. **Transitions actor → learner.** One subscriber process (the learner's role: drain the
//!    subscriber, then wait on `transitions-ready`) and 1, 2 or 4 publisher processes (the
//!    actor's role: `publish_transition`, retry until delivered, then notify), at obs and
//!    action dimension 8 and 197. Saturated: publishers send as fast as backpressure lets
//!    them, so latency there is mostly time in the learner's queue. Paced: one publisher
//!    sends one transition every `LCRL_BENCH_PACE_US` µs, so latency is the idle learner's
//!    wake-up and receive. The publish time (CLOCK_MONOTONIC, system-wide) travels in the
//!    transition itself: its `observables` field carries it as three exact 24-bit integers
//!    (the message is sent whole either way, so this costs nothing extra).
//! 2. **Policy broadcast.** This process publishes a 131,072-`f32` policy (0.5 MiB) with
//!    `publish_policy` and notifies `policy-ready`, as the learner does; 4 subscriber
//!    processes wait on `policy-ready`, copy the newest slice out (as the actor's
//!    `latest_policy` does), check it is whole, and take the time. Their receive times come
//!    back over their stdout pipes (a side channel outside the timed path); the next
//!    broadcast goes out once all 4 have reported.
//!
//! Every configuration has its own run id, releases it at the end and checks that no file is
//! left; child processes die with this one (`PR_SET_PDEATHSIG`) and are killed if it fails.
//!
//! Environment: `LCRL_BENCH_TRANSITIONS` timed transitions per saturated configuration
//! (default 1000000, split over the publishers), `LCRL_BENCH_PACED` paced transitions (default
//! 5000), `LCRL_BENCH_PACE_US` (default 100), `LCRL_BENCH_BROADCASTS` timed broadcasts
//! (default 1000).

use std::error::Error;
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, ExitCode, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::Duration;

use lcrl_proto::RunId;
use lcrl_proto::iceoryx2::port::update_connections::UpdateConnections as _;
use lcrl_proto::runtime::{
    PolicyHeader, RuntimeServiceNames, TransitionMsg, TransitionView, listener, notifier,
    policy_publisher, policy_service, policy_subscriber, publish_policy, publish_transition,
    run_node, transition_publisher, transition_service, transition_subscriber,
};

type BenchResult<T> = Result<T, Box<dyn Error>>;

/// Set in a child process: which role it plays.
const ROLE: &str = "LCRL_BENCH_ROLE";
const ROLE_LEARNER: &str = "transition-learner";
const ROLE_ACTOR: &str = "transition-actor";
const ROLE_POLICY_ACTOR: &str = "policy-actor";

/// The broadcast policy: 131,072 `f32` = 0.5 MiB.
const POLICY_PARAMS: usize = 131_072;
const POLICY_SUBSCRIBERS: usize = 4;
/// Untimed rounds first: page faults of fresh shared memory, cold caches.
const WARMUP_TRANSITIONS: u64 = 2_000;
const WARMUP_BROADCASTS: u64 = 50;
/// Nothing in a healthy run takes this long; past it the bench fails instead of hanging.
const PATIENCE: Duration = Duration::from_secs(120);

fn var<T: std::str::FromStr>(name: &str, default: T) -> BenchResult<T> {
    match std::env::var(name) {
        Ok(text) => text
            .parse()
            .map_err(|_| format!("{name}={text:?} is not a valid number").into()),
        Err(_) => Ok(default),
    }
}

fn required(name: &str) -> BenchResult<String> {
    std::env::var(name).map_err(|_| format!("{name} is not set (set by the parent)").into())
}

/// CLOCK_MONOTONIC in nanoseconds: one clock for every process of the machine.
fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// A u64 as three `f32` holding 24-bit integers each: exact, and every value a plain
/// finite float (no bit patterns that could be NaNs).
fn encode_time(t: u64) -> [f32; 3] {
    const MASK: u64 = (1 << 24) - 1;
    [
        (t & MASK) as f32,
        ((t >> 24) & MASK) as f32,
        (t >> 48) as f32,
    ]
}

fn decode_time(parts: &[f32]) -> BenchResult<u64> {
    match parts {
        [a, b, c] => Ok(*a as u64 | (*b as u64) << 24 | (*c as u64) << 48),
        _ => Err(format!("a transition carries {} observables, not 3", parts.len()).into()),
    }
}

/// Median and 99th percentile (nearest rank) of `samples` in ns, returned in µs.
fn quantiles(samples: &mut [u64]) -> (f64, f64) {
    if samples.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    samples.sort_unstable();
    let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
    (at(0.5), at(0.99))
}

fn main() -> ExitCode {
    let outcome = match std::env::var(ROLE).ok().as_deref() {
        None => parent(),
        Some(role) => {
            die_with_parent();
            match role {
                ROLE_LEARNER => transition_learner(),
                ROLE_ACTOR => transition_actor(),
                ROLE_POLICY_ACTOR => policy_actor(),
                other => Err(format!("unknown {ROLE} {other:?}").into()),
            }
        }
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("transport bench: {e}");
            ExitCode::FAILURE
        }
    }
}

/// A child must not outlive the bench, even one killed with -9.
fn die_with_parent() {
    // SAFETY: prctl with PR_SET_PDEATHSIG only sets a flag of this process.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) };
    // The parent may have died before the flag was set: then this process was reparented.
    if std::env::var("LCRL_BENCH_PARENT").ok()
        != Some(std::os::unix::process::parent_id().to_string())
    {
        std::process::exit(1);
    }
}

// ---------------------------------------------------------------------------------------
// The parent: starts the children, collects their results, prints the tables.

/// A child process with its stdout read line by line on a thread of its own (so a read
/// can time out), killed on drop unless it has exited.
struct Proc {
    name: String,
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<String>,
}

impl Proc {
    fn spawn(name: &str, run: &RunId, role: &str, vars: &[(&str, String)]) -> BenchResult<Self> {
        let exe = std::env::current_exe()?;
        let mut command = Command::new(exe);
        command
            .env(ROLE, role)
            .env("LCRL_BENCH_RUN", run.as_str())
            .env("LCRL_BENCH_PARENT", std::process::id().to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        for (key, value) in vars {
            command.env(key, value);
        }
        let mut child = command
            .spawn()
            .map_err(|e| format!("starting {name}: {e}"))?;
        let stdout = child.stdout.take().ok_or("child without stdout")?;
        let stdin = child.stdin.take();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Self {
            name: name.to_string(),
            child,
            stdin,
            lines,
        })
    }

    fn line(&self, timeout: Duration) -> BenchResult<String> {
        self.lines.recv_timeout(timeout).map_err(|e| match e {
            RecvTimeoutError::Timeout => {
                format!("{} said nothing for {timeout:?}", self.name).into()
            }
            RecvTimeoutError::Disconnected => format!("{} exited early", self.name).into(),
        })
    }

    fn expect(&self, word: &str) -> BenchResult<()> {
        let line = self.line(PATIENCE)?;
        if line == word {
            Ok(())
        } else {
            Err(format!("{} said {line:?}, expected {word:?}", self.name).into())
        }
    }

    fn say(&mut self, word: &str) -> BenchResult<()> {
        let stdin = self.stdin.as_mut().ok_or("stdin already closed")?;
        writeln!(stdin, "{word}")?;
        stdin.flush()?;
        Ok(())
    }

    /// Wait for a clean exit (status 0) within the patience.
    fn finish(mut self) -> BenchResult<()> {
        self.stdin = None;
        let deadline = std::time::Instant::now() + PATIENCE;
        loop {
            if let Some(status) = self.child.try_wait()? {
                return if status.success() {
                    Ok(())
                } else {
                    Err(format!("{} exited with {status}", self.name).into())
                };
            }
            if std::time::Instant::now() > deadline {
                return Err(format!("{} did not exit", self.name).into());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

/// A run of the bench's own: on every exit path, after its processes are gone, the files
/// of its dead nodes are removed; a clean end also checks that nothing is left.
struct BenchRun {
    run: RunId,
}

impl BenchRun {
    fn new(tag: &str) -> BenchResult<Self> {
        // At most 16 characters: a tag of 4, the pid of up to 7 digits.
        let run = RunId::new(&format!("bt{tag}{}", std::process::id()))?;
        let _ = run.release();
        Ok(Self { run })
    }

    fn close(self) -> BenchResult<()> {
        let alive = self.run.release()?;
        let left = self.run.leftover_files();
        if alive != 0 || !left.is_empty() {
            return Err(format!(
                "run {} left {alive} live nodes and files {left:?}",
                self.run
            )
            .into());
        }
        Ok(())
    }
}

impl Drop for BenchRun {
    fn drop(&mut self) {
        let _ = self.run.release();
    }
}

struct TransitionRow {
    dim: usize,
    publishers: usize,
    paced: bool,
    transitions: u64,
    per_second: f64,
    median_us: f64,
    p99_us: f64,
    gaps: u64,
    duplicates: u64,
}

fn transitions(
    tag: &str,
    dim: usize,
    publishers: usize,
    per_publisher: u64,
    pace_us: u64,
) -> BenchResult<TransitionRow> {
    let bench = BenchRun::new(tag)?;
    let vars = |extra: Vec<(&'static str, String)>| {
        let mut v = vec![
            ("LCRL_BENCH_DIM", dim.to_string()),
            ("LCRL_BENCH_PUBLISHERS", publishers.to_string()),
            ("LCRL_BENCH_COUNT", per_publisher.to_string()),
            ("LCRL_BENCH_PACE_US", pace_us.to_string()),
        ];
        v.extend(extra);
        v
    };
    let learner = Proc::spawn("learner", &bench.run, ROLE_LEARNER, &vars(vec![]))?;
    learner.expect("ready")?;
    let mut actors = Vec::new();
    for k in 0..publishers {
        actors.push(Proc::spawn(
            &format!("actor {k}"),
            &bench.run,
            ROLE_ACTOR,
            &vars(vec![("LCRL_BENCH_ACTOR", k.to_string())]),
        )?);
    }
    for actor in &actors {
        actor.expect("ready")?;
    }
    for actor in &mut actors {
        actor.say("go")?;
    }
    let line = learner.line(PATIENCE)?;
    let fields = parse_fields(&line, "result")?;
    for actor in actors {
        actor.finish()?;
    }
    learner.finish()?;
    bench.close()?;
    Ok(TransitionRow {
        dim,
        publishers,
        paced: pace_us > 0,
        transitions: field(&fields, "count")?,
        per_second: field(&fields, "per_second")?,
        median_us: field(&fields, "median_us")?,
        p99_us: field(&fields, "p99_us")?,
        gaps: field(&fields, "gaps")?,
        duplicates: field(&fields, "duplicates")?,
    })
}

fn parse_fields(line: &str, head: &str) -> BenchResult<Vec<(String, String)>> {
    let mut words = line.split_whitespace();
    if words.next() != Some(head) {
        return Err(format!("expected a {head} line, got {line:?}").into());
    }
    Ok(words
        .filter_map(|w| w.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect())
}

fn field<T: std::str::FromStr>(fields: &[(String, String)], key: &str) -> BenchResult<T> {
    fields
        .iter()
        .find(|(k, _)| k == key)
        .and_then(|(_, v)| v.parse().ok())
        .ok_or_else(|| format!("result without a valid {key}").into())
}

struct BroadcastRow {
    broadcasts: usize,
    all_median_us: f64,
    all_p99_us: f64,
    max_median_us: f64,
    max_p99_us: f64,
    publish_median_us: f64,
}

fn broadcast(broadcasts: u64) -> BenchResult<BroadcastRow> {
    let bench = BenchRun::new("pol")?;
    let mut actors = Vec::new();
    for k in 0..POLICY_SUBSCRIBERS {
        actors.push(Proc::spawn(
            &format!("policy actor {k}"),
            &bench.run,
            ROLE_POLICY_ACTOR,
            &[],
        )?);
    }
    let (mut each, mut worst, mut publish_cost) = (Vec::new(), Vec::new(), Vec::new());
    {
        let node = run_node(&bench.run)?;
        let names = RuntimeServiceNames::new(&bench.run);
        let service = policy_service(&node, &names)?;
        let publisher = policy_publisher(&service, POLICY_PARAMS)?;
        let ready = notifier(&node, &names.policy_ready)?;
        for actor in &actors {
            actor.expect("ready")?;
        }
        publisher.update_connections()?;
        let mut params = vec![0.25f32; POLICY_PARAMS];
        let total = WARMUP_BROADCASTS + broadcasts;
        for version in 1..=total {
            // First and last parameter carry the version: a subscriber checks it got the
            // whole slice of this very publication.
            params[0] = version as f32;
            params[POLICY_PARAMS - 1] = version as f32;
            let header = PolicyHeader {
                version,
                final_flag: u32::from(version == total),
                ..Default::default()
            };
            let sent = monotonic_ns();
            publish_policy(&publisher, &header, &params)?;
            let _ = ready.notify();
            let published = monotonic_ns();
            let mut slowest = 0;
            for actor in &actors {
                let fields = parse_fields(&actor.line(PATIENCE)?, "got")?;
                let got_version: u64 = field(&fields, "version")?;
                if got_version != version {
                    return Err(format!(
                        "{} got version {got_version}, expected {version}",
                        actor.name
                    )
                    .into());
                }
                let latency = field::<u64>(&fields, "at")?.saturating_sub(sent);
                if version > WARMUP_BROADCASTS {
                    each.push(latency);
                }
                slowest = slowest.max(latency);
            }
            if version > WARMUP_BROADCASTS {
                worst.push(slowest);
                publish_cost.push(published - sent);
            }
            // Let the subscribers settle back into their wait, as between the learner's
            // publications.
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    for actor in actors {
        actor.finish()?;
    }
    bench.close()?;
    let (all_median_us, all_p99_us) = quantiles(&mut each);
    let (max_median_us, max_p99_us) = quantiles(&mut worst);
    let (publish_median_us, _) = quantiles(&mut publish_cost);
    Ok(BroadcastRow {
        broadcasts: worst.len(),
        all_median_us,
        all_p99_us,
        max_median_us,
        max_p99_us,
        publish_median_us,
    })
}

fn parent() -> BenchResult<()> {
    let total: u64 = var("LCRL_BENCH_TRANSITIONS", 1_000_000)?;
    let paced: u64 = var("LCRL_BENCH_PACED", 5_000)?;
    let pace_us: u64 = var("LCRL_BENCH_PACE_US", 100)?;
    let broadcasts: u64 = var("LCRL_BENCH_BROADCASTS", 1_000)?;
    if pace_us == 0 {
        return Err("LCRL_BENCH_PACE_US must be positive".into());
    }
    println!(
        "lcrl transport bench: {} cores, TransitionMsg {} bytes; warm-up {WARMUP_TRANSITIONS} \
         transitions per publisher and {WARMUP_BROADCASTS} broadcasts untimed",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::mem::size_of::<TransitionMsg>()
    );
    println!();
    println!(
        "transitions actor -> learner (retry until delivered; learner drains, then waits on transitions-ready)"
    );
    println!(
        "{:>4} {:>10} {:>14} {:>11} {:>14} {:>12} {:>10} {:>6}",
        "dims", "publishers", "mode", "transitions", "transitions/s", "median µs", "p99 µs", "lost"
    );
    let mut configs = Vec::new();
    for dim in [8usize, 197] {
        for publishers in [1usize, 2, 4] {
            configs.push((dim, publishers, total / publishers as u64, 0));
        }
        configs.push((dim, 1, paced, pace_us));
    }
    for (n, (dim, publishers, count, pace)) in configs.into_iter().enumerate() {
        let row = transitions(&format!("t{n}"), dim, publishers, count, pace)?;
        let mode = if row.paced {
            format!("paced {pace}µs")
        } else {
            "saturated".to_string()
        };
        println!(
            "{:>4} {:>10} {:>14} {:>11} {:>14.0} {:>12.1} {:>10.1} {:>6}",
            row.dim,
            row.publishers,
            mode,
            row.transitions,
            row.per_second,
            row.median_us,
            row.p99_us,
            row.gaps + row.duplicates
        );
    }
    println!();
    println!(
        "policy broadcast: {POLICY_PARAMS} f32 ({} KiB) to {POLICY_SUBSCRIBERS} subscriber processes, \
         publish -> each has the whole slice copied out",
        POLICY_PARAMS * 4 / 1024
    );
    let row = broadcast(broadcasts)?;
    println!(
        "{:>10} {:>16} {:>13} {:>16} {:>13} {:>18}",
        "broadcasts",
        "each median µs",
        "each p99 µs",
        "max-of-4 med µs",
        "max-of-4 p99",
        "publish call µs"
    );
    println!(
        "{:>10} {:>16.1} {:>13.1} {:>16.1} {:>13.1} {:>18.1}",
        row.broadcasts,
        row.all_median_us,
        row.all_p99_us,
        row.max_median_us,
        row.max_p99_us,
        row.publish_median_us
    );
    println!();
    println!("every run released; no shared-memory files left");
    Ok(())
}

// ---------------------------------------------------------------------------------------
// The children.

/// The learner's side: drain the subscriber, copy each transition out as a replay insert
/// does, check sequence numbers, and wait on `transitions-ready` when nothing is there.
fn transition_learner() -> BenchResult<()> {
    let run = RunId::new(&required("LCRL_BENCH_RUN")?)?;
    let dim: usize = var("LCRL_BENCH_DIM", 0)?;
    let publishers: usize = var("LCRL_BENCH_PUBLISHERS", 0)?;
    let count: u64 = var("LCRL_BENCH_COUNT", 0)?;
    let expected = WARMUP_TRANSITIONS + count;
    let result = {
        let node = run_node(&run)?;
        let names = RuntimeServiceNames::new(&run);
        let service = transition_service(&node, &names)?;
        let subscriber = transition_subscriber(&service)?;
        let ready = listener(&node, &names.transitions_ready)?;
        println!("ready");
        let mut last = vec![0u64; publishers];
        let (mut gaps, mut duplicates) = (0u64, 0u64);
        let mut latencies = Vec::with_capacity((count as usize) * publishers);
        let (mut first_sent, mut last_received) = (u64::MAX, 0u64);
        let mut replay = vec![0f32; 3 * dim + 1];
        let deadline = std::time::Instant::now() + PATIENCE;
        while last.iter().any(|&s| s < expected) {
            let Some(sample) = subscriber.receive()? else {
                ready.timed_wait(|_| {}, Duration::from_millis(10))?;
                if std::time::Instant::now() > deadline {
                    return Err(format!("learner: transitions stopped at {last:?}").into());
                }
                continue;
            };
            let received = monotonic_ns();
            let msg = sample.payload();
            let actor = msg.actor_id as usize;
            if actor >= publishers {
                return Err(format!("transition from unknown actor {actor}").into());
            }
            let seen = &mut last[actor];
            if msg.sequence <= *seen {
                duplicates += 1;
                continue;
            }
            gaps += msg.sequence - *seen - 1;
            *seen = msg.sequence;
            let view = msg.view()?;
            if view.obs.len() != dim || view.action.len() != dim {
                return Err(
                    format!("transition of {} dims, expected {dim}", view.obs.len()).into(),
                );
            }
            replay[..dim].copy_from_slice(view.obs);
            replay[dim..2 * dim].copy_from_slice(view.action);
            replay[2 * dim..3 * dim].copy_from_slice(view.next_obs);
            replay[3 * dim] = view.reward[0];
            let sent = decode_time(view.observables)?;
            drop(sample);
            if msg_is_timed(*seen) {
                latencies.push(received.saturating_sub(sent));
                first_sent = first_sent.min(sent);
                last_received = received;
            }
        }
        let n = latencies.len() as u64;
        let per_second = n as f64 / ((last_received.saturating_sub(first_sent)) as f64 / 1e9);
        let (median, p99) = quantiles(&mut latencies);
        format!(
            "result count={n} per_second={per_second:.0} median_us={median:.2} p99_us={p99:.2} \
             gaps={gaps} duplicates={duplicates}"
        )
    };
    run.release()?;
    println!("{result}");
    Ok(())
}

fn msg_is_timed(sequence: u64) -> bool {
    sequence > WARMUP_TRANSITIONS
}

/// The actor's side: `publish_transition` (blocking while the learner's buffer is full),
/// then notify `transitions-ready`, as `actor`'s `PublishAdder` does.
fn transition_actor() -> BenchResult<()> {
    let run = RunId::new(&required("LCRL_BENCH_RUN")?)?;
    let dim: usize = var("LCRL_BENCH_DIM", 0)?;
    let count: u64 = var("LCRL_BENCH_COUNT", 0)?;
    let pace = Duration::from_micros(var("LCRL_BENCH_PACE_US", 0)?);
    let actor_id: u64 = var("LCRL_BENCH_ACTOR", 0)?;
    {
        let node = run_node(&run)?;
        let names = RuntimeServiceNames::new(&run);
        let service = transition_service(&node, &names)?;
        let publisher = transition_publisher(&service)?;
        let ready = notifier(&node, &names.transitions_ready)?;
        let mut obs: Vec<f32> = (0..dim).map(|i| i as f32 * 0.01).collect();
        let action: Vec<f32> = (0..dim).map(|i| -(i as f32) * 0.01).collect();
        let next_obs = obs.clone();
        let send = |sequence: u64, obs: &[f32]| -> BenchResult<usize> {
            let stamp = encode_time(monotonic_ns());
            let view = TransitionView {
                obs,
                action: &action,
                reward: &[-1.0],
                next_obs: &next_obs,
                done: 0.0,
                observables: &stamp,
                alpha: &[],
            };
            let delivered = publish_transition(&publisher, actor_id, sequence, &view)?;
            let _ = ready.notify();
            Ok(delivered)
        };
        let deadline = std::time::Instant::now() + PATIENCE;
        let mut sequence = 1;
        while sequence <= WARMUP_TRANSITIONS {
            if send(sequence, &obs)? == 0 {
                // Not connected to the learner yet: what was sent reached no one.
                publisher.update_connections()?;
                if std::time::Instant::now() > deadline {
                    return Err("actor: no learner connected".into());
                }
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            sequence += 1;
        }
        println!("ready");
        let mut line = String::new();
        std::io::stdin().read_line(&mut line)?;
        if line.trim() != "go" {
            return Err(format!("actor: expected go, got {line:?}").into());
        }
        for sequence in WARMUP_TRANSITIONS + 1..=WARMUP_TRANSITIONS + count {
            if !pace.is_zero() {
                std::thread::sleep(pace);
            }
            obs[0] = sequence as f32;
            if send(sequence, &obs)? == 0 {
                return Err("actor: the learner disconnected".into());
            }
        }
    }
    run.release()?;
    Ok(())
}

/// An actor's policy side: wait on `policy-ready`, take the newest policy, copy it out,
/// check it, report when it had it.
fn policy_actor() -> BenchResult<()> {
    let run = RunId::new(&required("LCRL_BENCH_RUN")?)?;
    {
        let node = run_node(&run)?;
        let names = RuntimeServiceNames::new(&run);
        let service = policy_service(&node, &names)?;
        let subscriber = policy_subscriber(&service)?;
        let ready = listener(&node, &names.policy_ready)?;
        println!("ready");
        let mut out = std::io::stdout().lock();
        let mut idle_since = std::time::Instant::now();
        loop {
            let mut newest: Option<(PolicyHeader, Vec<f32>)> = None;
            while let Some(sample) = subscriber.receive()? {
                newest = Some((*sample.user_header(), sample.payload().to_vec()));
            }
            let Some((header, params)) = newest else {
                ready.timed_wait(|_| {}, Duration::from_millis(100))?;
                if idle_since.elapsed() > PATIENCE {
                    return Err("policy actor: no policy for too long".into());
                }
                continue;
            };
            let at = monotonic_ns();
            idle_since = std::time::Instant::now();
            let v = header.version as f32;
            if params.len() != POLICY_PARAMS
                || header.param_count != POLICY_PARAMS as u64
                || params[0] != v
                || params[POLICY_PARAMS - 1] != v
            {
                return Err(
                    format!("policy actor: torn or short policy {}", header.version).into(),
                );
            }
            writeln!(out, "got version={} at={at}", header.version)?;
            out.flush()?;
            if header.final_flag == 1 {
                break;
            }
        }
    }
    run.release()?;
    Ok(())
}
