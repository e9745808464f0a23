//! Experiments: a sweep over problems × objectives × agents × trials, each trial a separate
//! `learner train --serial` process, and the summary tables of the paper (mean (std) heat and
//! trip, convergence rate, gap to the optimum, NH) gathered from whatever trial directories
//! exist.
//!
//! Layout: `OUT/<problem>/<objective>/<agent>/trial-<k>/` is an ordinary run directory
//! (`train.rs`) plus `train.log`, the trial's output. Trial k uses seed `seed_base + k`, so
//! the agents of a sweep see the same seeds. A trial is done when its `summary.json`
//! exists; a directory without one (a crash, a kill, a failed run) is removed and the trial
//! run again from scratch, so a sweep resumes by running the same command again. The same
//! layout is what the Slurm script writes and what `learner summarize` reads.

use std::collections::{BTreeMap, VecDeque};
use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use lcrl_physics::PROBLEMS;
use lcrl_physics::registry::Choice;

use crate::config::AgentKind;
use crate::report::data::{Metrics, front_nh, read_points_csv, read_summary};
use crate::train::{OptimumSummary, Summary, finite};

/// Objectives a sweep accepts (the CLI's names; `pareto` is the multi-objective agents').
pub const OBJECTIVES: &[&str] = &["heat", "trip", "multi", "pareto", "reward"];

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("{0}")]
    Plan(String),
    // Not `source`: the message already carries it, and anyhow would print it twice.
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error(
        "{path} was run with {what} {found}, this sweep asks for {wanted}; use the sweep's \
         original settings, or another --out, or remove that trial directory"
    )]
    Mismatch {
        path: PathBuf,
        what: &'static str,
        found: String,
        wanted: String,
    },
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SweepError + '_ {
    move |error| SweepError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPlan {
    pub problems: Vec<String>,
    pub objectives: Vec<String>,
    pub agents: Vec<AgentKind>,
    pub trials: usize,
    pub steps: u64,
    pub seed_base: u64,
    /// A `--config` file passed to every trial.
    pub config: Option<PathBuf>,
    pub out: PathBuf,
}

/// One trial of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    pub problem: String,
    pub objective: String,
    pub agent: AgentKind,
    pub index: usize,
    pub seed: u64,
    pub dir: PathBuf,
}

impl Trial {
    /// `8d/heat/td3/trial-0`.
    pub fn name(&self) -> String {
        format!(
            "{}/{}/{}/trial-{}",
            self.problem,
            self.objective,
            self.agent.name(),
            self.index
        )
    }

    pub fn is_done(&self) -> bool {
        self.dir.join("summary.json").is_file()
    }

    pub fn log_path(&self) -> PathBuf {
        self.dir.join("train.log")
    }
}

/// Names that go into paths and shell scripts: lower-case letters, digits and `-`.
fn plain_name(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
}

impl SweepPlan {
    pub fn validate(&self) -> Result<(), SweepError> {
        let bad = |m: String| Err(SweepError::Plan(m));
        if self.problems.is_empty() || self.objectives.is_empty() || self.agents.is_empty() {
            return bad("a sweep needs at least one problem, objective and agent".into());
        }
        if self.trials == 0 || self.steps == 0 {
            return bad("--trials and --steps must be at least 1".into());
        }
        for p in &self.problems {
            Choice::by_name(p).map_err(|e| SweepError::Plan(e.to_string()))?;
        }
        for o in &self.objectives {
            if !OBJECTIVES.contains(&o.as_str()) {
                return bad(format!(
                    "unknown objective {o:?}: expected one of {}",
                    OBJECTIVES.join(", ")
                ));
            }
            for p in &self.problems {
                let pendulum = p == "pendulum";
                if pendulum != (o == "reward") {
                    return bad(format!(
                        "objective {o} does not apply to problem {p} (pendulum has only \
                         reward; the CEBAF problems heat, trip, multi and pareto)"
                    ));
                }
            }
        }
        for name in self.problems.iter().chain(&self.objectives) {
            if !plain_name(name) {
                return bad(format!(
                    "{name:?}: names must be lower-case letters, digits, -"
                ));
            }
        }
        if let Some(c) = &self.config
            && !c.is_file()
        {
            return bad(format!("config file {} does not exist", c.display()));
        }
        Ok(())
    }

    /// Every trial, problem by problem, then objective, agent and trial index.
    pub fn trials(&self) -> Vec<Trial> {
        let mut out = Vec::new();
        for problem in &self.problems {
            for objective in &self.objectives {
                for &agent in &self.agents {
                    for index in 0..self.trials {
                        out.push(Trial {
                            problem: problem.clone(),
                            objective: objective.clone(),
                            agent,
                            index,
                            seed: self.seed_base + index as u64,
                            dir: self
                                .out
                                .join(problem)
                                .join(objective)
                                .join(agent.name())
                                .join(format!("trial-{index}")),
                        });
                    }
                }
            }
        }
        out
    }

    /// `learner` arguments of a trial (after the executable).
    pub fn train_args(&self, trial: &Trial) -> Vec<OsString> {
        let mut args: Vec<OsString> = [
            "train",
            "--serial",
            "--problem",
            &trial.problem,
            "--agent",
            trial.agent.name(),
            "--objective",
            &trial.objective,
            "--steps",
            &self.steps.to_string(),
            "--seed",
            &trial.seed.to_string(),
        ]
        .iter()
        .map(OsString::from)
        .collect();
        args.push("--out".into());
        args.push(trial.dir.clone().into_os_string());
        if let Some(c) = &self.config {
            args.push("--config".into());
            args.push(c.clone().into_os_string());
        }
        args
    }

