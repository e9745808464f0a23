//! The frozen-policy actor (`actor --policy RUN_DIR`): runs a trained policy, deterministic
//! (no exploration noise), against an env-server — the simulator's or a machine's — with no
//! learner. It publishes no transitions and registers with no one.
//!
//! The checkpoint must be self-describing ([`lcrl_nn::policy_file`]): its problem and table
//! hash must be the env-server's, its input and output sizes the server's observation and
//! action sizes (plus two preference weights for a Pareto policy, given by `--preference`).
//! Anything else is refused before the first request.
//!
//! Every request is logged to a CSV file, one row per step: the episode, the step, whether
//! the server applied it, the setting of each output in the card's units, what the server
//! measured and the reward; a refused request's row carries the server's reason. A refusal
//! ends its episode and is never sent again: the next episode starts from a reset.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use lcrl_nn::{Layout, PolicyFile, PolicyFileError};
use lcrl_physics::{Env, EnvError, Step};
use lcrl_proto::{ClientError, RunId, SpecInfo, Status, Termination};
use tracing::{info, warn};

use crate::remote::{Rejoin, RemoteEnv, RemoteError, into_client_error, server_lost};
use lcrl_physics::{from_env_units, to_env_units};

/// One attempt to find a restarted env-server's spec.
const RECONNECT_SLICE: Duration = Duration::from_millis(500);

