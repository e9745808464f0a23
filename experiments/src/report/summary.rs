//! A sweep's trials gathered and summarised: [`gather`] finds the trial directories under a
//! sweep's output (`<problem>/<objective>/<agent>/trial-<k>/`) and reads what each holds,
//! [`SweepSummary`] groups them into the tables of `summary.md` and `summary.csv` (mean and
//! spread of heat and trip, convergence rate, gap to the optimum, NH, steps to convergence).
//! `learner sweep` writes them when its trials end, `learner summarize` on demand, and
//! `learner report` draws its figures from them.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use lcrl_physics::PROBLEMS;

use super::ReportError;
use super::data::{Metrics, front_nh, read_points_csv, read_summary};
use lcrl_training::metrics::finite;
use lcrl_training::run::{OptimumSummary, Summary};

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |error| ReportError::Io {
        path: path.to_path_buf(),
        error,
    }
}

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

fn subdirs(dir: &Path) -> Result<Vec<(String, PathBuf)>, ReportError> {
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
    ) -> Result<Self, ReportError> {
        let summary_path = dir.join("summary.json");
        let summary = if summary_path.is_file() {
            Some(read_summary(&summary_path)?)
        } else {
            None
        };
        let nh_of = |name: &str| -> Result<Option<f64>, ReportError> {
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

impl TrialRecord {
    /// One line of what a finished trial reached, as `learner sweep` prints it when the
    /// trial ends: its gap to the optimum (or NH for a Pareto run), whether it ended in
    /// band, and its steps to convergence. `None` for a trial that did not finish.
    pub fn result_line(&self) -> Option<String> {
        let s = self.summary.as_ref()?;
        let mut line = String::new();
        match (self.nh, self.optimum_nh, s.gap_pct) {
            (Some(nh), optimum, _) => {
                let _ = write!(line, "NH {nh:.2}");
                if let Some(o) = optimum {
                    let _ = write!(line, " of the optimum's {o:.2}");
                }
            }
            (None, _, Some(gap)) => {
                let _ = write!(line, "{gap:.2} % above the optimum's {}", s.objective);
            }
            (None, _, None) => {
                let _ = write!(line, "reward {:.4}", s.final_eval.reward);
            }
        }
        let in_band = s.final_eval.in_band;
        if in_band.is_finite() {
            let _ = write!(
                line,
                ", {}",
                if s.converged {
                    "in band".to_string()
                } else {
                    format!("{:.0} % in band", 100.0 * in_band)
                }
            );
        }
        match self.steps_to_convergence {
            Some(steps) => {
                let _ = write!(line, ", converged at step {steps}");
            }
            None if self.nh.is_none() && s.gap_pct.is_some() => line.push_str(", not converged"),
            None => {}
        }
        Some(line)
    }
}

/// Every `OUT/<problem>/<objective>/<agent>/trial-<k>` directory under `out`.
pub fn gather(out: &Path) -> Result<Vec<TrialRecord>, ReportError> {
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
    pub fn gather(out: &Path) -> Result<Self, ReportError> {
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
        let header: Vec<&str> = Self::CSV_HEADER.split(',').collect();
        let rows = self.rows.iter().map(|r| {
            let p = self.problems.iter().find(|p| p.name == r.problem);
            let opt = p.and_then(|p| p.optimum.as_ref());
            [
                r.problem.clone(),
                r.objective.clone(),
                r.agent.clone(),
                r.finished.to_string(),
                r.unfinished.to_string(),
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
            ]
        });
        lcrl_training::metrics::csv_text(&header, rows)
    }

    /// Writes `summary.md` and `summary.csv` into `dir`; returns their paths.
    pub fn write(&self, dir: &Path) -> Result<[PathBuf; 2], ReportError> {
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