    /// [`SweepPlan::train_args`] of a trial run `jobs` at a time: with more than one at once,
    /// `--threads 1` (over any `td3.threads` of the config file), so that the trials, not
    /// the threads of one update, share the cores.
    pub fn trial_args(&self, trial: &Trial, jobs: usize) -> Vec<OsString> {
        let mut args = self.train_args(trial);
        if jobs > 1 {
            args.extend(["--threads", "1"].map(OsString::from));
        }
        args
    }

    /// Refuses to resume over finished trials that were run with other settings.
    pub fn check_finished(&self) -> Result<(), SweepError> {
        for t in self.trials().iter().filter(|t| t.is_done()) {
            let path = t.dir.join("summary.json");
            let s = read_summary(&path)?;
            if s.steps != self.steps {
                return Err(SweepError::Mismatch {
                    path,
                    what: "--steps",
                    found: s.steps.to_string(),
                    wanted: self.steps.to_string(),
                });
            }
            if s.seed != t.seed {
                return Err(SweepError::Mismatch {
                    path,
                    what: "seed",
                    found: s.seed.to_string(),
                    wanted: t.seed.to_string(),
                });
            }
        }
        Ok(())
    }
}

/// What happened to one trial.
#[derive(Debug, Clone, PartialEq)]
pub enum TrialStatus {
    /// Found finished: not run again.
    AlreadyDone,
    Finished {
        wall: Duration,
    },
    /// Exit status (None: killed by a signal), or a start failure; the log is kept.
    Failed {
        reason: String,
        log: PathBuf,
    },
}

/// A progress event of [`run_sweep`].
#[derive(Debug, Clone, PartialEq)]
pub enum SweepEvent {
    Started { trial: Trial },
    Done { trial: Trial, status: TrialStatus },
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct SweepOutcome {
    pub already_done: usize,
    pub finished: usize,
    pub failed: Vec<(Trial, String)>,
}

/// Runs the plan's unfinished trials, `jobs` at a time, each as `exe train --serial …` with
/// its output in the trial's `train.log`. A failing trial does not stop the others.
pub fn run_sweep(
    plan: &SweepPlan,
    exe: &Path,
    jobs: usize,
    on_event: &mut dyn FnMut(&SweepEvent),
) -> Result<SweepOutcome, SweepError> {
    plan.validate()?;
    plan.check_finished()?;
    std::fs::create_dir_all(&plan.out).map_err(io(&plan.out))?;
    let mut outcome = SweepOutcome::default();
    let mut queue = VecDeque::new();
    for t in plan.trials() {
        if t.is_done() {
            outcome.already_done += 1;
            on_event(&SweepEvent::Done {
                trial: t,
                status: TrialStatus::AlreadyDone,
            });
        } else {
            queue.push_back(t);
        }
    }
    let queue = Mutex::new(queue);
    let (tx, rx) = mpsc::channel::<SweepEvent>();
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1) {
            let tx = tx.clone();
            let queue = &queue;
            scope.spawn(move || {
                loop {
                    let next = match queue.lock() {
                        Ok(mut q) => q.pop_front(),
                        Err(_) => None,
                    };
                    let Some(trial) = next else { break };
                    let _ = tx.send(SweepEvent::Started {
                        trial: trial.clone(),
                    });
                    let status = run_trial(plan, exe, &trial, jobs);
                    let _ = tx.send(SweepEvent::Done { trial, status });
                }
            });
        }
        drop(tx);
        for event in rx {
            if let SweepEvent::Done { trial, status } = &event {
                match status {
                    TrialStatus::AlreadyDone => outcome.already_done += 1,
                    TrialStatus::Finished { .. } => outcome.finished += 1,
                    TrialStatus::Failed { reason, .. } => {
                        outcome.failed.push((trial.clone(), reason.clone()))
                    }
                }
            }
            on_event(&event);
        }
    });
    Ok(outcome)
}

/// One trial from scratch: a fresh directory, the process, its exit status.
fn run_trial(plan: &SweepPlan, exe: &Path, trial: &Trial, jobs: usize) -> TrialStatus {
    let log = trial.log_path();
    let failed = |reason: String| TrialStatus::Failed {
        reason,
        log: log.clone(),
    };
    if trial.dir.exists()
        && let Err(e) = std::fs::remove_dir_all(&trial.dir)
    {
        return failed(format!("cannot clear {}: {e}", trial.dir.display()));
    }
    if let Err(e) = std::fs::create_dir_all(&trial.dir) {
        return failed(format!("cannot create {}: {e}", trial.dir.display()));
    }
    let (out, err) = match std::fs::File::create(&log).and_then(|f| Ok((f.try_clone()?, f))) {
        Ok(pair) => pair,
        Err(e) => return failed(format!("cannot create {}: {e}", log.display())),
    };
    let started = Instant::now();
    let status = Command::new(exe)
        .args(plan.trial_args(trial, jobs))
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .status();
    match status {
        Err(e) => failed(format!("cannot start {}: {e}", exe.display())),
        Ok(s) if !s.success() => failed(match s.code() {
            Some(c) => format!("exit status {c}"),
            None => "killed by a signal".into(),
        }),
        Ok(_) if !trial.is_done() => failed("exited without writing summary.json".into()),
        Ok(_) => TrialStatus::Finished {
            wall: started.elapsed(),
        },
    }
}