/// What a frozen-policy run is asked to do.
#[derive(Debug, Clone)]
pub struct FrozenOptions {
    pub run: RunId,
    pub problem: String,
    /// The run directory holding `checkpoint.safetensors` (or the file itself).
    pub policy: PathBuf,
    /// The client id this process uses with the env-server.
    pub actor_id: u64,
    /// Episodes to run (a CEBAF episode is one setting; a Pendulum one 200 steps).
    pub episodes: u64,
    /// Pareto policies: α = (U, 1 − U).
    pub preference: Option<f64>,
    /// The CSV log; `None`: `RUN_DIR/deploy/<UTC time>.csv`.
    pub log: Option<PathBuf>,
    /// Seed of the first reset (the simulator's start states).
    pub seed: u64,
    /// Wait for the env-server at start, and for each round trip.
    pub timeout: Duration,
    /// How long to wait for a lost env-server: `None` without limit, zero not at all.
    pub env_wait: Option<Duration>,
    /// Refused requests in a row after which the run gives up.
    pub max_refusals: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum FrozenError {
    /// The checkpoint cannot be run here (exit status 2).
    #[error("{0}")]
    Refused(String),
    #[error("--policy: {0}")]
    Policy(#[from] PolicyFileError),
    #[error(transparent)]
    Remote(#[from] RemoteError),
    #[error("the log {path}: {source}")]
    Log {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl FrozenError {
    /// Bad input or a checkpoint that does not fit the server: retrying cannot help.
    pub fn is_mismatch(&self) -> bool {
        match self {
            Self::Refused(_) | Self::Policy(_) => true,
            Self::Remote(e) => e.is_mismatch(),
            Self::Log { .. } => false,
        }
    }
}

/// A checkpoint checked against the command line, ready to act.
#[derive(Debug, Clone)]
pub struct Deployable {
    pub path: PathBuf,
    pub file: PolicyFile,
    pub problem: String,
    pub objective: String,
    /// Preference weights appended to each observation (empty unless Pareto).
    pub alpha: Vec<f32>,
}

fn meta<'a>(file: &'a PolicyFile, path: &Path, key: &str) -> Result<&'a str, FrozenError> {
    file.metadata.get(key).map(String::as_str).ok_or_else(|| {
        FrozenError::Refused(format!(
            "--policy {}: the checkpoint has no `{key}` metadata; retrain it with this lcrl",
            path.display()
        ))
    })
}

/// Read `options.policy`'s checkpoint and check it against `--problem` and `--preference`.
pub fn load(options: &FrozenOptions) -> Result<Deployable, FrozenError> {
    let path = if options.policy.is_dir() {
        options.policy.join("checkpoint.safetensors")
    } else {
        options.policy.clone()
    };
    let file = PolicyFile::read(&path)?;
    let problem = meta(&file, &path, "problem")?.to_string();
    if problem != options.problem {
        return Err(FrozenError::Refused(format!(
            "--policy {}: the checkpoint's problem is {problem}, not --problem {}",
            path.display(),
            options.problem
        )));
    }
    let objective = meta(&file, &path, "objective")?.to_string();
    let preferences = file
        .card
        .inputs
        .iter()
        .filter(|name| name.starts_with("alpha."))
        .count();
    let alpha = match (preferences, options.preference) {
        (0, None) => Vec::new(),
        (0, Some(_)) => {
            return Err(FrozenError::Refused(format!(
                "--preference: the policy in {} ({objective}) takes no preference weights",
                path.display()
            )));
        }
        (2, Some(u)) if (0.0..=1.0).contains(&u) => vec![u as f32, (1.0 - u) as f32],
        (2, Some(u)) => {
            return Err(FrozenError::Refused(format!(
                "--preference must lie in [0, 1], got {u}"
            )));
        }
        (2, None) => {
            return Err(FrozenError::Refused(format!(
                "--policy {}: a Pareto (conditional) policy needs --preference U: its \
                 preference weights are α = (U, 1 − U) over ({})",
                path.display(),
                file.card
                    .inputs
                    .iter()
                    .filter_map(|n| n.strip_prefix("alpha."))
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        (k, _) => {
            return Err(FrozenError::Refused(format!(
                "--policy {}: the policy reads {k} preference weights; --preference sets two",
                path.display()
            )));
        }
    };
    Ok(Deployable {
        path,
        file,
        problem,
        objective,
        alpha,
    })
}

impl Deployable {
    /// Refuse an env-server this policy was not trained for, naming what differs.
    pub fn check_server(&self, spec: &SpecInfo) -> Result<(), FrozenError> {
        let here = self.path.display();
        if spec.problem != self.problem {
            return Err(FrozenError::Refused(format!(
                "--policy {here}: trained on {}, the env-server serves {}",
                self.problem, spec.problem
            )));
        }
        let hash = meta(&self.file, &self.path, "table_hash")?;
        let trained = u64::from_str_radix(hash, 16).map_err(|_| {
            FrozenError::Refused(format!("--policy {here}: table_hash {hash:?} is not hex"))
        })?;
        if trained != spec.table_hash {
            return Err(FrozenError::Refused(format!(
                "--policy {here}: trained on the cavity table with table_hash {trained:016x}, \
                 the env-server's table has {:016x} (another table, or one edited since)",
                spec.table_hash
            )));
        }
        let layout = self.file.policy.layout();
        let (inputs, outputs) = (layout.input_dim(), layout.output_dim());
        if inputs != spec.obs_dim + self.alpha.len() || outputs != spec.action_dim {
            return Err(FrozenError::Refused(format!(
                "--policy {here}: the policy takes {inputs} inputs and gives {outputs} outputs; \
                 the env-server's {} has {} observations (+{} preference weights) and {} \
                 actions",
                spec.problem,
                spec.obs_dim,
                self.alpha.len(),
                spec.action_dim
            )));
        }
        Ok(())
    }
}

/// Days since 1970-01-01 to a (year, month, day) of the proleptic Gregorian calendar.
fn civil(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let month = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(month <= 2), month, day)
}

/// `YYYYmmdd-HHMMSS` in UTC.
fn utc_stamp(at: SystemTime) -> String {
    let secs = at.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()) as i64;
    let (y, m, d) = civil(secs.div_euclid(86_400));
    let s = secs.rem_euclid(86_400);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        s / 3600,
        s / 60 % 60,
        s % 60
    )
}

/// The default log path of a run directory.
pub fn default_log(policy: &Path) -> PathBuf {
    let dir = if policy.is_dir() {
        policy.to_path_buf()
    } else {
        policy.parent().unwrap_or(Path::new(".")).to_path_buf()
    };
    dir.join("deploy")
        .join(format!("{}.csv", utc_stamp(SystemTime::now())))
}

/// Units of the CEBAF observables, for the summary.
fn unit(name: &str) -> &'static str {
    match name {
        "heat" => " W",
        "trip" => " /h",
        "energy" => " MeV",
        _ => "",
    }
}

/// A CSV field: quoted when it holds a comma, quote or line break.
fn field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The per-step CSV log.
struct StepLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl StepLog {
    fn create(path: &Path, dep: &Deployable, spec: &SpecInfo) -> Result<Self, FrozenError> {
        let err = |source| FrozenError::Log {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(err)?;
        }
        let mut out = BufWriter::new(File::create(path).map_err(err)?);
        // The column names of `learner evaluate`'s evaluation.csv where they mean the same:
        // the policy card's input and output names (a cavity's id; its setting in the card's
        // units), the observables, the reward and in_band. So `load_policy.py --obs-csv`
        // reads a deploy log as it reads an evaluation.
        let mut header = vec!["episode".to_string(), "step".into(), "status".into()];
        // What the policy read (the observation; preference weights are fixed for the run).
        header.extend(
            dep.file.card.inputs[..spec.obs_dim]
                .iter()
                .map(|i| field(i)),
        );
        header.extend(dep.file.card.outputs.iter().map(|o| field(o)));
        header.extend(spec.observable_names.iter().map(|n| field(n)));
        match spec.objective_names.as_slice() {
            [_] => header.push("reward".into()),
            names => header.extend(names.iter().map(|n| field(&format!("reward.{n}")))),
        }
        header.extend(["in_band".into(), "done".into(), "reason".into()]);
        writeln!(out, "{}", header.join(",")).map_err(err)?;
        Ok(Self {
            path: path.to_path_buf(),
            out,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn row(
        &mut self,
        episode: u64,
        step: u64,
        status: &str,
        obs: &[f64],
        settings: &[f64],
        measured: Option<(&[f64], &[f64], bool, bool)>,
        spec: &SpecInfo,
        reason: &str,
    ) -> Result<(), FrozenError> {
        let mut cells = vec![episode.to_string(), step.to_string(), status.to_string()];
        cells.extend(obs.iter().map(|v| v.to_string()));
        cells.extend(settings.iter().map(|v| v.to_string()));
        match measured {
            Some((observables, reward, in_band, done)) => {
                cells.extend(observables.iter().map(|v| v.to_string()));
                cells.extend(reward.iter().map(|v| v.to_string()));
                cells.push(u8::from(in_band).to_string());
                cells.push(u8::from(done).to_string());
            }
            None => {
                let blanks = spec.observable_names.len() + spec.objective_names.len() + 2;
                cells.extend(std::iter::repeat_n(String::new(), blanks));
            }
        }
        cells.push(field(reason));
        writeln!(self.out, "{}", cells.join(",")).map_err(|source| FrozenError::Log {
            path: self.path.clone(),
            source,
        })
    }

    fn flush(&mut self) -> Result<(), FrozenError> {
        self.out.flush().map_err(|source| FrozenError::Log {
            path: self.path.clone(),
            source,
        })
    }
}

/// What a frozen-policy run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// Episodes run to their end.
    pub episodes: u64,
    /// Episodes a refusal ended.
    pub refused: u64,
    /// Steps the env-server applied.
    pub steps: u64,
    /// Intermediate steps of ramps on a protected machine (also applied; not in `steps`).
    pub ramp_steps: u64,
    /// Sum of each observable over the applied steps.
    pub observable_sums: Vec<f64>,
    /// Applied steps whose constrained observable lay in its band.
    pub in_band: u64,
    /// Sum over completed episodes of their return (the first objective's rewards).
    pub return_sum: f64,
    /// A signal stopped the run before its episodes were done.
    pub interrupted: bool,
    pub log: PathBuf,
}

impl Summary {
    /// One line: episodes, steps, refusals, and the means (heat, trip, energy and in-band
    /// share for CEBAF; the return for Pendulum).
    pub fn line(&self, spec: &SpecInfo) -> String {
        let mut text = format!(
            "frozen policy on {}: {} episode{} completed, {} refused, {} step{} applied",
            spec.problem,
            self.episodes,
            if self.episodes == 1 { "" } else { "s" },
            self.refused,
            self.steps,
            if self.steps == 1 { "" } else { "s" },
        );
        if self.steps > 0 {
            let n = self.steps as f64;
            if spec.problem == "pendulum" {
                if self.episodes > 0 {
                    text.push_str(&format!(
                        "; mean return {:.2}",
                        self.return_sum / self.episodes as f64
                    ));
                }
            } else {
                for (name, sum) in spec.observable_names.iter().zip(&self.observable_sums) {
                    text.push_str(&format!("; mean {name} {:.4}{}", sum / n, unit(name)));
                }
                text.push_str(&format!(
                    "; in band {:.0} %",
                    100.0 * self.in_band as f64 / n
                ));
            }
        }
        if self.ramp_steps > 0 {
            text.push_str(&format!(
                "; {} ramp step{} on the way",
                self.ramp_steps,
                if self.ramp_steps == 1 { "" } else { "s" }
            ));
        }
        if self.interrupted {
            text.push_str("; stopped by a signal");
        }
        text.push_str(&format!("; log {}", self.log.display()));
        text
    }

    /// Count a step the env-server applied.
    fn applied(&mut self, s: &Step, in_band: bool) {
        self.steps += 1;
        self.in_band += u64::from(in_band);
        for (sum, v) in self.observable_sums.iter_mut().zip(&s.observables) {
            *sum += v;
        }
    }
}

/// Sleep up to `pause`, waking early for a stop request.
fn pause(pause: Duration, termination: Termination) {
    let until = Instant::now() + pause;
    while !termination.requested() {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}

/// Why a request was not applied.
enum Failure {
    /// The server refused it (machine protection, a fault): the episode is over.
    Refused(ClientError),
    /// The server was lost and is back: the episode starts again.
    Rejoined,
    /// A stop was requested while waiting for the server.
    Stopped,
}

/// Run `options`' policy against its env-server; the summary is also printed.
pub fn run(options: &FrozenOptions, termination: Termination) -> Result<Summary, FrozenError> {
    let dep = load(options)?;
    let mut env = RemoteEnv::connect(
        &options.run,
        &options.problem,
        options.actor_id,
        options.timeout,
        options.seed,
    )?;
    let result = drive(options, &dep, &mut env, termination);
    RemoteEnv::disconnect();
    result
}

/// The policy on the connected `env`: refused before the first request unless it fits the
/// server; the summary is printed at the end.
fn drive(
    o: &FrozenOptions,
    dep: &Deployable,
    env: &mut RemoteEnv,
    termination: Termination,
) -> Result<Summary, FrozenError> {
    let spec = env.info().clone();
    dep.check_server(&spec)?;
    let mut deployment = Deployment::start(o, dep, spec)?;
    deployment.run_episodes(env, termination)?;
    deployment.finish()
}

/// A frozen-policy run in progress: what it was asked, its log, and what it counted.
struct Deployment<'a> {
    options: &'a FrozenOptions,
    dep: &'a Deployable,
    spec: SpecInfo,
    log: StepLog,
    summary: Summary,
    actions: Actions,
    streak: RefusalStreak,
}

/// How an episode ended, for the loop over episodes.
enum Ending {
    /// It ran to its end, or a refused step ended it: it counts, and its rows are flushed.
    Over,
    /// Its reset was refused: it counts; its row is flushed later.
    ResetRefused,
    /// The env-server was lost and is back: the episode is void and is run again.
    Rejoined,
    /// A stop was requested.
    Stopped,
}

impl<'a> Deployment<'a> {
    /// Open the log and say what runs where.
    fn start(
        options: &'a FrozenOptions,
        dep: &'a Deployable,
        spec: SpecInfo,
    ) -> Result<Self, FrozenError> {
        let log_path = options
            .log
            .clone()
            .unwrap_or_else(|| default_log(&options.policy));
        let log = StepLog::create(&log_path, dep, &spec)?;
        info!(
            "frozen policy {} ({}, {}, step {}) on run {} ({}), {} episode(s); log {}",
            dep.path.display(),
            dep.file.metadata.get("agent").map_or("?", String::as_str),
            dep.objective,
            dep.file.metadata.get("step").map_or("?", String::as_str),
            options.run,
            spec.problem,
            options.episodes,
            log_path.display()
        );
        let summary = Summary {
            observable_sums: vec![0.0; spec.observable_names.len()],
            log: log_path,
            ..Summary::default()
        };
        Ok(Self {
            options,
            dep,
            log,
            summary,
            actions: Actions::new(dep.file.policy.layout()),
            streak: RefusalStreak::default(),
            spec,
        })
    }

    /// Episodes until `--episodes` of them count or a stop is requested.
    fn run_episodes(
        &mut self,
        env: &mut RemoteEnv,
        termination: Termination,
    ) -> Result<(), FrozenError> {
        let mut episode = 0u64;
        while episode < self.options.episodes {
            if termination.requested() {
                self.summary.interrupted = true;
                break;
            }
            match self.episode(env, episode + 1, termination)? {
                Ending::Over => {
                    episode += 1;
                    self.log.flush()?;
                }
                Ending::ResetRefused => episode += 1,
                Ending::Rejoined => {}
                Ending::Stopped => {
                    self.summary.interrupted = true;
                    break;
                }
            }
        }
        Ok(())
    }

    /// Episode `number`: a reset, then the policy's steps.
    fn episode(
        &mut self,
        env: &mut RemoteEnv,
        number: u64,
        termination: Termination,
    ) -> Result<Ending, FrozenError> {
        let obs = match env.reset(None) {
            Ok(obs) => obs,
            Err(e) => {
                return match failure(self.options, env, e, termination)? {
                    Failure::Refused(cause) => {
                        self.reset_refused(number, cause, termination)?;
                        Ok(Ending::ResetRefused)
                    }
                    Failure::Rejoined => Ok(Ending::Rejoined),
                    Failure::Stopped => Ok(Ending::Stopped),
                };
            }
        };
        if obs.is_empty() {
            return Err(FrozenError::Refused(
                "the env-server's observation does not fit its spec".into(),
            ));
        }
        self.steps(env, number, obs, termination)
    }

    /// The policy's steps from the reset's observation `obs` until the episode ends, a
    /// refusal ends it, the server is lost or a stop is requested.
    fn steps(
        &mut self,
        env: &mut RemoteEnv,
        episode: u64,
        mut obs: Vec<f64>,
        termination: Termination,
    ) -> Result<Ending, FrozenError> {
        let mut step = 0u64;
        let mut episode_return = 0.0;
        loop {
            if termination.requested() {
                // The episode in progress is abandoned between two steps.
                return Ok(Ending::Stopped);
            }
            self.actions.decide(self.dep, &obs, &self.spec)?;
            step += 1;
            let result = env.step(&self.actions.request);
            // On a protected machine the step was a ramp: its settings on the way, each
            // applied and measured by the server, logged before the step's own row.
            log_ramp(
                &mut self.log,
                self.dep,
                env,
                (episode, step),
                &obs,
                &self.spec,
                &mut self.summary,
            )?;
            let s = match result {
                Ok(s) => s,
                Err(e) => {
                    return match failure(self.options, env, e, termination)? {
                        Failure::Refused(cause) => {
                            self.step_refused((episode, step), &obs, cause, termination)?;
                            Ok(Ending::Over)
                        }
                        Failure::Rejoined => Ok(Ending::Rejoined),
                        Failure::Stopped => Ok(Ending::Stopped),
                    };
                }
            };
            self.streak.applied();
            let in_band = self.spec.constraint.holds(&s.observables);
            let done = s.terminated || s.truncated;
            self.log.row(
                episode,
                step,
                "applied",
                &obs,
                &self.actions.physical,
                Some((&s.observables, &s.reward, in_band, done)),
                &self.spec,
                "",
            )?;
            self.summary.applied(&s, in_band);
            episode_return += s.reward.first().copied().unwrap_or(0.0);
            if done {
                self.completed((episode, step), episode_return, &s, in_band);
                return Ok(Ending::Over);
            }
            obs = s.next_obs;
        }
    }

    /// An episode run to its end: counted and shown with its last step's observables.
    fn completed(
        &mut self,
        (episode, step): (u64, u64),
        episode_return: f64,
        s: &Step,
        in_band: bool,
    ) {
        self.summary.episodes += 1;
        self.summary.return_sum += episode_return;
        let observed: Vec<String> = self
            .spec
            .observable_names
            .iter()
            .zip(&s.observables)
            .map(|(n, v)| format!("{n} {v:.4}{}", unit(n)))
            .collect();
        println!(
            "episode {episode}: {step} step(s), return {episode_return:.4}; \
             last step: {}{}",
            observed.join(", "),
            if in_band {
                " (in band)"
            } else {
                " (out of band)"
            }
        );
    }

    /// A refused reset: its row has no observation and no setting.
    fn reset_refused(
        &mut self,
        episode: u64,
        cause: ClientError,
        termination: Termination,
    ) -> Result<(), FrozenError> {
        let reason = cause.to_string();
        let (no_obs, none) = (
            vec![f64::NAN; self.spec.obs_dim],
            vec![f64::NAN; self.actions.action.len()],
        );
        self.log.row(
            episode,
            0,
            "reset_refused",
            &no_obs,
            &none,
            None,
            &self.spec,
            &reason,
        )?;
        self.refused(cause, termination)
    }

    /// A refused step: logged with what the policy asked for, and shown.
    fn step_refused(
        &mut self,
        (episode, step): (u64, u64),
        obs: &[f64],
        cause: ClientError,
        termination: Termination,
    ) -> Result<(), FrozenError> {
        let reason = cause.to_string();
        self.log.row(
            episode,
            step,
            "refused",
            obs,
            &self.actions.physical,
            None,
            &self.spec,
            &reason,
        )?;
        println!(
            "episode {episode}, step {step}: REFUSED by the env-server, nothing \
             applied: {reason}"
        );
        self.refused(cause, termination)
    }

    /// A refusal of either kind: counted, and the back-off after a fault.
    fn refused(&mut self, cause: ClientError, termination: Termination) -> Result<(), FrozenError> {
        self.streak
            .refused(self.options, &mut self.summary, cause)?;
        self.streak.pause_after(termination);
        Ok(())
    }

    /// Flush the log and print the summary.
    fn finish(mut self) -> Result<Summary, FrozenError> {
        self.log.flush()?;
        println!("{}", self.summary.line(&self.spec));
        Ok(self.summary)
    }
}

/// The policy's answer to one observation in each unit it is needed in; the buffers are
/// reused from step to step.
struct Actions {
    /// The observation, then the preference weights.
    input: Vec<f32>,
    /// The policy's output, in [-1, 1].
    action: Vec<f32>,
    /// The output in the card's units: what the log shows.
    physical: Vec<f64>,
    /// The output in the env-server's units: what is sent.
    request: Vec<f64>,
}

impl Actions {
    fn new(layout: &Layout) -> Self {
        Self {
            input: Vec::with_capacity(layout.input_dim()),
            action: vec![0.0f32; layout.output_dim()],
            physical: Vec::new(),
            request: Vec::new(),
        }
    }

    /// What the policy asks for at `obs`.
    fn decide(
        &mut self,
        dep: &Deployable,
        obs: &[f64],
        spec: &SpecInfo,
    ) -> Result<(), FrozenError> {
        self.input.clear();
        self.input.extend(obs.iter().map(|&x| x as f32));
        self.input.extend_from_slice(&dep.alpha);
        dep.file
            .act(&self.input, &mut self.action, &mut self.physical)
            .map_err(|e| FrozenError::Refused(format!("the policy: {e}")))?;
        to_env_units(
            &self.action,
            &spec.action_low,
            &spec.action_high,
            &mut self.request,
        );
        Ok(())
    }
}

/// One `ramp` row per intermediate step of the last step's ramp; its input columns hold
/// the observation the step started from (`start` for the first).
fn log_ramp(
    log: &mut StepLog,
    dep: &Deployable,
    env: &RemoteEnv,
    (episode, step): (u64, u64),
    start: &[f64],
    spec: &SpecInfo,
    summary: &mut Summary,
) -> Result<(), FrozenError> {
    let band = spec.constraint;
    let mut from = start;
    for (setting, s) in env.ramp_steps() {
        let in_band = band.holds(&s.observables);
        // The setting back in the policy's [-1, 1], then in the card's units, as the
        // policy's own rows.
        let mut normalised = Vec::new();
        from_env_units(
            setting,
            &spec.action_low,
            &spec.action_high,
            &mut normalised,
        );
        let mut physical = Vec::new();
        dep.file.card.to_physical(&normalised, &mut physical);
        log.row(
            episode,
            step,
            "ramp",
            from,
            &physical,
            Some((&s.observables, &s.reward, in_band, false)),
            spec,
            "",
        )?;
        summary.ramp_steps += 1;
        from = &s.next_obs;
    }
    Ok(())
}

/// Refusals in a row, and MachineFaults among them: when the run gives up, and how long it
/// backs off before the next episode.
#[derive(Debug, Default)]
struct RefusalStreak {
    refusals: u32,
    faults: u32,
}

impl RefusalStreak {
    /// An applied step ends the streak.
    fn applied(&mut self) {
        self.refusals = 0;
        self.faults = 0;
    }

    /// Account for a refusal: counted, shown, and the end of the run after
    /// `--max-consecutive-refusals` in a row.
    fn refused(
        &mut self,
        o: &FrozenOptions,
        summary: &mut Summary,
        cause: ClientError,
    ) -> Result<(), FrozenError> {
        summary.refused += 1;
        self.refusals += 1;
        if matches!(
            cause,
            ClientError::Refused {
                status: Status::MachineFault,
                ..
            }
        ) {
            self.faults += 1;
        } else {
            self.faults = 0;
        }
        warn!(
            "{cause} ({} in a row, giving up at {}); not sent again",
            self.refusals, o.max_refusals
        );
        if self.refusals >= o.max_refusals {
            return Err(RemoteError::Refusals {
                actor_id: o.actor_id,
                count: self.refusals,
                last: Box::new(cause),
            }
            .into());
        }
        Ok(())
    }

    /// After a MachineFault the machine may need time (a trip recovering): back off before
    /// the next episode, longer with each one in a row.
    fn pause_after(&self, termination: Termination) {
        if self.faults > 0 {
            pause(crate::remote::fault_pause(self.faults), termination);
        }
    }
}

/// What the failure `error` of the last request means: a refusal, or a lost server waited
/// for. An error that is not the connection's (a local check) ends the run.
fn failure(
    o: &FrozenOptions,
    env: &mut RemoteEnv,
    error: EnvError,
    termination: Termination,
) -> Result<Failure, FrozenError> {
    let cause = match into_client_error(error) {
        Ok(cause) => cause,
        Err(e) => {
            return Err(FrozenError::Refused(format!(
                "the env-server connection: {e}"
            )));
        }
    };
    if !server_lost(&cause) {
        return match cause {
            ClientError::Refused { status, .. }
                if !matches!(
                    status,
                    Status::VersionMismatch
                        | Status::WrongDimension
                        | Status::UnknownRequest
                        | Status::TooManyActors
                ) =>
            {
                Ok(Failure::Refused(cause))
            }
            other => Err(RemoteError::from(other).into()),
        };
    }
    let lost = |cause, outcome: String| RemoteError::EnvServerLost {
        problem: o.problem.clone(),
        run: o.run.to_string(),
        cause: Box::new(cause),
        outcome,
    };
    if o.env_wait == Some(Duration::ZERO) {
        return Err(lost(cause, "not waiting for a restart (--env-wait-s 0)".into()).into());
    }
    warn!(
        "env-server for {} in run {} gone ({cause}); waiting for it to restart",
        o.problem, o.run
    );
    let rejoined = env.rejoin(
        o.env_wait,
        RECONNECT_SLICE,
        || Ok(!termination.requested()),
        |rest| {
            pause(rest, termination);
            !termination.requested()
        },
    )?;
    match rejoined {
        Rejoin::Back { after, .. } => {
            info!(
                "env-server back after {:.1} s; the episode starts again",
                after.as_secs_f64()
            );
            Ok(Failure::Rejoined)
        }
        Rejoin::GaveUp => Err(lost(
            cause,
            format!(
                "no env-server came back within {:?} (--env-wait-s)",
                o.env_wait.unwrap_or_default()
            ),
        )
        .into()),
        Rejoin::Stopped => Ok(Failure::Stopped),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcrl_nn::{Activation, Layout, Mlp, PolicyCard};

    /// A checkpoint of a 2-cavity policy (`inputs` observations, `alpha` weights) in a
    /// directory of its own; the directory.
    fn checkpoint(tag: &str, alpha: &[&str], objective: &str) -> PathBuf {
        let inputs = 2 + alpha.len();
        let policy = Mlp::new(Layout::mlp(inputs, &[4], 2, Activation::Tanh).unwrap(), 1);
        let mut names = vec!["c1 gradient".to_string(), "c2 gradient".to_string()];
        names.extend(alpha.iter().map(|a| format!("alpha.{a}")));
        let card = PolicyCard::new(
            "actor",
            &policy,
            names,
            vec!["c1".into(), "c2".into()],
            vec![5.0, 5.0],
            vec![15.0, 15.0],
            "MV/m",
        )
        .unwrap();
        let mut meta = card.to_metadata();
        meta.push(("problem".into(), "8d".into()));
        meta.push(("objective".into(), objective.into()));
        meta.push(("table_hash".into(), "00000000000000ab".into()));
        let tensors: Vec<_> = policy
            .tensors()
            .into_iter()
            .map(|t| {
                let values = policy.params()[t.range()].to_vec();
                (format!("actor.{}", t.name), t.shape, values)
            })
            .collect();
        let dir = std::env::temp_dir().join(format!("lcrl-frozen-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bytes = lcrl_nn::policy_file::write_tensors(&tensors, meta).unwrap();
        std::fs::write(dir.join("checkpoint.safetensors"), bytes).unwrap();
        dir
    }

    fn options(policy: &Path, problem: &str, preference: Option<f64>) -> FrozenOptions {
        FrozenOptions {
            run: RunId::new("unused").unwrap(),
            problem: problem.into(),
            policy: policy.to_path_buf(),
            actor_id: 0,
            episodes: 1,
            preference,
            log: None,
            seed: 0,
            timeout: Duration::from_secs(1),
            env_wait: None,
            max_refusals: 1,
        }
    }

    fn refusal(result: Result<Deployable, FrozenError>) -> String {
        let e = result.expect_err("refused");
        assert!(e.is_mismatch(), "{e}");
        e.to_string()
    }

    #[test]
    fn checkpoints_are_checked_against_the_command_line() {
        let plain = checkpoint("plain", &[], "heat");
        let dep = load(&options(&plain, "8d", None)).unwrap();
        assert!(dep.alpha.is_empty());
        assert!(refusal(load(&options(&plain, "16d", None))).contains("problem is 8d"));
        assert!(refusal(load(&options(&plain, "8d", Some(0.5)))).contains("--preference"));

        let pareto = checkpoint("pareto", &["heat", "trip"], "pareto");
        let needs = refusal(load(&options(&pareto, "8d", None)));
        assert!(
            needs.contains("needs --preference") && needs.contains("heat, trip"),
            "{needs}"
        );
        assert!(refusal(load(&options(&pareto, "8d", Some(1.5)))).contains("[0, 1]"));
        let dep = load(&options(&pareto, "8d", Some(0.25))).unwrap();
        assert_eq!(dep.alpha, vec![0.25, 0.75]);

        // No card: refused, naming the missing key.
        let old = plain.join("old.safetensors");
        let file = lcrl_nn::policy_file::TensorFile::read(&dep.path).unwrap();
        let tensors: Vec<_> = file
            .names()
            .map(|n| {
                let (shape, values) = file.tensor(n).unwrap();
                (n.to_string(), shape.to_vec(), values.to_vec())
            })
            .collect();
        let bytes = lcrl_nn::policy_file::write_tensors(&tensors, vec![]).unwrap();
        std::fs::write(&old, bytes).unwrap();
        assert!(refusal(load(&options(&old, "8d", None))).contains("no policy card"));
        for dir in [plain, pareto] {
            std::fs::remove_dir_all(dir).unwrap();
        }
    }

    #[test]
    fn a_server_of_another_table_or_size_is_refused() {
        let dir = checkpoint("server", &[], "heat");
        let dep = load(&options(&dir, "8d", None)).unwrap();
        let spec = |table_hash, obs_dim| SpecInfo {
            protocol_version: 0,
            problem: "8d".into(),
            objective: "heat".into(),
            obs_dim,
            action_dim: 2,
            state_dim: obs_dim,
            observable_names: vec![],
            objective_names: vec![],
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            episode_len: 1,
            constraint: lcrl_proto::spec::Band {
                observable: 0,
                lower: 0.0,
                upper: 1.0,
                weight: 1.0,
            },
            table_hash,
            server_instance: 1,
            protection: lcrl_proto::ProtectionInfo {
                action_tolerance: 0.0,
                max_step_change: None,
                watchdog: None,
                max_change_per_s: None,
                energy_interlock_margin: None,
            },
        };
        dep.check_server(&spec(0xab, 2)).unwrap();
        let table = dep.check_server(&spec(0xac, 2)).unwrap_err().to_string();
        assert!(
            table.contains("table_hash 00000000000000ab") && table.contains("00000000000000ac")
        );
        let size = dep.check_server(&spec(0xab, 3)).unwrap_err().to_string();
        assert!(size.contains("3 observations"), "{size}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn utc_stamps_follow_the_calendar() {
        assert_eq!(utc_stamp(UNIX_EPOCH), "19700101-000000");
        // 2024-02-29 12:34:56 UTC, a leap day.
        let t = UNIX_EPOCH + Duration::from_secs(1_709_210_096);
        assert_eq!(utc_stamp(t), "20240229-123456");
    }

    #[test]
    fn csv_fields_with_commas_or_quotes_are_quoted() {
        assert_eq!(field("plain"), "plain");
        assert_eq!(field("a, b"), "\"a, b\"");
        assert_eq!(field("say \"no\""), "\"say \"\"no\"\"\"");
    }
}
