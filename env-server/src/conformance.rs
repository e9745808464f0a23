//! The conformance kit: `env-server conformance --run-id ID [--problem P]` checks a running
//! env-server — ours or a lab's — against the protocol and prints a checklist.
//!
//! It talks to the server only through `lcrl-proto`'s client, as an actor would, with actor
//! ids of its own. Run it against an idle server: a few checks compare the server's counters
//! before and after, which other actors' traffic would blur.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use lcrl_proto::iceoryx2::prelude::*;
use lcrl_proto::{
    EnvClient, EnvRequest, EnvServiceNames, MAX_DIM, PROTOCOL_VERSION, Reply, RequestKind, RunId,
    SpecInfo, Status, StatusInfo,
};

/// Options of `env-server conformance`.
#[derive(Debug, Clone, clap::Args)]
pub struct ConformanceArgs {
    /// Run id of the env-server(s) to check.
    #[arg(long)]
    pub run_id: String,
    /// Problem to check; default: every env-server found in the run.
    #[arg(long)]
    pub problem: Option<String>,
    /// How long to wait for the server to appear and for each answer, milliseconds.
    #[arg(long, default_value_t = 5000)]
    pub timeout_ms: u64,
    /// Concurrent actors in the concurrency check.
    #[arg(long, default_value_t = 4)]
    pub clients: usize,
    /// Episodes each concurrent actor runs.
    #[arg(long, default_value_t = 25)]
    pub episodes: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Pass(String),
    Fail(String),
    Skip(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub name: &'static str,
    pub outcome: Outcome,
}

/// The checklist of one env-server.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub run: String,
    pub problem: String,
    pub checks: Vec<Check>,
}

impl Report {
    pub fn passed(&self) -> bool {
        !self
            .checks
            .iter()
            .any(|c| matches!(c.outcome, Outcome::Fail(_)))
    }

    pub fn render(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "lcrl env-server conformance: run {}, problem {}, client protocol v{PROTOCOL_VERSION}",
            self.run, self.problem
        );
        let (mut pass, mut fail, mut skip) = (0, 0, 0);
        for c in &self.checks {
            let (tag, text) = match &c.outcome {
                Outcome::Pass(t) => {
                    pass += 1;
                    ("PASS", t)
                }
                Outcome::Fail(t) => {
                    fail += 1;
                    ("FAIL", t)
                }
                Outcome::Skip(t) => {
                    skip += 1;
                    ("SKIP", t)
                }
            };
            let _ = writeln!(out, "  [{tag}] {:<28} {text}", c.name);
        }
        let _ = writeln!(out, "{pass} passed, {fail} failed, {skip} skipped");
        out
    }
}

/// Settings of one conformance pass.
#[derive(Debug, Clone)]
pub struct Options {
    pub timeout: Duration,
    pub clients: usize,
    pub episodes: usize,
}

/// Problems served in `run`: every `lcrl/<run>/env/<problem>/spec` service.
pub fn discover_problems(run: &RunId) -> Result<Vec<String>, String> {
    let config = run.iceoryx_config().map_err(|e| e.to_string())?;
    let prefix = EnvServiceNames::run_prefix(run);
    let mut found = Vec::new();
    ipc::Service::list(&config, |details| {
        let name = details.static_details.name().as_str();
        if let Some(problem) = name
            .strip_prefix(&prefix)
            .and_then(|rest| rest.strip_suffix("/spec"))
        {
            found.push(problem.to_string());
        }
        CallbackProgression::Continue
    })
    .map_err(|e| format!("listing services: {e:?}"))?;
    found.sort();
    found.dedup();
    Ok(found)
}

/// Actor ids of the kit: high bits set and varied per run of the kit, so they do not meet
/// a real actor's small ids or a previous pass's machines.
fn kit_actor_base() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos() as u64);
    0xC0DE_0000_0000_0000 | (u64::from(std::process::id()) << 24) | (nanos & 0xff_ffff) << 4
}

type CheckResult = Result<Outcome, String>;

fn pass(text: impl Into<String>) -> CheckResult {
    Ok(Outcome::Pass(text.into()))
}

struct Kit {
    run: RunId,
    problem: String,
    options: Options,
    actor_base: u64,
    next_actor: u64,
}

