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
    let sources = if RunData::is_run_dir(source) {
        Sources::run(source)?
    } else {
        Sources::sweep(source)?
    };
    std::fs::create_dir_all(&out).map_err(io(&out))?;

    let mut report = Report {
        out,
        render: &opts.render,
        blocks: html::summary_blocks(&SweepSummary::from_records(&sources.records)),
        files: Vec::new(),
        notes: sources.notes,
    };
    if let [only] = sources.entries.as_slice() {
        report.blocks.extend(run_details(only));
    }
    let cells = cells(&sources.entries);
    for (k, &(problem, objective)) in cells.iter().enumerate() {
        let cell = Cell {
            problem,
            objective,
            entries: sources
                .entries
                .iter()
                .filter(|e| e.problem == problem && e.objective == objective)
                .collect(),
        };
        report.cell_figures(&cell)?;
        if let Some(la) = &opts.local_accuracy {
            report.local_accuracy(&cell, la)?;
        }
        report.blocks.extend(equation_blocks(&cell, source));
        // After a problem's last cell: its Pareto fronts, over every objective that has them.
        if cells[k + 1..].iter().all(|&(p, _)| p != problem) {
            report.pareto_fronts(problem, &sources.entries)?;
        }
    }
    report.finish(source, &sources.title)
}

/// What a report is made from: the runs its figures draw, the trials its tables list, its
/// title, and notes on what was left out.
struct Sources {
    entries: Vec<Entry>,
    records: Vec<TrialRecord>,
    title: String,
    notes: Vec<String>,
}

impl Sources {
    /// A run directory: its problem, objective and agent come from the run itself.
    fn run(dir: &Path) -> Result<Self, ReportError> {
        let run = RunData::load(dir)?;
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
        let record = TrialRecord::load(&problem, &objective, &agent, 0, dir)?;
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
        Ok(Self {
            entries: vec![entry],
            records: vec![record],
            title,
            notes: Vec::new(),
        })
    }

    /// A sweep: every trial goes into the tables, those with a summary into the figures.
    fn sweep(dir: &Path) -> Result<Self, ReportError> {
        let records = gather(dir)?;
        if records.is_empty() {
            return Err(ReportError::NotARunOrSweep(dir.to_path_buf()));
        }
        let mut entries = Vec::new();
        let mut notes = Vec::new();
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
        Ok(Self {
            entries,
            records,
            title: "lcrl sweep report".to_string(),
            notes,
        })
    }
}

/// The (problem, objective) cells in the entries' order, which is the tables' order.
fn cells(entries: &[Entry]) -> Vec<(&str, &str)> {
    let mut cells = Vec::new();
    for e in entries {
        let key = (e.problem.as_str(), e.objective.as_str());
        if !cells.contains(&key) {
            cells.push(key);
        }
    }
    cells
}

/// One (problem, objective) cell of the report and its runs.
struct Cell<'a> {
    problem: &'a str,
    objective: &'a str,
    entries: Vec<&'a Entry>,
}

impl Cell<'_> {
    /// The file stem of the cell's figure or table `name`.
    fn stem(&self, name: &str) -> String {
        stem(&[name, self.problem, self.objective])
    }
}

/// Values grouped by agent, the agents in the order they first come.
fn by_agent<T>(items: impl IntoIterator<Item = (String, T)>) -> Vec<(String, Vec<T>)> {
    let mut groups: Vec<(String, Vec<T>)> = Vec::new();
    for (agent, item) in items {
        match groups.iter_mut().find(|(a, _)| *a == agent) {
            Some((_, v)) => v.push(item),
            None => groups.push((agent, vec![item])),
        }
    }
    groups
}

/// The runs of these entries by agent, as the figures take them.
fn agent_runs<'a>(entries: impl IntoIterator<Item = &'a Entry>) -> Vec<AgentRuns<'a>> {
    by_agent(entries.into_iter().map(|e| (e.agent.clone(), &e.run)))
        .into_iter()
        .map(|(agent, runs)| AgentRuns { agent, runs })
        .collect()
}

/// The report while it is written: the page's blocks in order, the files written so far
/// and the notes for the page's end.
struct Report<'a> {
    out: PathBuf,
    render: &'a RenderOptions,
    blocks: Vec<Block>,
    files: Vec<PathBuf>,
    notes: Vec<String>,
}