/// Options of the Slurm script beyond the plan.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SlurmOptions {
    /// Most array tasks running at once (`--array=…%N`).
    pub max_running: Option<usize>,
    /// `#SBATCH --time`, e.g. `02:00:00`.
    pub time: Option<String>,
}

/// Single-quoted for bash.
fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Escaped for the inside of a double-quoted bash string (text only: no expansion).
fn shell_double_quoted(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        if matches!(c, '"' | '\\' | '$' | '`') {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

/// A Slurm array job running the plan, one trial per array task: task i runs the i-th line
/// of the script's trial table, into the same directory layout as [`run_sweep`], skipping a
/// trial that already has `summary.json`. `learner summarize OUT` gathers the results.
/// `script` is where the script will be written: its messages name it (under `sbatch`, `$0`
/// is Slurm's spool copy, not the file the user submitted).
pub fn slurm_script(plan: &SweepPlan, exe: &Path, opts: &SlurmOptions, script: &Path) -> String {
    let trials = plan.trials();
    let out = absolute(&plan.out);
    let script = absolute(script);
    let mut s = String::new();
    let _ = writeln!(s, "#!/bin/bash");
    let _ = writeln!(
        s,
        "# lcrl sweep as a Slurm array job: {} trials ({} × {} × {} × {} trials, {} steps).",
        trials.len(),
        plan.problems.join(","),
        plan.objectives.join(","),
        plan.agents
            .iter()
            .map(|a| a.name())
            .collect::<Vec<_>>()
            .join(","),
        plan.trials,
        plan.steps
    );
    let _ = writeln!(
        s,
        "# Submit with `sbatch {}`; when the array is done, `learner summarize {}`",
        script.display(),
        out.display()
    );
    let _ = writeln!(
        s,
        "# writes summary.md/csv. Task i runs line i of TRIALS; finished trials are skipped, so"
    );
    let _ = writeln!(s, "# resubmitting reruns only what is missing.");
    let _ = writeln!(s, "#SBATCH --job-name=lcrl-sweep");
    let throttle = opts
        .max_running
        .map(|n| format!("%{}", n.max(1)))
        .unwrap_or_default();
    let _ = writeln!(
        s,
        "#SBATCH --array=0-{}{throttle}",
        trials.len().saturating_sub(1)
    );
    let _ = writeln!(s, "#SBATCH --ntasks=1");
    let _ = writeln!(s, "#SBATCH --cpus-per-task=1");
    if let Some(t) = &opts.time {
        let _ = writeln!(s, "#SBATCH --time={t}");
    }
    let _ = writeln!(s, "#SBATCH --output={}/slurm/%A_%a.out", out.display());
    let _ = writeln!(s, "set -euo pipefail");
    let _ = writeln!(
        s,
        ": \"${{SLURM_ARRAY_TASK_ID:?submit this script with sbatch: it is an array job}}\""
    );
    let _ = writeln!(
        s,
        "DEFAULT_LEARNER={}",
        shell_quote(&absolute(exe).display().to_string())
    );
    let _ = writeln!(s, "LEARNER=\"${{LEARNER:-$DEFAULT_LEARNER}}\"");
    let _ = writeln!(s, "OUT={}", shell_quote(&out.display().to_string()));
    let _ = writeln!(s, "STEPS={}", plan.steps);
    match &plan.config {
        Some(c) => {
            let _ = writeln!(
                s,
                "CONFIG=(--config {})",
                shell_quote(&absolute(c).display().to_string())
            );
        }
        None => {
            let _ = writeln!(s, "CONFIG=()");
        }
    }
    let _ = writeln!(s, "# problem objective agent trial seed");
    let _ = writeln!(s, "TRIALS=(");
    for t in &trials {
        let _ = writeln!(
            s,
            "  \"{} {} {} {} {}\"",
            t.problem,
            t.objective,
            t.agent.name(),
            t.index,
            t.seed
        );
    }
    let _ = writeln!(s, ")");
    // The index is checked before it is used: under `set -u` an index past the table aborts
    // the expansion with bash's own message, and a negative one would count from the end.
    let _ = writeln!(s, "task=\"$SLURM_ARRAY_TASK_ID\"");
    let _ = writeln!(
        s,
        "if ! [[ \"$task\" =~ ^[0-9]+$ ]] || (( 10#$task >= ${{#TRIALS[@]}} )); then"
    );
    let _ = writeln!(
        s,
        "  echo \"no trial $task in {}: its array indices are 0-$(( ${{#TRIALS[@]}} - 1 ))\" >&2",
        shell_double_quoted(&script.display().to_string())
    );
    let _ = writeln!(s, "  exit 1");
    let _ = writeln!(s, "fi");
    let _ = writeln!(
        s,
        "read -r problem objective agent trial seed <<< \"${{TRIALS[10#$task]}}\""
    );
    let _ = writeln!(s, "dir=\"$OUT/$problem/$objective/$agent/trial-$trial\"");
    let _ = writeln!(
        s,
        "if [[ -f \"$dir/summary.json\" ]]; then echo \"$dir: done already\"; exit 0; fi"
    );
    let _ = writeln!(s, "rm -rf \"$dir\" && mkdir -p \"$dir\"");
    let _ = writeln!(
        s,
        "\"$LEARNER\" train --serial --problem \"$problem\" --agent \"$agent\" \
         --objective \"$objective\" \\"
    );
    let _ = writeln!(
        s,
        "  --steps \"$STEPS\" --seed \"$seed\" --out \"$dir\" ${{CONFIG[@]+\"${{CONFIG[@]}}\"}} \
         > \"$dir/train.log\" 2>&1"
    );
    s
}

/// Writes the Slurm script (executable) and creates the directory its task logs go to.
pub fn write_slurm_script(
    plan: &SweepPlan,
    exe: &Path,
    opts: &SlurmOptions,
    path: &Path,
) -> Result<(), SweepError> {
    plan.validate()?;
    let logs = plan.out.join("slurm");
    std::fs::create_dir_all(&logs).map_err(io(&logs))?;
    std::fs::write(path, slurm_script(plan, exe, opts, path)).map_err(io(path))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).map_err(io(path))?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Gathering and summary tables.

/// A trial directory found under a sweep's output.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialRecord {
    pub problem: String,
    pub objective: String,
    pub agent: String,
    pub index: usize,
    pub dir: PathBuf,
    /// `None`: not finished (running, failed or killed).
    pub summary: Option<Summary>,
    /// NH of the trial's in-band front (`front.csv`), and of the optimiser's.
    pub nh: Option<f64>,
    pub optimum_nh: Option<f64>,
    /// [`steps_to_convergence`] of its `metrics.csv` (finished single-objective trials).
    pub steps_to_convergence: Option<u64>,
}

/// The step of the first evaluation from which every later one has all its configurations
/// in band and the trained objective's value within 2 % of the final one: what a machine
/// pays in steps before the policy has settled. `rows` are `(step, in-band fraction,
/// value)` in order; `None` when the final evaluation is not in band.
pub fn steps_to_convergence(rows: &[(u64, f64, f64)]) -> Option<u64> {
    let &(_, _, last) = rows.last()?;
    let settled = |&(_, in_band, value): &(u64, f64, f64)| {
        in_band >= 1.0 && (value - last).abs() <= 0.02 * last.abs()
    };
    let settled_tail = rows.iter().rev().take_while(|r| settled(r)).count();
    (settled_tail > 0).then(|| rows[rows.len() - settled_tail].0)
}

/// `metrics.csv`'s rows as [`steps_to_convergence`] reads them, for the objectives with one
/// value (heat, trip; the multi objective's cost is minus the reward).
fn convergence_rows(objective: &str, metrics: &Metrics) -> Option<Vec<(u64, f64, f64)>> {
    let (column, sign) = match objective {
        "heat" => ("heat", 1.0),
        "trip" => ("trip", 1.0),
        "multi" => ("reward", -1.0),
        _ => return None,
    };
    let steps = metrics.column("step")?;
    let in_band = metrics.column("in_band")?;
    let values = metrics.column(column)?;
    Some(
        steps
            .iter()
            .zip(&in_band)
            .zip(&values)
            .map(|((&step, &b), &v)| (step as u64, b, sign * v))
            .collect(),
    )
}

fn subdirs(dir: &Path) -> Result<Vec<(String, PathBuf)>, SweepError> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let entry = entry.map_err(io(dir))?;
        let path = entry.path();
        if path.is_dir()
            && let Some(name) = path.file_name().and_then(|n| n.to_str())
        {
            out.push((name.to_string(), path));
        }
    }
    out.sort();
    Ok(out)
}