impl Kit {
    fn client(&mut self) -> Result<EnvClient, String> {
        self.next_actor += 1;
        EnvClient::connect(
            &self.run,
            &self.problem,
            self.actor_base + self.next_actor,
            self.options.timeout,
        )
        .map_err(|e| e.to_string())
    }
}

fn midpoint(spec: &SpecInfo) -> Vec<f64> {
    spec.action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(l, h)| 0.5 * (l + h))
        .collect()
}

/// Start an episode that the midpoint action may follow. With a change limit, a random
/// start may lie too far from the midpoint for one step, so start from state 0 instead
/// (CEBAF: the midpoint of every gradient range; Pendulum: no setting before its first step).
fn start_episode(client: &mut EnvClient, spec: &SpecInfo, seed: u64) -> Result<Reply, String> {
    if spec.protection.max_step_change.is_some() {
        client.reset_to(&vec![0.0; spec.state_dim])
    } else {
        client.reset(Some(seed))
    }
    .map_err(|e| e.to_string())
}

fn expect_status(reply: &Reply, expected: Status, what: &str) -> Result<(), String> {
    if reply.status == expected {
        Ok(())
    } else {
        Err(format!(
            "{what}: expected {expected}, got {} ({})",
            reply.status, reply.message
        ))
    }
}

/// Send `request` edited by `edit` after a fresh envelope of `kind`.
fn send(
    client: &mut EnvClient,
    kind: RequestKind,
    episode: u64,
    values: &[f64],
    edit: impl FnOnce(&mut EnvRequest),
) -> Result<Reply, String> {
    let envelope = client.next_envelope(kind, episode);
    let mut request = EnvRequest::with_values(envelope, values).map_err(|e| e.to_string())?;
    edit(&mut request);
    client.request(&request).map_err(|e| e.to_string())
}

fn status_now(client: &mut EnvClient, timeout: Duration) -> Result<StatusInfo, String> {
    client
        .wait_for_status(timeout, |_| true)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("no status published within {timeout:?}"))
}

/// Wait until the published counters satisfy `accept` (they lag a server tick).
fn status_until(
    client: &mut EnvClient,
    timeout: Duration,
    accept: impl FnMut(&StatusInfo) -> bool,
) -> Result<Option<StatusInfo>, String> {
    client
        .wait_for_status(timeout, accept)
        .map_err(|e| e.to_string())
}

/// Check the env-server of `problem` in `run`.
pub fn check_server(run: &RunId, problem: &str, options: &Options) -> Report {
    let mut kit = Kit {
        run: run.clone(),
        problem: problem.to_string(),
        options: options.clone(),
        actor_base: kit_actor_base(),
        next_actor: 0,
    };
    let mut checks = Vec::new();
    let mut record = |name: &'static str, result: CheckResult| {
        let outcome = result.unwrap_or_else(Outcome::Fail);
        checks.push(Check { name, outcome });
    };

    let mut client = match kit.client() {
        Ok(c) => c,
        Err(e) => {
            record("handshake", Err(e));
            return Report {
                run: run.to_string(),
                problem: problem.to_string(),
                checks,
            };
        }
    };
    let spec = client.spec().clone();
    record("handshake", handshake(&spec, problem));
    record(
        "status published",
        status_now(&mut client, options.timeout).map(|s| {
            Outcome::Pass(format!(
                "{} actors, {} steps served so far",
                s.actors, s.steps_served
            ))
        }),
    );
    record("reset round trip", reset_round_trip(&mut client, &spec));
    record(
        "reset_to round trip",
        reset_to_round_trip(&mut client, &spec),
    );
    record("step round trip", step_round_trip(&mut client, &spec));
    record("episode length", episode_length(&mut client, &spec));
    record("version mismatch", version_mismatch(&mut client, &spec));
    record(
        "action dimension mismatch",
        action_dimension_mismatch(&mut client, &spec),
    );
    record(
        "state dimension mismatch",
        state_dimension_mismatch(&mut client, &spec),
    );
    record(
        "bad actions refused",
        bad_actions(&mut client, &spec, options.timeout),
    );
    record(
        "step before reset",
        kit.client()
            .and_then(|mut fresh| step_before_reset(&mut fresh, &spec)),
    );
    record("wrong episode", wrong_episode(&mut client, &spec));
    record("out-of-order sequence", out_of_order(&mut client, &spec));
    record("unknown request kind", unknown_kind(&mut client));
    record("change limit", change_limit(&mut client, &spec));
    record("watchdog", watchdog(&mut client, &spec, options.timeout));
    record(
        "concurrent actors",
        concurrent(&mut kit, &mut client, &spec),
    );
    Report {
        run: run.to_string(),
        problem: problem.to_string(),
        checks,
    }
}