impl Report<'_> {
    /// Writes the figure, if there is one, and shows it on the page; its caption starts
    /// with its title, which the figure itself does not draw.
    fn figure(
        &mut self,
        fig: Option<Figure>,
        stem: String,
        caption: &str,
    ) -> Result<(), ReportError> {
        if let Some(fig) = fig {
            self.files.extend(fig.write(&self.out, &stem, self.render)?);
            self.blocks.push(Block::Figure {
                stem,
                caption: format!("{}. {caption}", fig.title),
            });
        }
        Ok(())
    }

    /// The cell's heading and the figures drawn from its runs' logs.
    fn cell_figures(&mut self, cell: &Cell<'_>) -> Result<(), ReportError> {
        let (problem, objective) = (cell.problem, cell.objective);
        let agents = agent_runs(cell.entries.iter().copied());
        self.blocks
            .push(Block::Heading(format!("{problem}, {objective} objective")));
        self.figure(
            figures::training_curves(problem, objective, &agents),
            cell.stem("curves"),
            "The deterministic policy's evaluations over training (mean ± std over trials; \
             dashed: the reference optimum's heat and trip, or the optimiser's NH; shaded: the \
             energy band)",
        )?;
        self.figure(
            figures::surrogate_error(problem, objective, &agents),
            cell.stem("surrogate-error"),
            "Relative error |Ô − E| / |E| of the surrogate on the evaluation configurations \
             over training",
        )?;
        self.figure(
            figures::coefficients(problem, objective, &agents),
            cell.stem("coefficients"),
            "Sparse-LC-TD3's learned energy coefficients against the simulator's exact ones \
             (top: learned against exact, spurious terms at exact = 0; bottom: by term, a0, a1, \
             … then spurious terms)",
        )
    }

    /// The local-accuracy figure and its table, from the runs' checkpoints or, where there
    /// are none, from an earlier report's table.
    fn local_accuracy(
        &mut self,
        cell: &Cell<'_>,
        la: &LocalAccuracyOptions,
    ) -> Result<(), ReportError> {
        let (problem, objective) = (cell.problem, cell.objective);
        let csv_path = self
            .out
            .join(format!("{}.csv", cell.stem("local-accuracy")));
        let mut studies = Studies::compute(&cell.entries, la);
        // No run has its checkpoint here (results/ keeps none), but an earlier report's
        // table does: redraw from that instead of dropping the figure.
        if studies.by_agent.is_empty() && csv_path.is_file() {
            studies.read_csv(&csv_path)?;
        }
        if let Some(why) = studies.skipped.as_ref().filter(|_| !studies.redrawn) {
            self.notes.push(format!(
                "{problem}, {objective}: local accuracy skipped for some runs: {why}"
            ));
        }
        if studies.redrawn {
            self.notes.push(format!(
                "{problem}, {objective}: local accuracy redrawn from {} (the runs have no \
                 checkpoint here)",
                csv_path.display()
            ));
        }
        if studies.by_agent.is_empty() {
            return Ok(());
        }
        let refs: Vec<(String, Vec<&LocalAccuracy>)> = studies
            .by_agent
            .iter()
            .map(|(a, v)| (a.clone(), v.iter().collect()))
            .collect();
        self.figure(
            figures::local_accuracy(problem, objective, &refs),
            cell.stem("local-accuracy"),
            &format!(
                "Relative errors of the critic, |Q1 − R| / max(|R|, 1), and of the surrogate, \
                 |Ô − E| / |E|, for random actions at distance δ from the final configuration \
                 ({})",
                studies.sampling(la)
            ),
        )?;
        if !studies.redrawn {
            studies.write_csv(&csv_path)?;
        }
        self.blocks.push(Block::Link {
            href: csv_path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            text: "local-accuracy data (CSV)".into(),
        });
        self.files.push(csv_path);
        Ok(())
    }

    /// The problem's Pareto fronts, from every run of it that wrote `front.csv`.
    fn pareto_fronts(&mut self, problem: &str, entries: &[Entry]) -> Result<(), ReportError> {
        let with_fronts = agent_runs(
            entries
                .iter()
                .filter(|e| e.problem == problem && e.run.front.is_some()),
        );
        let Some(fig) = figures::pareto_fronts(problem, &with_fronts) else {
            return Ok(());
        };
        self.blocks
            .push(Block::Heading(format!("{problem}: Pareto fronts")));
        self.figure(
            Some(fig),
            stem(&["pareto", problem]),
            "In-band configurations of the conditional policies over the preferences, their \
             Pareto fronts (median-NH trial per agent), the reference optimiser's front and the \
             box NH is measured in",
        )
    }

    /// The notes, then `index.html`.
    fn finish(mut self, source: &Path, title: &str) -> Result<ReportOutput, ReportError> {
        if !self.notes.is_empty() {
            self.blocks.push(Block::Heading("Notes".into()));
            for n in &self.notes {
                self.blocks.push(Block::Paragraph(n.clone()));
            }
        }
        let index = self.out.join("index.html");
        // The source by its name alone, not its absolute path (see `equation_blocks`).
        let source_name = source
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(std::path::PathBuf::from))
            .unwrap_or_else(|| source.to_path_buf());
        std::fs::write(&index, html::page(title, &source_name, &self.blocks))
            .map_err(io(&index))?;
        Ok(ReportOutput {
            dir: self.out,
            index,
            files: self.files,
            notes: self.notes,
        })
    }
}