impl TrialRecord {
    /// Reads one trial directory (`…/<problem>/<objective>/<agent>/trial-<k>`).
    pub fn load(
        problem: &str,
        objective: &str,
        agent: &str,
        index: usize,
        dir: &Path,
    ) -> Result<Self, SweepError> {
        let summary_path = dir.join("summary.json");
        let summary = if summary_path.is_file() {
            Some(read_summary(&summary_path)?)
        } else {
            None
        };
        let nh_of = |name: &str| -> Result<Option<f64>, SweepError> {
            let p = dir.join(name);
            if summary.is_none() || !p.is_file() {
                return Ok(None);
            }
            Ok(front_nh(problem, &read_points_csv(&p)?))
        };
        let metrics = dir.join("metrics.csv");
        let steps_to_convergence = if summary.is_some() && metrics.is_file() {
            convergence_rows(objective, &Metrics::read(&metrics)?)
                .and_then(|rows| steps_to_convergence(&rows))
        } else {
            None
        };
        Ok(Self {
            problem: problem.to_string(),
            objective: objective.to_string(),
            agent: agent.to_string(),
            index,
            dir: dir.to_path_buf(),
            nh: nh_of("front.csv")?,
            optimum_nh: nh_of("optimum_front.csv")?,
            steps_to_convergence,
            summary,
        })
    }
}