fn handshake(spec: &SpecInfo, problem: &str) -> CheckResult {
    let mut problems = Vec::new();
    if spec.protocol_version != PROTOCOL_VERSION {
        problems.push(format!(
            "protocol v{} (client v{PROTOCOL_VERSION})",
            spec.protocol_version
        ));
    }
    if spec.problem != problem {
        problems.push(format!("spec names problem {:?}", spec.problem));
    }
    for (what, n) in [
        ("obs_dim", spec.obs_dim),
        ("action_dim", spec.action_dim),
        ("state_dim", spec.state_dim),
    ] {
        if n == 0 || n > MAX_DIM {
            problems.push(format!("{what} = {n} outside 1..={MAX_DIM}"));
        }
    }
    if let Some(i) = (0..spec.action_dim).find(|&i| {
        let (l, h) = (spec.action_low[i], spec.action_high[i]);
        !(l.is_finite() && h.is_finite() && l < h)
    }) {
        problems.push(format!("action bound {i} is not a finite interval"));
    }
    if spec.objective_names.is_empty() {
        problems.push("no objective names".into());
    }
    if spec.constraint.observable >= spec.observable_names.len() {
        problems.push("constraint on a missing observable".into());
    }
    if spec.episode_len == 0 {
        problems.push("episode_len 0".into());
    }
    if spec
        .constraint
        .lower
        .partial_cmp(&spec.constraint.upper)
        .is_none_or(|o| o.is_gt())
        || spec.constraint.weight.is_nan()
    {
        problems.push("constraint band is empty".into());
    }
    if !problems.is_empty() {
        return Err(problems.join("; "));
    }
    pass(format!(
        "protocol v{}, obs {}, action {}, state {}, observables {:?}, objectives {:?}, table {:016x}",
        spec.protocol_version,
        spec.obs_dim,
        spec.action_dim,
        spec.state_dim,
        spec.observable_names,
        spec.objective_names,
        spec.table_hash
    ))
}

fn finite_of_len(what: &str, v: &[f64], n: usize) -> Result<(), String> {
    if v.len() != n {
        return Err(format!("{what} has {} values, the spec says {n}", v.len()));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(format!("{what}[{i}] = {} is not finite", v[i]));
    }
    Ok(())
}

fn reset_round_trip(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let reply = client.reset(Some(7)).map_err(|e| e.to_string())?;
    finite_of_len("obs", &reply.obs, spec.obs_dim)?;
    if reply.envelope.episode_id != client.episode_id() {
        return Err("the reply does not echo the episode id".into());
    }
    if reply.envelope.protocol_version != PROTOCOL_VERSION {
        return Err(format!(
            "the reply carries protocol v{}",
            reply.envelope.protocol_version
        ));
    }
    pass(format!(
        "obs of {} finite values, envelope echoed",
        reply.obs.len()
    ))
}

fn reset_to_round_trip(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let reply = client
        .reset_to(&vec![0.0; spec.state_dim])
        .map_err(|e| e.to_string())?;
    finite_of_len("obs", &reply.obs, spec.obs_dim)?;
    pass(format!("reset_to(0^{}) accepted", spec.state_dim))
}

/// `C(o)` recomputed from the published band, to check the server's.
fn band_penalty(spec: &SpecInfo, observables: &[f64]) -> f64 {
    let b = spec.constraint;
    let o = observables[b.observable];
    if o > b.upper {
        -b.weight * (o - b.upper)
    } else if o < b.lower {
        -b.weight * (b.lower - o)
    } else {
        0.0
    }
}

fn step_round_trip(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    start_episode(client, spec, 8)?;
    let reply = client.step(&midpoint(spec)).map_err(|e| e.to_string())?;
    finite_of_len("next obs", &reply.obs, spec.obs_dim)?;
    finite_of_len("reward", &reply.reward, spec.objective_names.len())?;
    finite_of_len(
        "observables",
        &reply.observables,
        spec.observable_names.len(),
    )?;
    let expected = band_penalty(spec, &reply.observables);
    if reply.constraint.is_nan()
        || reply.constraint > 0.0
        || (reply.constraint - expected).abs() > 1e-9 * (1.0 + expected.abs())
    {
        return Err(format!(
            "constraint {} but the published band gives {expected}",
            reply.constraint
        ));
    }
    pass(format!(
        "midpoint action: reward {:?}, constraint {} matches the band",
        reply.reward, reply.constraint
    ))
}

