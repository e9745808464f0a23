//! `learner report RUN_OR_SWEEP_DIR`: figures (PNG and SVG) and an `index.html` with the
//! tables, for one run directory or a whole sweep (`sweep.rs`'s layout).
//!
//! Per problem and objective: training curves (reward, heat, trip, energy with the band
//! shaded, in-band fraction, NH where logged; mean ± std over trials), the surrogate's error
//! over training, the local-accuracy study ([`local_accuracy`]) and, for Sparse-LC-TD3, its
//! learned coefficients against the exact energy model; per problem, the Pareto fronts of
//! the agents against the optimiser's when the runs wrote `front.csv`.

pub mod checkpoint;
pub mod data;
pub mod figures;
pub mod html;
pub mod local_accuracy;
pub mod summary;

use std::path::{Path, PathBuf};

use data::RunData;
use figures::AgentRuns;
use html::Block;
use local_accuracy::{LocalAccuracy, LocalAccuracyOptions};

use crate::plots::{Figure, PlotError, RenderOptions};
use lcrl_training::metrics::finite;
use summary::{SweepSummary, TrialRecord, agent_label, gather};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    // Not `source`: the message already carries it, and anyhow would print it twice.
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Csv {
        path: PathBuf,
        line: u64,
        message: String,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error(transparent)]
    Checkpoint(#[from] lcrl_nn::PolicyFileError),
    #[error(transparent)]
    Registry(#[from] lcrl_physics::registry::RegistryError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("local-accuracy study: {0}")]
    Study(String),
    #[error("local-accuracy study not applicable: {0}")]
    NotApplicable(String),
    #[error(
        "{0} is neither a run directory (config.toml, metrics.csv or summary.json) nor a sweep \
         (<problem>/<objective>/<agent>/trial-<k>/ directories)"
    )]
    NotARunOrSweep(PathBuf),
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Where the report goes (default `<source>/report`).
    pub out: Option<PathBuf>,
    /// `None` skips the local-accuracy study.
    pub local_accuracy: Option<LocalAccuracyOptions>,
    /// Figure width and PNG resolution.
    pub render: RenderOptions,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self {
            out: None,
            local_accuracy: Some(LocalAccuracyOptions::default()),
            render: RenderOptions::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReportOutput {
    pub dir: PathBuf,
    pub index: PathBuf,
    /// Every figure and table file written.
    pub files: Vec<PathBuf>,
    /// What was left out and why (e.g. a study that does not apply).
    pub notes: Vec<String>,
}

/// One run of the report, with where it sits in a sweep.
struct Entry {
    problem: String,
    objective: String,
    agent: String,
    index: usize,
    run: RunData,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |error| ReportError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// Names as they go into file names.
fn stem(parts: &[&str]) -> String {
    parts
        .iter()
        .map(|p| {
            p.chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect::<String>()
        })
        .collect::<Vec<_>>()
        .join("-")
}

/// Makes the report of a run or sweep directory.
pub fn write_report(source: &Path, opts: &ReportOptions) -> Result<ReportOutput, ReportError> {
    if !source.is_dir() {
        return Err(ReportError::NotARunOrSweep(source.to_path_buf()));
    }
    opts.render.validate()?;
    let out = opts.out.clone().unwrap_or_else(|| source.join("report"));
    let mut notes = Vec::new();
    let (entries, records, title) = if RunData::is_run_dir(source) {
        let run = RunData::load(source)?;
        let problem = run.problem().unwrap_or("unknown").to_string();
        let agent = run.agent().unwrap_or_else(|| "unknown".into());
        let objective = run
            .summary
            .as_ref()
            .map(|s| s.objective.clone())
            .or(run
                .config
                .as_ref()
                .map(|c| lcrl_training::config::objective_name(c.objective).to_string()))
            .unwrap_or_else(|| "unknown".into());
        let record = TrialRecord::load(&problem, &objective, &agent, 0, source)?;
        let title = format!(
            "lcrl run: {} on {problem}, {objective} objective",
            agent_label(&agent)
        );
        let entry = Entry {
            problem,
            objective,
            agent,
            index: 0,
            run,
        };
        (vec![entry], vec![record], title)
    } else {
        let records = gather(source)?;
        if records.is_empty() {
            return Err(ReportError::NotARunOrSweep(source.to_path_buf()));
        }
        let mut entries = Vec::new();
        for r in records.iter().filter(|r| r.summary.is_some()) {
            // One unreadable trial should not cost the whole sweep its report.
            match RunData::load(&r.dir) {
                Ok(run) => entries.push(Entry {
                    problem: r.problem.clone(),
                    objective: r.objective.clone(),
                    agent: r.agent.clone(),
                    index: r.index,
                    run,
                }),
                Err(e) => notes.push(format!("{} left out of the figures: {e}", r.dir.display())),
            }
        }
        (entries, records, "lcrl sweep report".to_string())
    };
    std::fs::create_dir_all(&out).map_err(io(&out))?;

    let summary = SweepSummary::from_records(&records);
    let mut blocks = html::summary_blocks(&summary);
    let mut files = Vec::new();
    if let [only] = entries.as_slice() {
        blocks.extend(run_details(only));
    }

    // Cells (problem, objective) in the records' order, which is the tables' order.
    let mut cells: Vec<(String, String)> = Vec::new();
    for e in &entries {
        let key = (e.problem.clone(), e.objective.clone());
        if !cells.contains(&key) {
            cells.push(key);
        }
    }
    let mut problems_done: Vec<String> = Vec::new();
    for (k, (problem, objective)) in cells.iter().enumerate() {
        let in_cell: Vec<&Entry> = entries
            .iter()
            .filter(|e| &e.problem == problem && &e.objective == objective)
            .collect();
        let mut agents: Vec<AgentRuns<'_>> = Vec::new();
        for e in &in_cell {
            match agents.iter_mut().find(|a| a.agent == e.agent) {
                Some(a) => a.runs.push(&e.run),
                None => agents.push(AgentRuns {
                    agent: e.agent.clone(),
                    runs: vec![&e.run],
                }),
            }
        }
        blocks.push(Block::Heading(format!("{problem}, {objective} objective")));
        let mut figure =
            |fig: Option<Figure>, name: &str, caption: String| -> Result<(), ReportError> {
                if let Some(fig) = fig {
                    let s = stem(&[name, problem, objective]);
                    files.extend(fig.write(&out, &s, &opts.render)?);
                    blocks.push(Block::Figure {
                        stem: s,
                        caption: format!("{}. {caption}", fig.title),
                    });
                }
                Ok(())
            };
        figure(
            figures::training_curves(problem, objective, &agents),
            "curves",
            "The deterministic policy's evaluations over training (mean ± std over trials; \
             dashed: the reference optimum's heat and trip, or the optimiser's NH; shaded: the \
             energy band)"
                .into(),
        )?;
        figure(
            figures::surrogate_error(problem, objective, &agents),
            "surrogate-error",
            "Relative error |Ô − E| / |E| of the surrogate on the evaluation configurations \
             over training"
                .into(),
        )?;
        figure(
            figures::coefficients(problem, objective, &agents),
            "coefficients",
            "Sparse-LC-TD3's learned energy coefficients against the simulator's exact ones \
             (top: learned against exact, spurious terms at exact = 0; bottom: by term, a0, a1, \
             … then spurious terms)"
                .into(),
        )?;

        if let Some(la) = &opts.local_accuracy {
            let mut studies: Vec<(String, Vec<LocalAccuracy>)> = Vec::new();
            let mut rows: Vec<Vec<String>> = Vec::new();
            let mut skipped: Option<String> = None;
            for e in &in_cell {
                let (Some(cfg), Some(ckpt)) = (&e.run.config, &e.run.checkpoint) else {
                    skipped.get_or_insert_with(|| "no config.toml or checkpoint".into());
                    continue;
                };
                match local_accuracy::local_accuracy(cfg, ckpt, la) {
                    Ok(study) => {
                        for record in study.records() {
                            let mut row = vec![e.agent.clone(), e.index.to_string()];
                            row.extend(record);
                            rows.push(row);
                        }
                        match studies.iter_mut().find(|(a, _)| a == &e.agent) {
                            Some((_, v)) => v.push(study),
                            None => studies.push((e.agent.clone(), vec![study])),
                        }
                    }
                    Err(err) => {
                        skipped.get_or_insert_with(|| err.to_string());
                    }
                }
            }
            let csv_path = out.join(format!(
                "{}.csv",
                stem(&["local-accuracy", problem, objective])
            ));
            // No run has its checkpoint here (results/ keeps none), but an earlier report's
            // table does: redraw from that instead of dropping the figure.
            let mut redrawn = false;
            if studies.is_empty() && csv_path.is_file() {
                for (agent, _, study) in LocalAccuracy::read_report_csv(&csv_path)? {
                    match studies.iter_mut().find(|(a, _)| a == &agent) {
                        Some((_, v)) => v.push(study),
                        None => studies.push((agent, vec![study])),
                    }
                }
                redrawn = !studies.is_empty();
            }
            if let Some(why) = skipped.filter(|_| !redrawn) {
                notes.push(format!(
                    "{problem}, {objective}: local accuracy skipped for some runs: {why}"
                ));
            }
            if redrawn {
                notes.push(format!(
                    "{problem}, {objective}: local accuracy redrawn from {} (the runs have no \
                     checkpoint here)",
                    csv_path.display()
                ));
            }
            if !studies.is_empty() {
                let refs: Vec<(String, Vec<&LocalAccuracy>)> = studies
                    .iter()
                    .map(|(a, v)| (a.clone(), v.iter().collect()))
                    .collect();
                figure(
                    figures::local_accuracy(problem, objective, &refs),
                    "local-accuracy",
                    format!(
                        "Relative errors of the critic, |Q1 − R| / max(|R|, 1), and of the \
                         surrogate, |Ô − E| / |E|, for random actions at distance δ from the \
                         final configuration ({})",
                        if redrawn {
                            let n = studies
                                .first()
                                .and_then(|(_, v)| v.first())
                                .and_then(|s| s.points.first())
                                .map_or(0, |p| p.samples);
                            format!("{n} sampled actions per δ and trial; redrawn from the table")
                        } else {
                            format!("{} start states × {} actions per δ", la.states, la.samples)
                        }
                    ),
                )?;
                let path = csv_path;
                if !redrawn {
                    let header: Vec<&str> = ["agent", "trial"]
                        .into_iter()
                        .chain(LocalAccuracy::CSV_HEADER.split(','))
                        .collect();
                    let csv = lcrl_training::metrics::csv_text(&header, rows);
                    std::fs::write(&path, csv).map_err(io(&path))?;
                }
                blocks.push(Block::Link {
                    href: path
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                    text: "local-accuracy data (CSV)".into(),
                });
                files.push(path);
            }
        }
        for e in in_cell.iter().filter(|e| e.agent == "sparse-lc-td3") {
            if let Some(text) = &e.run.equation_text {
                // Relative to the source: the page names no path of this machine, so it
                // reads the same moved or published.
                let file = e.run.dir.join("equation.txt");
                let shown = file
                    .strip_prefix(source)
                    .unwrap_or(Path::new("equation.txt"));
                blocks.push(Block::Paragraph(format!(
                    "Sparse-LC-TD3 equation, trial {} ({}):",
                    e.index,
                    shown.display()
                )));
                blocks.push(Block::Pre(text.clone()));
                break;
            }
        }

        // After a problem's last cell: its Pareto fronts, over every objective that has them.
        let last_of_problem = cells[k + 1..].iter().all(|(p, _)| p != problem);
        if last_of_problem && !problems_done.contains(problem) {
            problems_done.push(problem.clone());
            let mut with_fronts: Vec<AgentRuns<'_>> = Vec::new();
            for e in entries
                .iter()
                .filter(|e| &e.problem == problem && e.run.front.is_some())
            {
                match with_fronts.iter_mut().find(|a| a.agent == e.agent) {
                    Some(a) => a.runs.push(&e.run),
                    None => with_fronts.push(AgentRuns {
                        agent: e.agent.clone(),
                        runs: vec![&e.run],
                    }),
                }
            }
            if let Some(fig) = figures::pareto_fronts(problem, &with_fronts) {
                let s = stem(&["pareto", problem]);
                files.extend(fig.write(&out, &s, &opts.render)?);
                blocks.push(Block::Heading(format!("{problem}: Pareto fronts")));
                blocks.push(Block::Figure {
                    stem: s,
                    caption: format!(
                        "{}. In-band configurations of the conditional policies over the \
                         preferences, their Pareto fronts (median-NH trial per agent), the \
                         reference optimiser's front and the box NH is measured in",
                        fig.title
                    ),
                });
            }
        }
    }
    if !notes.is_empty() {
        blocks.push(Block::Heading("Notes".into()));
        for n in &notes {
            blocks.push(Block::Paragraph(n.clone()));
        }
    }
    let index = out.join("index.html");
    // The source by its name alone, not its absolute path (see above).
    let source_name = source
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(std::path::PathBuf::from))
        .unwrap_or_else(|| source.to_path_buf());
    std::fs::write(&index, html::page(&title, &source_name, &blocks)).map_err(io(&index))?;
    Ok(ReportOutput {
        dir: out,
        index,
        files,
        notes,
    })
}

/// A single run's numbers beyond the summary table.
fn run_details(e: &Entry) -> Vec<Block> {
    let Some(s) = &e.run.summary else {
        return vec![Block::Paragraph(
            "The run has no summary.json yet (still running, or stopped early).".into(),
        )];
    };
    let f = |v: Option<f64>, digits: usize| v.map_or("–".into(), |v| format!("{v:.digits$}"));
    let e = &s.final_eval;
    let rows = vec![
        vec!["seed".into(), s.seed.to_string()],
        vec!["steps".into(), s.steps.to_string()],
        vec!["updates".into(), s.updates.to_string()],
        vec!["wall time (s)".into(), format!("{:.1}", s.wall_s)],
        vec!["final reward".into(), f(finite(e.reward), 4)],
        vec!["heat (W)".into(), f(finite(e.heat), 3)],
        vec!["trip (/h)".into(), f(finite(e.trip), 4)],
        vec!["energy (MeV)".into(), f(finite(e.energy), 3)],
        vec![
            "configurations in band".into(),
            finite(e.in_band).map_or("–".into(), |v| format!("{:.0} %", 100.0 * v)),
        ],
        vec!["converged".into(), s.converged.to_string()],
        vec!["gap to optimum (%)".into(), f(s.gap_pct, 2)],
        vec![
            "surrogate relative error".into(),
            f(finite(e.surrogate_error), 5),
        ],
    ];
    vec![
        Block::Heading("Run".into()),
        Block::Table {
            header: vec!["quantity".into(), "value".into()],
            rows,
        },
    ]
}