/// Every `OUT/<problem>/<objective>/<agent>/trial-<k>` directory under `out`.
pub fn gather(out: &Path) -> Result<Vec<TrialRecord>, SweepError> {
    let mut records = Vec::new();
    for (problem, p_dir) in subdirs(out)? {
        for (objective, o_dir) in subdirs(&p_dir)? {
            for (agent, a_dir) in subdirs(&o_dir)? {
                for (name, t_dir) in subdirs(&a_dir)? {
                    let Some(index) = name
                        .strip_prefix("trial-")
                        .and_then(|k| k.parse::<usize>().ok())
                    else {
                        continue;
                    };
                    records.push(TrialRecord::load(
                        &problem, &objective, &agent, index, &t_dir,
                    )?);
                }
            }
        }
    }
    records.sort_by_key(order_key);
    Ok(records)
}

/// Rank of a name in a preferred order (unknown names last, alphabetically).
fn rank(name: &str, order: &[&str]) -> (usize, String) {
    (
        order.iter().position(|&o| o == name).unwrap_or(order.len()),
        name.to_string(),
    )
}

fn problem_rank(p: &str) -> (usize, String) {
    let names: Vec<&str> = PROBLEMS
        .iter()
        .map(|p| p.name)
        .chain(["pendulum"])
        .collect();
    rank(p, &names)
}

/// Paper order of the objectives (its tables: heat, multi, trip), then the Pareto runs.
const OBJECTIVE_ORDER: &[&str] = &["heat", "multi", "trip", "pareto", "reward"];
const AGENT_ORDER: &[&str] = &["td3", "lc-td3", "sparse-lc-td3"];

type OrderKey = ((usize, String), (usize, String), (usize, String), usize);

fn order_key(r: &TrialRecord) -> OrderKey {
    (
        problem_rank(&r.problem),
        rank(&r.objective, OBJECTIVE_ORDER),
        rank(&r.agent, AGENT_ORDER),
        r.index,
    )
}

/// The paper's spelling of an agent's name.
pub fn agent_label(name: &str) -> String {
    match name {
        "td3" => "TD3".into(),
        "lc-td3" => "LC-TD3".into(),
        "sparse-lc-td3" => "Sparse-LC-TD3".into(),
        other => other.to_string(),
    }
}

/// Mean and sample standard deviation (n − 1; NaN for fewer than two values) of the finite
/// values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stat {
    pub n: usize,
    pub mean: f64,
    pub std: f64,
}

impl Stat {
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        let v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
        let n = v.len();
        if n == 0 {
            return Self {
                n,
                mean: f64::NAN,
                std: f64::NAN,
            };
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            f64::NAN
        };
        Self { n, mean, std }
    }
}

/// One row of the tables: a problem, objective and agent over its trials.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupRow {
    pub problem: String,
    pub objective: String,
    pub agent: String,
    /// Finished trials, and directories without a summary.
    pub finished: usize,
    pub unfinished: usize,
    pub heat: Stat,
    pub trip: Stat,
    /// Share of finished trials that converged, %.
    pub converged_pct: f64,
    /// Gap of the trained objective to the reference optimum, %.
    pub gap: Stat,
    pub nh: Stat,
    /// [`steps_to_convergence`] of the trials that have one.
    pub steps_to_convergence: Stat,
}

/// The reference optimiser's numbers for a problem, as the trials recorded them.
#[derive(Debug, Clone, PartialEq)]
pub struct ProblemInfo {
    pub name: String,
    pub optimum: Option<OptimumSummary>,
    pub optimum_nh: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct SweepSummary {
    pub problems: Vec<ProblemInfo>,
    pub rows: Vec<GroupRow>,
    /// Trials without a summary: name and directory (its `train.log` says why).
    pub unfinished: Vec<(String, PathBuf)>,
}

impl SweepSummary {
    pub fn from_records(records: &[TrialRecord]) -> Self {
        let mut groups: BTreeMap<OrderKey, Vec<&TrialRecord>> = BTreeMap::new();
        for r in records {
            let mut key = order_key(r);
            key.3 = 0;
            groups.entry(key).or_default().push(r);
        }
        let mut summary = Self::default();
        for trials in groups.values() {
            let first = trials[0];
            let done: Vec<&Summary> = trials.iter().filter_map(|t| t.summary.as_ref()).collect();
            let finished = done.len();
            summary.rows.push(GroupRow {
                problem: first.problem.clone(),
                objective: first.objective.clone(),
                agent: first.agent.clone(),
                finished,
                unfinished: trials.len() - finished,
                heat: Stat::of(done.iter().filter_map(|s| finite(s.final_eval.heat))),
                trip: Stat::of(done.iter().filter_map(|s| finite(s.final_eval.trip))),
                converged_pct: if finished == 0 {
                    f64::NAN
                } else {
                    100.0 * done.iter().filter(|s| s.converged).count() as f64 / finished as f64
                },
                gap: Stat::of(done.iter().filter_map(|s| s.gap_pct)),
                nh: Stat::of(trials.iter().filter_map(|t| t.nh)),
                steps_to_convergence: Stat::of(
                    trials
                        .iter()
                        .filter_map(|t| t.steps_to_convergence.map(|n| n as f64)),
                ),
            });
            for t in trials.iter().filter(|t| t.summary.is_none()) {
                summary.unfinished.push((
                    format!(
                        "{}/{}/{}/trial-{}",
                        t.problem, t.objective, t.agent, t.index
                    ),
                    t.dir.clone(),
                ));
            }
            if !summary.problems.iter().any(|p| p.name == first.problem) {
                summary.problems.push(ProblemInfo {
                    name: first.problem.clone(),
                    optimum: None,
                    optimum_nh: None,
                });
            }
        }
        for p in &mut summary.problems {
            let of_problem = || records.iter().filter(|r| r.problem == p.name);
            p.optimum = of_problem().find_map(|r| r.summary.as_ref()?.optimum.clone());
            p.optimum_nh = of_problem().find_map(|r| r.optimum_nh);
        }
        summary
    }

