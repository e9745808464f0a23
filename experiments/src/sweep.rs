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

use std::collections::VecDeque;
use std::ffi::OsString;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use lcrl_physics::registry::Choice;

use crate::report::data::read_summary;
use lcrl_agents::config::AgentKind;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::summary::*;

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