fn episode_length(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    if spec.episode_len > 10_000 {
        return Ok(Outcome::Skip(format!(
            "episode_len {} too long to walk",
            spec.episode_len
        )));
    }
    start_episode(client, spec, 9)?;
    let action = midpoint(spec);
    for n in 1..=spec.episode_len {
        let reply = client.step(&action).map_err(|e| format!("step {n}: {e}"))?;
        if reply.truncated && n != spec.episode_len {
            return Err(format!(
                "truncated after {n} steps, episode_len is {}",
                spec.episode_len
            ));
        }
        if reply.done() {
            return pass(format!(
                "episode ended after {n} of {} steps",
                spec.episode_len
            ));
        }
    }
    Err(format!(
        "no end of episode after episode_len = {} steps",
        spec.episode_len
    ))
}

fn version_mismatch(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    client.reset(None).map_err(|e| e.to_string())?;
    let theirs = PROTOCOL_VERSION + 1;
    let episode = client.episode_id();
    let reply = send(client, RequestKind::Step, episode, &midpoint(spec), |r| {
        r.envelope.protocol_version = theirs
    })?;
    expect_status(
        &reply,
        Status::VersionMismatch,
        "a request of protocol v{theirs}",
    )?;
    let server = reply.envelope.protocol_version;
    for side in [format!("v{theirs}"), format!("v{server}")] {
        if !reply.message.contains(&side) {
            return Err(format!(
                "the message does not name {side}: {:?}",
                reply.message
            ));
        }
    }
    pass(format!("refused: {}", reply.message))
}

fn dimension_message(reply: &Reply, expected: usize, got: usize) -> Result<(), String> {
    for n in [expected, got] {
        if !reply.message.contains(&n.to_string()) {
            return Err(format!(
                "the message does not name {n}: {:?}",
                reply.message
            ));
        }
    }
    Ok(())
}

fn action_dimension_mismatch(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    client.reset(None).map_err(|e| e.to_string())?;
    let episode = client.episode_id();
    let n = spec.action_dim;
    let mut lengths = vec![n + 1];
    if n > 1 {
        lengths.push(n - 1);
    }
    let mut last = String::new();
    for len in lengths.into_iter().filter(|&l| l <= MAX_DIM) {
        let values: Vec<f64> = midpoint(spec).into_iter().cycle().take(len).collect();
        let reply = send(client, RequestKind::Step, episode, &values, |_| {})?;
        expect_status(
            &reply,
            Status::WrongDimension,
            &format!("an action of {len} values"),
        )?;
        dimension_message(&reply, n, len)?;
        last = reply.message;
    }
    pass(format!("refused: {last}"))
}

fn state_dimension_mismatch(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let len = spec.state_dim + 1;
    if len > MAX_DIM {
        return Ok(Outcome::Skip("state_dim is already MAX_DIM".into()));
    }
    let episode = client.episode_id() + 1;
    let reply = send(
        client,
        RequestKind::ResetTo,
        episode,
        &vec![0.0; len],
        |_| {},
    )?;
    expect_status(
        &reply,
        Status::WrongDimension,
        &format!("a state of {len} values"),
    )?;
    dimension_message(&reply, spec.state_dim, len)?;
    pass(format!("refused: {}", reply.message))
}