    /// Gathers `out`'s trial directories.
    pub fn gather(out: &Path) -> Result<Self, SweepError> {
        Ok(Self::from_records(&gather(out)?))
    }

    pub fn to_markdown(&self) -> String {
        let mut s = String::from("# Sweep summary\n\n");
        s.push_str(
            "Mean (standard deviation) over each row's finished trials. Heat and trip: the \
             final evaluation's means over its start states. Convergence: the share of \
             finished trials whose evaluation configurations all lie in the energy band. Gap: \
             the trained objective's distance to the reference optimiser's, %. Steps to \
             convergence: the first evaluation from which every later one has all its \
             configurations in band and the objective within 2 % of its final value. NH: \
             normalised hypervolume of the in-band Pareto front (Pareto runs).\n",
        );
        for p in &self.problems {
            let _ = write!(s, "\n## {}\n\n", p.name);
            if let Some(line) = optimum_line(p) {
                let _ = writeln!(s, "{line}\n");
            }
            let _ = writeln!(s, "| {} |", TABLE_HEADER.join(" | "));
            let _ = writeln!(s, "|{}", "---|".repeat(TABLE_HEADER.len()));
            for r in self.rows.iter().filter(|r| r.problem == p.name) {
                let c = row_cells(r);
                let _ = writeln!(s, "| {} |", c.join(" | "));
            }
        }
        if !self.unfinished.is_empty() {
            s.push_str("\n## Unfinished trials\n\n");
            for (name, dir) in &self.unfinished {
                let _ = writeln!(s, "- {name}: see {}", dir.join("train.log").display());
            }
        }
        s
    }

    pub const CSV_HEADER: &'static str = "problem,objective,agent,finished,unfinished,heat_mean,heat_std,trip_mean,trip_std,converged_pct,gap_mean_pct,gap_std_pct,nh_mean,nh_std,steps_to_convergence_mean,steps_to_convergence_std,optimum_min_heat,optimum_min_trip,optimum_nh";

    pub fn to_csv(&self) -> String {
        let f = |x: f64| {
            if x.is_finite() {
                format!("{x}")
            } else {
                String::new()
            }
        };
        let mut s = format!("{}\n", Self::CSV_HEADER);
        for r in &self.rows {
            let p = self.problems.iter().find(|p| p.name == r.problem);
            let opt = p.and_then(|p| p.optimum.as_ref());
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                r.problem,
                r.objective,
                r.agent,
                r.finished,
                r.unfinished,
                f(r.heat.mean),
                f(r.heat.std),
                f(r.trip.mean),
                f(r.trip.std),
                f(r.converged_pct),
                f(r.gap.mean),
                f(r.gap.std),
                f(r.nh.mean),
                f(r.nh.std),
                f(r.steps_to_convergence.mean),
                f(r.steps_to_convergence.std),
                f(opt.map_or(f64::NAN, |o| o.min_heat)),
                f(opt.map_or(f64::NAN, |o| o.min_trip)),
                f(p.and_then(|p| p.optimum_nh).unwrap_or(f64::NAN)),
            );
        }
        s
    }

    /// Writes `summary.md` and `summary.csv` into `dir`; returns their paths.
    pub fn write(&self, dir: &Path) -> Result<[PathBuf; 2], SweepError> {
        let md = dir.join("summary.md");
        std::fs::write(&md, self.to_markdown()).map_err(io(&md))?;
        let csv = dir.join("summary.csv");
        std::fs::write(&csv, self.to_csv()).map_err(io(&csv))?;
        Ok([md, csv])
    }
}

/// `21.18 (0.04)`: the mean to `significant` digits, the std to the same decimals.
pub fn mean_std_text(s: &Stat, significant: i32) -> String {
    if s.n == 0 || !s.mean.is_finite() {
        return "–".into();
    }
    let magnitude = if s.mean == 0.0 {
        0
    } else {
        s.mean.abs().log10().floor() as i32
    };
    let decimals = (significant - 1 - magnitude).clamp(0, 8) as usize;
    if s.std.is_finite() {
        format!("{:.decimals$} ({:.decimals$})", s.mean, s.std)
    } else {
        format!("{:.decimals$}", s.mean)
    }
}

fn two_decimals(s: &Stat) -> String {
    match (s.n, s.std.is_finite()) {
        (0, _) => "–".into(),
        (_, true) => format!("{:.2} ({:.2})", s.mean, s.std),
        (_, false) => format!("{:.2}", s.mean),
    }
}

/// The summary tables' columns (Markdown and HTML share them), in [`row_cells`]' order.
pub const TABLE_HEADER: [&str; 9] = [
    "Objective",
    "Agent",
    "Heat (W)",
    "Trip (/h)",
    "Convergence",
    "Gap to optimum (%)",
    "Steps to convergence",
    "NH",
    "Trials",
];

