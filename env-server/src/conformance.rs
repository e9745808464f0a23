//! The conformance kit: `env-server conformance --run-id ID [--problem P]` checks a running
//! env-server — ours or a lab's — against the protocol and prints a checklist.
//!
//! It talks to the server only through `lcrl-proto`'s client, as an actor would, with actor
//! ids of its own: every check gets a client (and so a machine) of its own, so one check's
//! settings never limit the next one's moves. Run it against an idle server: a few checks
//! compare the server's counters before and after, which other actors' traffic would blur.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use lcrl_proto::iceoryx2::prelude::*;
use lcrl_proto::ramp::{RampPlan, largest_change};
use lcrl_proto::{
    ClientError, EnvClient, EnvRequest, EnvServiceNames, MAX_DIM, PROTOCOL_VERSION, Reply,
    RequestKind, RunId, SpecInfo, Status, StatusInfo,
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

/// Whether the server advertises a limit on moves or an energy interlock.
fn protected(spec: &SpecInfo) -> bool {
    let p = &spec.protection;
    p.max_step_change.is_some()
        || p.max_change_per_s.is_some()
        || p.energy_interlock_margin.is_some()
}

/// Start an episode that the midpoint action may follow. On a protected server a random
/// start is refused (a limit) or may trip (the interlock), and the machine stands wherever
/// it was left, so start from state 0 instead (CEBAF: the midpoint of every gradient range,
/// walked to inside the limits; Pendulum: no setting before its first step).
fn start_episode(client: &mut EnvClient, spec: &SpecInfo, seed: u64) -> Result<Reply, String> {
    let zero = vec![0.0; spec.state_dim];
    if protected(spec) && states_are_settings(spec) {
        walk_to(client, spec, &zero)
    } else if protected(spec) {
        client.reset_to(&zero).map_err(|e| e.to_string())
    } else {
        client.reset(Some(seed)).map_err(|e| e.to_string())
    }
}

/// Start an episode where the machine stands: read its setting, reset_to there. A
/// machine never set has nothing to read: its first start is a reset.
fn start_in_place(client: &mut EnvClient) -> Result<Reply, String> {
    let here = match client.read() {
        Ok(reply) => reply.obs,
        Err(ClientError::Refused {
            status: Status::NotReset,
            ..
        }) => {
            return client
                .reset(Some(5))
                .map_err(|e| format!("the first reset: {e}"));
        }
        Err(e) => return Err(format!("read: {e}")),
    };
    client
        .reset_to(&here)
        .map_err(|e| format!("reset_to where the machine stands: {e}"))
}

/// Walk a protected machine whose state is its setting to `target` in a straight ramp
/// inside the advertised limits, then start an episode there.
fn walk_to(client: &mut EnvClient, spec: &SpecInfo, target: &[f64]) -> Result<Reply, String> {
    let mut at = start_in_place(client)?.obs;
    let plan = RampPlan::of(&spec.protection);
    for point in plan.waypoints(&at, target).map_err(|e| e.to_string())? {
        pace(spec, largest_change(&at, &point));
        client
            .step(&point)
            .map_err(|e| format!("walking to {target:?}: {e}"))?;
        at = point;
    }
    client.reset_to(target).map_err(|e| e.to_string())
}

/// Wait until a move of `change` is allowed by the published rate limit, counted from now.
fn pace(spec: &SpecInfo, change: f64) {
    if let Some(rate) = spec.protection.max_change_per_s {
        let wait = change.abs() / rate * 1.25;
        std::thread::sleep(Duration::from_secs_f64(wait.min(60.0)) + Duration::from_millis(5));
    }
}

/// Whether a reset leaves the machine at a setting the change limit measures, as the
/// kit can tell it: when a state is as long as an action (CEBAF's gradients are both).
fn states_are_settings(spec: &SpecInfo) -> bool {
    spec.state_dim == spec.action_dim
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
    // Every check on a machine of its own (see the module's doc).
    let timeout = options.timeout;
    let own = |kit: &mut Kit, check: &dyn Fn(&mut EnvClient) -> CheckResult| {
        kit.client().and_then(|mut c| check(&mut c))
    };
    record(
        "reset round trip",
        own(&mut kit, &|c| reset_round_trip(c, &spec)),
    );
    record(
        "reset_to round trip",
        own(&mut kit, &|c| reset_to_round_trip(c, &spec)),
    );
    record(
        "read round trip",
        own(&mut kit, &|c| read_round_trip(c, &spec)),
    );
    record(
        "step round trip",
        own(&mut kit, &|c| step_round_trip(c, &spec)),
    );
    record(
        "episode length",
        own(&mut kit, &|c| episode_length(c, &spec)),
    );
    record(
        "version mismatch",
        own(&mut kit, &|c| version_mismatch(c, &spec)),
    );
    record(
        "action dimension mismatch",
        own(&mut kit, &|c| action_dimension_mismatch(c, &spec)),
    );
    record(
        "state dimension mismatch",
        own(&mut kit, &|c| state_dimension_mismatch(c, &spec)),
    );
    record(
        "bad actions refused",
        own(&mut kit, &|c| bad_actions(c, &spec, timeout)),
    );
    record(
        "step before reset",
        own(&mut kit, &|c| step_before_reset(c, &spec)),
    );
    record("wrong episode", own(&mut kit, &|c| wrong_episode(c, &spec)));
    record(
        "out-of-order sequence",
        own(&mut kit, &|c| out_of_order(c, &spec)),
    );
    record("unknown request kind", own(&mut kit, &|c| unknown_kind(c)));
    record("change limit", own(&mut kit, &|c| change_limit(c, &spec)));
    record(
        "reset change limit",
        own(&mut kit, &|c| reset_change_limit(c, &spec)),
    );
    record("rate limit", own(&mut kit, &|c| rate_limit(c, &spec)));
    record("energy interlock", energy_interlock(&mut kit, &spec));
    record("watchdog", own(&mut kit, &|c| watchdog(c, &spec, timeout)));
    record("actor id in use", actor_in_use(&mut kit, &spec));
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
    // A protected machine is not jumped to a random start: the episode starts in place.
    let reply = if protected(spec) && states_are_settings(spec) {
        start_in_place(client)?
    } else {
        client.reset(Some(7)).map_err(|e| e.to_string())?
    };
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
    let reply = start_episode(client, spec, 8)?;
    finite_of_len("obs", &reply.obs, spec.obs_dim)?;
    pass(format!("reset_to(0^{}) accepted", spec.state_dim))
}

/// A read answers where the machine is and moves nothing: twice the same, and the episode
/// it found goes on.
fn read_round_trip(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let started = start_episode(client, spec, 9)?;
    let first = client.read().map_err(|e| format!("read: {e}"))?;
    finite_of_len("obs", &first.obs, spec.obs_dim)?;
    if first.obs != started.obs {
        return Err(format!(
            "read {:?} right after a reset to {:?}",
            first.obs, started.obs
        ));
    }
    let second = client.read().map_err(|e| format!("read again: {e}"))?;
    if second.obs != first.obs || second.observables != first.observables {
        return Err("two reads in a row differ: the read moved the machine".into());
    }
    if !second.observables.is_empty() {
        finite_of_len(
            "observables",
            &second.observables,
            spec.observable_names.len(),
        )?;
    }
    client
        .step(&midpoint(spec))
        .map_err(|e| format!("a step after the reads: {e}"))?;
    pass(format!(
        "obs of {} values and {} observables, unchanged by reading; the episode goes on",
        first.obs.len(),
        first.observables.len()
    ))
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
    start_episode(client, spec, 20)?;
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
    start_episode(client, spec, 21)?;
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
    // Counted after the start: on a protected machine it may walk there in steps.
    start_episode(client, spec, 10)?;
    let before = status_until(client, timeout, |s| {
        s.steps_served > 0 || s.resets_served > 0
    })?
    .ok_or("the status does not count the episode's start")?;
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
    start_episode(client, spec, 22)?;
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
    // State 0 puts a CEBAF machine at the midpoint of its range; a machine with no setting
    // after a reset (Pendulum) accepts any first move. Either way the midpoint step below
    // is allowed and becomes the reference.
    start_episode(client, spec, 23)?;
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
    pace(spec, 0.5 * limit);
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

fn reset_change_limit(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let Some(limit) = spec.protection.max_step_change else {
        return Ok(Outcome::Skip(
            "the server runs without a change limit".into(),
        ));
    };
    if !states_are_settings(spec) {
        return Ok(Outcome::Skip(format!(
            "a state ({} values) is not a setting ({} values): resets leave no setting to limit",
            spec.state_dim, spec.action_dim
        )));
    }
    let high = spec.action_high[0];
    if 1.5 * limit > high {
        return Ok(Outcome::Skip(format!(
            "limit {limit} too wide for state[0] to move 1.5 times it from 0"
        )));
    }
    // Every reset is a move from where the machine stands: walk it to 0 first.
    start_episode(client, spec, 24).map_err(|e| format!("the first reset_to(0): {e}"))?;
    let episode = client.episode_id();
    let mut far = vec![0.0; spec.state_dim];
    far[0] = 1.5 * limit;
    let reply = send(client, RequestKind::ResetTo, episode + 1, &far, |_| {})?;
    expect_status(
        &reply,
        Status::ChangeLimited,
        &format!("reset_to a state 1.5×{limit} from the setting"),
    )?;
    let reply = send(client, RequestKind::Reset, episode + 1, &[], |_| {})?;
    expect_status(
        &reply,
        Status::ChangeLimited,
        "a reset to a random start once the machine has a setting",
    )?;
    let mut near = vec![0.0; spec.state_dim];
    near[0] = 0.5 * limit;
    pace(spec, 0.5 * limit);
    client
        .reset_to(&near)
        .map_err(|e| format!("reset_to a state 0.5×{limit} from the setting: {e}"))?;
    pass(format!(
        "reset_to 1.5×{limit} away and a random reset refused, reset_to 0.5×{limit} accepted"
    ))
}

fn rate_limit(client: &mut EnvClient, spec: &SpecInfo) -> CheckResult {
    let Some(rate) = spec.protection.max_change_per_s else {
        return Ok(Outcome::Skip("the server runs without a rate limit".into()));
    };
    let (low, high) = (spec.action_low[0], spec.action_high[0]);
    // A move that needs a visible time (about 0.3 s) at the rate, within the change limit.
    let mut change = (0.3 * rate).min(0.25 * (high - low));
    if let Some(limit) = spec.protection.max_step_change {
        change = change.min(0.5 * limit);
    }
    let needs = Duration::from_secs_f64(change / rate);
    if needs < Duration::from_millis(20) {
        return Ok(Outcome::Skip(format!(
            "at {rate} per second every allowed move takes under 20 ms: too fast to tell a round trip from it"
        )));
    }
    if let Some(silence) = spec.protection.watchdog
        && needs.mul_f64(1.25) + Duration::from_millis(20) >= silence
    {
        return Ok(Outcome::Skip(format!(
            "the watchdog ({silence:?}) would restore the machine before the rate allows a move of {change}"
        )));
    }
    let mid = midpoint(spec);
    start_episode(client, spec, 14)?;
    let first = send(client, RequestKind::Step, client.episode_id(), &mid, |_| {})?;
    expect_status(&first, Status::Ok, "the midpoint step")?;
    let started = Instant::now();
    let mut moved = mid;
    moved[0] += change;
    let reply = send(
        client,
        RequestKind::Step,
        client.episode_id(),
        &moved,
        |_| {},
    )?;
    let elapsed = started.elapsed();
    if elapsed < needs {
        expect_status(
            &reply,
            Status::ChangeLimited,
            &format!("a move of {change} {elapsed:?} after the last (rate {rate} per second)"),
        )?;
    }
    if reply.done() || first.done() {
        // One-step episodes (CEBAF): the next step needs a new episode at the same setting.
        client
            .reset_to(&midpoint_state(spec))
            .map_err(|e| format!("reset_to the midpoint again: {e}"))?;
    }
    pace(spec, change);
    let ok = send(
        client,
        RequestKind::Step,
        client.episode_id(),
        &moved,
        |_| {},
    )?;
    expect_status(
        &ok,
        Status::Ok,
        &format!("the same move of {change} after waiting for the rate"),
    )?;
    pass(format!(
        "a move of {change} refused at once, accepted after {:.0?}",
        needs.mul_f64(1.25)
    ))
}

/// The `reset_to` state of the midpoint setting, where states are settings (else 0).
fn midpoint_state(spec: &SpecInfo) -> Vec<f64> {
    if states_are_settings(spec) {
        midpoint(spec)
    } else {
        vec![0.0; spec.state_dim]
    }
}

fn energy_interlock(kit: &mut Kit, spec: &SpecInfo) -> CheckResult {
    let Some(margin) = spec.protection.energy_interlock_margin else {
        return Ok(Outcome::Skip(
            "the server runs without an energy interlock".into(),
        ));
    };
    let band = spec.constraint;
    let (lower, upper) = (band.lower - margin, band.upper + margin);
    let name = spec
        .observable_names
        .get(band.observable)
        .cloned()
        .unwrap_or_default();
    // Move every component toward one bound, then the other, in steps the limits allow;
    // an accepted step must measure inside the band and margin, and the first outside
    // must trip the interlock.
    let step_size = spec
        .protection
        .max_step_change
        .map_or(f64::INFINITY, |l| 0.9 * l);
    for toward_high in [true, false] {
        // A machine of its own for each direction: the first ends at a bound.
        let mut own = kit.client()?;
        let client = &mut own;
        start_episode(client, spec, 15)?;
        let mut setting = midpoint(spec);
        let first = send(
            client,
            RequestKind::Step,
            client.episode_id(),
            &setting,
            |_| {},
        )?;
        expect_status(&first, Status::Ok, "the midpoint step")?;
        let mut done = first.done();
        for n in 0..10_000 {
            let target: Vec<f64> = if toward_high {
                spec.action_high.clone()
            } else {
                spec.action_low.clone()
            };
            // At the bounds, hold them to the episode's end: a pendulum's energy grows
            // under a constant torque.
            if setting == target && done {
                break;
            }
            let next: Vec<f64> = setting
                .iter()
                .zip(&target)
                .map(|(&s, &t)| s + (t - s).clamp(-step_size, step_size))
                .collect();
            let change = next
                .iter()
                .zip(&setting)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if done {
                if !states_are_settings(spec) {
                    break;
                }
                client
                    .reset_to(&setting)
                    .map_err(|e| format!("reset_to the setting reached: {e}"))?;
            }
            pace(spec, change);
            let reply = send(
                client,
                RequestKind::Step,
                client.episode_id(),
                &next,
                |_| {},
            )?;
            match reply.status {
                Status::Ok => {
                    let value = reply.observables.get(band.observable).copied();
                    if !value.is_some_and(|v| v >= lower && v <= upper) {
                        return Err(format!(
                            "step {n}: {name} = {value:?} accepted, outside [{lower}, {upper}] \
                             (the band and the margin {margin})"
                        ));
                    }
                    done = reply.done();
                    setting = next;
                }
                Status::InterlockTripped => {
                    let after = send(
                        client,
                        RequestKind::Step,
                        client.episode_id(),
                        &next,
                        |_| {},
                    )?;
                    expect_status(
                        &after,
                        Status::NotReset,
                        "a step after the interlock tripped",
                    )?;
                    return pass(format!(
                        "tripped moving toward the {} bounds: {}",
                        if toward_high { "upper" } else { "lower" },
                        reply.message
                    ));
                }
                other => {
                    return Err(format!(
                        "step {n} toward the bounds: expected ok or interlock_tripped, got {other} ({})",
                        reply.message
                    ));
                }
            }
        }
    }
    Ok(Outcome::Skip(format!(
        "{name} stayed inside [{lower}, {upper}] at both bounds: nothing to trip"
    )))
}

/// Two clients with one actor id: the second is refused while the first is connected, and
/// takes the id over once the first is gone.
fn actor_in_use(kit: &mut Kit, spec: &SpecInfo) -> CheckResult {
    kit.next_actor += 1;
    let actor = kit.actor_base + kit.next_actor;
    let connect = || {
        EnvClient::connect(&kit.run, &kit.problem, actor, kit.options.timeout)
            .map_err(|e| e.to_string())
    };
    // Both connected first: a connection may take longer than a watchdog's silence.
    let mut first = connect()?;
    let mut second = connect()?;
    start_episode(&mut first, spec, 16)?;
    let reply = send(&mut second, RequestKind::Reset, 1, &[], |_| {})?;
    expect_status(
        &reply,
        Status::ActorInUse,
        "a reset by a second client with a live client's actor id",
    )?;
    let reply = send(&mut second, RequestKind::Step, 1, &midpoint(spec), |_| {})?;
    expect_status(&reply, Status::ActorInUse, "its step")?;
    let refused = reply.message;
    first
        .step(&midpoint(spec))
        .map_err(|e| format!("the first client's step after the second was refused: {e}"))?;
    drop(first);
    start_episode(&mut second, spec, 17)
        .map_err(|e| format!("the second client once the first is gone: {e}"))?;
    pass(format!(
        "refused while the first client lived ({refused}); taken over once it was gone"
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
    start_episode(client, spec, 11)?;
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