fn bad_actions(client: &mut EnvClient, spec: &SpecInfo, timeout: Duration) -> CheckResult {
    let before = status_now(client, timeout)?;
    start_episode(client, spec, 10)?;
    let episode = client.episode_id();
    let n = spec.action_dim;
    let (low, high) = (spec.action_low[n - 1], spec.action_high[n - 1]);
    let span = high - low;
    let non_finite = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
    let out_of_range = [1e300, -1e300, f64::MAX, high + span, low - span];
    let mut sent = (0u64, 0u64);
    for index in [0, n - 1] {
        for (bad, expected) in non_finite
            .iter()
            .map(|&v| (v, Status::NonFiniteAction))
            .chain(out_of_range.iter().map(|&v| (v, Status::OutOfRangeAction)))
        {
            let mut action = midpoint(spec);
            action[index] = bad;
            let reply = send(client, RequestKind::Step, episode, &action, |_| {})?;
            expect_status(&reply, expected, &format!("action[{index}] = {bad}"))?;
            if expected == Status::NonFiniteAction {
                sent.0 += 1;
            } else {
                sent.1 += 1;
            }
        }
    }
    let after = status_until(client, timeout, |s| {
        s.count(Status::NonFiniteAction) >= before.count(Status::NonFiniteAction) + sent.0
            && s.count(Status::OutOfRangeAction) >= before.count(Status::OutOfRangeAction) + sent.1
    })?
    .ok_or_else(|| {
        format!(
            "the status counters did not count {} non-finite and {} out-of-range refusals",
            sent.0, sent.1
        )
    })?;
    if after.steps_served != before.steps_served {
        return Err(format!(
            "steps served went from {} to {} during refusals only (is another actor running?)",
            before.steps_served, after.steps_served
        ));
    }
    // The episode is intact: a good action is still accepted.
    client
        .step(&midpoint(spec))
        .map_err(|e| format!("a good step after the refusals: {e}"))?;
    pass(format!(
        "{} non-finite and {} out-of-range actions refused, counted, none applied",
        sent.0, sent.1
    ))
}

fn step_before_reset(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let reply = send(client, RequestKind::Step, 0, &midpoint(spec), |_| {})?;
    expect_status(&reply, Status::NotReset, "a new actor's first step")?;
    pass(format!("refused: {}", reply.message))
}

fn wrong_episode(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    client.reset(None).map_err(|e| e.to_string())?;
    let stale = client.episode_id() + 100;
    let reply = send(client, RequestKind::Step, stale, &midpoint(spec), |_| {})?;
    expect_status(&reply, Status::WrongEpisode, "a step for another episode")?;
    pass(format!("refused: {}", reply.message))
}

fn out_of_order(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    start_episode(client, spec, 12)?;
    let ok = client.step(&midpoint(spec)).map_err(|e| e.to_string())?;
    let episode = client.episode_id();
    let replay = ok.envelope.sequence;
    let reply = send(client, RequestKind::Step, episode, &midpoint(spec), |r| {
        r.envelope.sequence = replay
    })?;
    expect_status(
        &reply,
        Status::OutOfOrder,
        "a step repeating a sequence number",
    )?;
    pass(format!("refused: {}", reply.message))
}

fn unknown_kind(client: &mut EnvClient) -> CheckResult {
    let episode = client.episode_id();
    let reply = send(client, RequestKind::Step, episode, &[], |r| {
        r.envelope.kind = 99
    })?;
    expect_status(&reply, Status::UnknownRequest, "request kind 99")?;
    pass(format!("refused: {}", reply.message))
}

fn change_limit(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let Some(limit) = spec.protection.max_step_change else {
        return Ok(Outcome::Skip(
            "the server runs without a change limit".into(),
        ));
    };
    let (low, high) = (spec.action_low[0], spec.action_high[0]);
    let mid = midpoint(spec);
    if 1.5 * limit > 0.5 * (high - low) {
        return Ok(Outcome::Skip(format!(
            "limit {limit} too wide for action[0]'s range to exceed it"
        )));
    }
    // reset_to(0) puts a CEBAF machine at the midpoint of its range; a machine with no
    // setting after a reset (Pendulum) accepts any first move. Either way the midpoint step
    // below is allowed and becomes the reference.
    client
        .reset_to(&vec![0.0; spec.state_dim])
        .map_err(|e| e.to_string())?;
    let first = send(client, RequestKind::Step, client.episode_id(), &mid, |_| {})?;
    expect_status(&first, Status::Ok, "the midpoint step after reset_to(0)")?;
    let mut far = mid.clone();
    far[0] = mid[0] + 1.5 * limit;
    let reply = send(client, RequestKind::Step, client.episode_id(), &far, |_| {})?;
    expect_status(
        &reply,
        Status::ChangeLimited,
        &format!("a move of {} (limit {limit})", 1.5 * limit),
    )?;
    let mut near = mid;
    near[0] += 0.5 * limit;
    let ok = send(
        client,
        RequestKind::Step,
        client.episode_id(),
        &near,
        |_| {},
    )?;
    expect_status(
        &ok,
        Status::Ok,
        &format!("a move of {} (limit {limit})", 0.5 * limit),
    )?;
    pass(format!(
        "a move of 1.5×{limit} refused, 0.5×{limit} accepted"
    ))
}