/// A row's table cells (Markdown and HTML share them).
pub fn row_cells(r: &GroupRow) -> Vec<String> {
    let trials = if r.unfinished == 0 {
        r.finished.to_string()
    } else {
        format!("{} ({} unfinished)", r.finished, r.unfinished)
    };
    vec![
        r.objective.clone(),
        agent_label(&r.agent),
        mean_std_text(&r.heat, 4),
        mean_std_text(&r.trip, 3),
        if r.converged_pct.is_finite() {
            format!("{:.0} %", r.converged_pct)
        } else {
            "–".into()
        },
        // Gaps and NH are percentages: two decimals read better than significant digits.
        two_decimals(&r.gap),
        mean_std_text(&r.steps_to_convergence, 2),
        two_decimals(&r.nh),
        trials,
    ]
}

/// The reference optimiser's line under a problem's heading.
pub fn optimum_line(p: &ProblemInfo) -> Option<String> {
    let o = p.optimum.as_ref();
    let mut parts = Vec::new();
    if let Some(o) = o {
        parts.push(format!(
            "minimum heat {:.2} W (trip {:.4} /h there); minimum trip {:.4} /h (heat {:.2} W \
             there); multi objective {:.2} W, {:.4} /h",
            o.min_heat,
            o.trip_at_min_heat,
            o.min_trip,
            o.heat_at_min_trip,
            o.multi_heat,
            o.multi_trip
        ));
    }
    if let Some(nh) = p.optimum_nh {
        parts.push(format!("its front's NH {nh:.2}"));
    }
    (!parts.is_empty()).then(|| format!("Reference optimiser: {}.", parts.join("; ")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(out: &Path) -> SweepPlan {
        SweepPlan {
            problems: vec!["8d".into(), "16d".into()],
            objectives: vec!["heat".into(), "pareto".into()],
            agents: vec![AgentKind::Td3, AgentKind::SparseLcTd3],
            trials: 3,
            steps: 600,
            seed_base: 10,
            config: None,
            out: out.to_path_buf(),
        }
    }

    #[test]
    fn trials_cover_the_product_with_paired_seeds() {
        let p = plan(Path::new("/sweep"));
        let trials = p.trials();
        assert_eq!(trials.len(), 2 * 2 * 2 * 3);
        let names: std::collections::HashSet<String> = trials.iter().map(Trial::name).collect();
        assert_eq!(
            names.len(),
            trials.len(),
            "every trial has its own directory"
        );
        for t in &trials {
            assert_eq!(t.seed, 10 + t.index as u64);
            assert_eq!(t.dir, Path::new("/sweep").join(t.name()));
        }
        let args: Vec<String> = p
            .train_args(&trials[4])
            .iter()
            .map(|a| a.to_string_lossy().into_owned())
            .collect();
        let pos = |flag: &str| args.iter().position(|a| a == flag).unwrap();
        assert_eq!(args[0], "train");
        assert_eq!(args[pos("--seed") + 1], trials[4].seed.to_string());
        assert_eq!(args[pos("--agent") + 1], trials[4].agent.name());
        assert_eq!(args[pos("--out") + 1], trials[4].dir.display().to_string());
    }

    #[test]
    fn trials_run_side_by_side_get_one_thread_each() {
        let p = plan(Path::new("/sweep"));
        let t = &p.trials()[0];
        let strings = |jobs| -> Vec<String> {
            p.trial_args(t, jobs)
                .iter()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        let base: Vec<String> = p
            .train_args(t)
            .iter()
            .map(|a| a.to_string_lossy().into_owned())
            .collect();
        // One at a time: the trial's own setting (config file or default) stands.
        assert_eq!(strings(1), base);
        // Several at once: `--threads 1`, after any --config so that it overrides the file.
        let two = strings(2);
        assert_eq!(two[..base.len()], base[..]);
        assert_eq!(two[base.len()..], ["--threads", "1"]);
    }

    #[test]
    fn plans_with_unknown_or_mismatched_names_are_refused() {
        let mut p = plan(Path::new("/sweep"));
        p.objectives.push("heatt".into());
        assert!(p.validate().unwrap_err().to_string().contains("heatt"));
        let mut p = plan(Path::new("/sweep"));
        p.problems.push("pendulum".into());
        assert!(p.validate().is_err(), "pendulum has no heat objective");
        let mut p = plan(Path::new("/sweep"));
        p.problems.push("9d".into());
        assert!(p.validate().unwrap_err().to_string().contains("9d"));
        let mut p = plan(Path::new("/sweep"));
        p.trials = 0;
        assert!(p.validate().is_err());
        assert!(plan(Path::new("/sweep")).validate().is_ok());
    }

    #[test]
    fn slurm_script_lists_every_trial_once_in_plan_order() {
        let p = plan(Path::new("/sweep"));
        let script = slurm_script(
            &p,
            Path::new("/bin/learner"),
            &SlurmOptions {
                max_running: Some(4),
                time: Some("01:00:00".into()),
            },
            Path::new("/jobs/sweep.sbatch"),
        );
        let trials = p.trials();
        assert!(script.contains(&format!("#SBATCH --array=0-{}%4", trials.len() - 1)));
        assert!(script.contains("#SBATCH --time=01:00:00"));
        // The table's line i is trial i, so SLURM_ARRAY_TASK_ID = i runs plan.trials()[i].
        let start = script.find("TRIALS=(\n").unwrap() + "TRIALS=(\n".len();
        let end = start + script[start..].find(")\n").unwrap();
        let lines: Vec<&str> = script[start..end].lines().collect();
        assert_eq!(lines.len(), trials.len());
        for (line, t) in lines.iter().zip(&trials) {
            let fields: Vec<&str> = line.trim().trim_matches('"').split(' ').collect();
            assert_eq!(
                fields,
                [
                    t.problem.as_str(),
                    t.objective.as_str(),
                    t.agent.name(),
                    &t.index.to_string(),
                    &t.seed.to_string()
                ]
            );
        }
        // Every #SBATCH line precedes the first command (Slurm stops reading them there).
        let first_command = script.find("set -euo").unwrap();
        assert!(script.rfind("#SBATCH").unwrap() < first_command);
    }

    /// The script of [`plan`] written to `dir/sweep "1".sbatch` (a path needing quotes), run
    /// as array task `task` with `echo` for the learner: (exit code, stdout, stderr).
    #[cfg(unix)]
    fn run_slurm_task(dir: &Path, task: &str) -> (Option<i32>, String, String, PathBuf) {
        let p = plan(&dir.join("out"));
        let script = dir.join("sweep \"1\".sbatch");
        write_slurm_script(
            &p,
            Path::new("/bin/echo"),
            &SlurmOptions::default(),
            &script,
        )
        .unwrap();
        let o = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", task)
            .env("LEARNER", "/bin/echo")
            .output()
            .unwrap();
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        (o.status.code(), text(&o.stdout), text(&o.stderr), script)
    }

    #[cfg(unix)]
    #[test]
    fn slurm_task_past_the_table_is_refused_with_the_scripts_path() {
        let dir = tempfile::tempdir().unwrap();
        let n = plan(Path::new("/sweep")).trials().len();
        for task in [n.to_string(), "-1".into(), "x".into()] {
            let (code, _, err, script) = run_slurm_task(dir.path(), &task);
            assert_eq!(code, Some(1), "task {task}: {err}");
            let wanted = format!(
                "no trial {task} in {}: its array indices are 0-{}",
                script.display(),
                n - 1
            );
            assert!(err.contains(&wanted), "task {task}: {err}");
        }
        // Nothing was run for them.
        assert!(!dir.path().join("out/8d").exists());
        // The last index is still in the table: its trial runs (echo stands in for learner).
        let (code, _, err, _) = run_slurm_task(dir.path(), &(n - 1).to_string());
        assert_eq!(code, Some(0), "{err}");
        let last = &plan(&dir.path().join("out")).trials()[n - 1];
        let args = std::fs::read_to_string(last.dir.join("train.log")).unwrap();
        assert!(
            args.contains(&format!(
                "--seed {} --out {}",
                last.seed,
                last.dir.display()
            )),
            "{args}"
        );
    }

    #[test]
    fn slurm_script_names_the_file_to_submit() {
        let dir = tempfile::tempdir().unwrap();
        let script = dir.path().join("north.sbatch");
        let p = plan(&dir.path().join("out"));
        write_slurm_script(
            &p,
            Path::new("/bin/learner"),
            &SlurmOptions::default(),
            &script,
        )
        .unwrap();
        let text = std::fs::read_to_string(&script).unwrap();
        assert!(!text.contains("{this file}"), "{text}");
        assert!(
            text.contains(&format!("# Submit with `sbatch {}`", script.display())),
            "{text}"
        );
    }

    #[test]
    fn steps_to_convergence_is_the_start_of_the_settled_tail() {
        // In band from 2000 on, but 3000's value is 5 % off the final 100: settled from 4000.
        let rows = [
            (1000, 0.9, 130.0),
            (2000, 1.0, 110.0),
            (3000, 1.0, 105.0),
            (4000, 1.0, 101.5),
            (5000, 1.0, 99.0),
            (6000, 1.0, 100.0),
        ];
        assert_eq!(steps_to_convergence(&rows), Some(4000));
        // A late evaluation out of band resets it.
        let mut late = rows;
        late[4].1 = 31.0 / 32.0;
        assert_eq!(steps_to_convergence(&late), Some(6000));
        // Not in band at the end: never converged.
        late[5].1 = 0.5;
        assert_eq!(steps_to_convergence(&late), None);
        assert_eq!(steps_to_convergence(&[]), None);
    }

    #[test]
    fn stats_and_cells_follow_the_papers_format() {
        let s = Stat::of([21.0, 21.2, f64::NAN, 21.4]);
        assert_eq!(s.n, 3);
        assert!((s.mean - 21.2).abs() < 1e-12);
        assert!((s.std - 0.2).abs() < 1e-12, "sample std");
        assert_eq!(mean_std_text(&s, 4), "21.20 (0.20)");
        let t = Stat::of([0.041, 0.043]);
        assert_eq!(mean_std_text(&t, 3), "0.0420 (0.0014)");
        assert_eq!(mean_std_text(&Stat::of([2429.4]), 4), "2429");
        assert_eq!(mean_std_text(&Stat::of([]), 4), "–");
    }

    #[test]
    fn shell_quoting_survives_quotes() {
        assert_eq!(shell_quote("a'b"), r"'a'\''b'");
    }
}