/// The local-accuracy studies of a cell's runs.
struct Studies {
    /// By agent, in the runs' order.
    by_agent: Vec<(String, Vec<LocalAccuracy>)>,
    /// The report's table: agent, trial, then the study's columns.
    rows: Vec<Vec<String>>,
    /// Why some run has no study (the first reason met).
    skipped: Option<String>,
    /// Whether the studies were read back from an earlier report's table.
    redrawn: bool,
}

impl Studies {
    /// Runs the study for every run that kept its configuration and checkpoint.
    fn compute(entries: &[&Entry], la: &LocalAccuracyOptions) -> Self {
        let mut done = Vec::new();
        let mut rows = Vec::new();
        let mut skipped = None;
        for e in entries {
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
                    done.push((e.agent.clone(), study));
                }
                Err(err) => {
                    skipped.get_or_insert_with(|| err.to_string());
                }
            }
        }
        Self {
            by_agent: by_agent(done),
            rows,
            skipped,
            redrawn: false,
        }
    }

    /// Takes the studies from an earlier report's table instead.
    fn read_csv(&mut self, path: &Path) -> Result<(), ReportError> {
        let read = LocalAccuracy::read_report_csv(path)?;
        self.by_agent = by_agent(read.into_iter().map(|(agent, _, study)| (agent, study)));
        self.redrawn = !self.by_agent.is_empty();
        Ok(())
    }

    /// How many actions the studies sampled, for the figure's caption.
    fn sampling(&self, la: &LocalAccuracyOptions) -> String {
        if self.redrawn {
            let n = self
                .by_agent
                .first()
                .and_then(|(_, v)| v.first())
                .and_then(|s| s.points.first())
                .map_or(0, |p| p.samples);
            format!("{n} sampled actions per δ and trial; redrawn from the table")
        } else {
            format!("{} start states × {} actions per δ", la.states, la.samples)
        }
    }

    /// The table, in the columns [`LocalAccuracy::read_report_csv`] reads back.
    fn write_csv(&self, path: &Path) -> Result<(), ReportError> {
        let header: Vec<&str> = ["agent", "trial"]
            .into_iter()
            .chain(LocalAccuracy::CSV_HEADER.split(','))
            .collect();
        let csv = lcrl_training::metrics::csv_text(&header, &self.rows);
        std::fs::write(path, csv).map_err(io(path))
    }
}

/// Sparse-LC-TD3's learned equation, from the cell's first trial that wrote one.
fn equation_blocks(cell: &Cell<'_>, source: &Path) -> Vec<Block> {
    let Some((e, text)) = cell
        .entries
        .iter()
        .filter(|e| e.agent == "sparse-lc-td3")
        .find_map(|e| Some((e, e.run.equation_text.as_ref()?)))
    else {
        return Vec::new();
    };
    // Relative to the source: the page names no path of this machine, so it reads the
    // same moved or published.
    let file = e.run.dir.join("equation.txt");
    let shown = file
        .strip_prefix(source)
        .unwrap_or(Path::new("equation.txt"));
    vec![
        Block::Paragraph(format!(
            "Sparse-LC-TD3 equation, trial {} ({}):",
            e.index,
            shown.display()
        )),
        Block::Pre(text.clone()),
    ]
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