fn watchdog(client: &mut EnvClient, spec: &SpecInfo, timeout: Duration) -> CheckResult {
    let Some(silence) = spec.protection.watchdog else {
        return Ok(Outcome::Skip("the server runs without a watchdog".into()));
    };
    if silence > Duration::from_secs(30) {
        return Ok(Outcome::Skip(format!(
            "watchdog silence {silence:?} too long to wait for"
        )));
    }
    let before = status_now(client, timeout)?;
    client.reset(Some(11)).map_err(|e| e.to_string())?;
    std::thread::sleep(silence + (silence / 2).max(Duration::from_millis(100)));
    let reply = send(
        client,
        RequestKind::Step,
        client.episode_id(),
        &midpoint(spec),
        |_| {},
    )?;
    expect_status(
        &reply,
        Status::WatchdogRestored,
        &format!("a step after {silence:?} of silence"),
    )?;
    status_until(client, timeout, |s| {
        s.watchdog_restores > before.watchdog_restores
    })?
    .ok_or("the status does not count the watchdog restore")?;
    start_episode(client, spec, 13).map_err(|e| format!("reset after the watchdog: {e}"))?;
    client
        .step(&midpoint(spec))
        .map_err(|e| format!("step after the watchdog: {e}"))?;
    pass(format!(
        "restored after {silence:?} of silence, reported, counted; serves again after a reset"
    ))
}

fn concurrent(kit: &mut Kit, client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let n = kit.options.clients.max(2);
    let episodes = kit.options.episodes.max(1);
    let before = status_now(client, kit.options.timeout)?;
    let start = Instant::now();
    let outcomes: Vec<Result<(), String>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..n)
            .map(|i| {
                kit.next_actor += 1;
                let (run, problem, timeout) =
                    (kit.run.clone(), kit.problem.clone(), kit.options.timeout);
                let actor = kit.actor_base + kit.next_actor;
                let action = midpoint(spec);
                scope.spawn(move || -> Result<(), String> {
                    let mut c = EnvClient::connect(&run, &problem, actor, timeout)
                        .map_err(|e| e.to_string())?;
                    for e in 0..episodes {
                        start_episode(&mut c, spec, (i * episodes + e) as u64)
                            .map_err(|e| format!("actor {i}: {e}"))?;
                        let reply = c.step(&action).map_err(|e| format!("actor {i}: {e}"))?;
                        if reply.envelope.actor_id != actor {
                            return Err(format!(
                                "actor {i} got a reply for actor {}",
                                reply.envelope.actor_id
                            ));
                        }
                    }
                    Ok(())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("a client thread panicked".into()))
            })
            .collect()
    });
    let elapsed = start.elapsed();
    if let Some(e) = outcomes.into_iter().find_map(Result::err) {
        return Err(e);
    }
    let want = before.steps_served + (n * episodes) as u64;
    status_until(client, kit.options.timeout, |s| s.steps_served >= want)?
        .ok_or_else(|| format!("the status does not count the {} steps", n * episodes))?;
    pass(format!(
        "{n} actors × {episodes} episodes in {elapsed:.2?}, every reply to its own actor"
    ))
}

/// `env-server conformance`: check every requested server, print the checklists; returns
/// whether all passed.
pub fn run(args: &ConformanceArgs) -> Result<bool, String> {
    let run = RunId::new(&args.run_id).map_err(|e| e.to_string())?;
    let options = Options {
        timeout: Duration::from_millis(args.timeout_ms),
        clients: args.clients,
        episodes: args.episodes,
    };
    let problems = match &args.problem {
        Some(p) => vec![p.clone()],
        None => {
            let deadline = Instant::now() + options.timeout;
            loop {
                let found = discover_problems(&run)?;
                if !found.is_empty() {
                    break found;
                }
                if Instant::now() >= deadline {
                    return Err(format!(
                        "no env-server found in run {run} within {:?}",
                        options.timeout
                    ));
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    };
    let mut all = true;
    for problem in problems {
        let report = check_server(&run, &problem, &options);
        print!("{}", report.render());
        all &= report.passed();
    }
    // The kit's clients are gone; tidy up if the server went away meanwhile.
    let _ = run.release();
    Ok(all)
}
