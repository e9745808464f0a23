//! Reading what a run directory holds (`training/src/run.rs` writes it): `config.toml`,
//! `metrics.csv`, `summary.json`, `equation.txt`, `checkpoint.safetensors`, and, for Pareto
//! runs, `front.csv` and `optimum_front.csv`. Every file but the run's own is optional, so a
//! report can be made of a run that is still going or was cut short.

use std::path::{Path, PathBuf};

use lcrl_physics::Problem;
use lcrl_physics::registry::load_linac;

use super::ReportError;
use super::checkpoint::Checkpoint;
use lcrl_agents::config::AgentKind;
use lcrl_agents::equation::{DEFAULT_TAU, compare_with_exact};
use lcrl_agents::library::PolynomialLibrary;
use lcrl_training::config::TrainConfig;
use lcrl_training::hypervolume::normalised_hypervolume;
use lcrl_training::run::Summary;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |error| ReportError::Io {
        path: path.to_path_buf(),
        error,
    }
}

fn bad_line(path: &Path, line: u64, message: impl Into<String>) -> ReportError {
    ReportError::Csv {
        path: path.to_path_buf(),
        line,
        message: message.into(),
    }
}

/// `(heat, trip)` points of a CSV file with a header naming (at least) the columns `heat`
/// and `trip`; other columns are ignored. Every value must be a finite number: a bad row is
/// an error naming the file and line.
pub fn read_points_csv(path: &Path) -> Result<Vec<[f64; 2]>, ReportError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(file);
    let headers = reader
        .headers()
        .map_err(|e| bad_line(path, 1, format!("unreadable header: {e}")))?
        .clone();
    let column = |name: &str| {
        headers
            .iter()
            .position(|h| h.eq_ignore_ascii_case(name))
            .ok_or_else(|| {
                bad_line(
                    path,
                    1,
                    format!(
                        "the header has no {name:?} column (found: {}); the file needs columns \
                         heat,trip",
                        headers.iter().collect::<Vec<_>>().join(",")
                    ),
                )
            })
    };
    let (heat_k, trip_k) = (column("heat")?, column("trip")?);
    let mut points = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            bad_line(path, line, e.to_string())
        })?;
        let line = record.position().map_or(0, |p| p.line());
        if record.iter().all(str::is_empty) {
            continue;
        }
        let value = |k: usize, name: &str| -> Result<f64, ReportError> {
            let text = record
                .get(k)
                .ok_or_else(|| bad_line(path, line, format!("no {name} value")))?;
            match text.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(bad_line(
                    path,
                    line,
                    format!("{name} is {text:?}, not a finite number"),
                )),
            }
        };
        points.push([value(heat_k, "heat")?, value(trip_k, "trip")?]);
    }
    Ok(points)
}

/// `metrics.csv`: one row per evaluation; empty cells (a value the run does not have) are NaN.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Metrics {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<f64>>,
}

impl Metrics {
    pub fn read(path: &Path) -> Result<Self, ReportError> {
        let file = std::fs::File::open(path).map_err(io(path))?;
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_reader(file);
        let columns: Vec<String> = reader
            .headers()
            .map_err(|e| bad_line(path, 1, e.to_string()))?
            .iter()
            .map(str::to_string)
            .collect();
        let mut rows = Vec::new();
        for record in reader.records() {
            let record = record.map_err(|e| {
                let line = e.position().map_or(0, |p| p.line());
                bad_line(path, line, e.to_string())
            })?;
            let line = record.position().map_or(0, |p| p.line());
            let row = record
                .iter()
                .map(|cell| {
                    if cell.is_empty() {
                        Ok(f64::NAN)
                    } else {
                        cell.parse::<f64>()
                            .map_err(|_| bad_line(path, line, format!("{cell:?} is not a number")))
                    }
                })
                .collect::<Result<Vec<f64>, _>>()?;
            rows.push(row);
        }
        Ok(Self { columns, rows })
    }

    /// One column by name, `None` if the file has no such column.
    pub fn column(&self, name: &str) -> Option<Vec<f64>> {
        let k = self.columns.iter().position(|c| c == name)?;
        Some(
            self.rows
                .iter()
                .map(|r| r.get(k).copied().unwrap_or(f64::NAN))
                .collect(),
        )
    }

    /// `(step, value)` pairs of a column with finite values.
    pub fn series(&self, name: &str) -> Vec<(f64, f64)> {
        match (self.column("step"), self.column(name)) {
            (Some(steps), Some(values)) => steps
                .into_iter()
                .zip(values)
                .filter(|(s, v)| s.is_finite() && v.is_finite())
                .collect(),
            _ => Vec::new(),
        }
    }
}

/// A run's `summary.json` ([`Summary`], read leniently).
pub fn read_summary(path: &Path) -> Result<Summary, ReportError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&text).map_err(|e| ReportError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// One coefficient of Sparse-LC-TD3's learned equation beside the exact model's.
#[derive(Debug, Clone, PartialEq)]
pub struct Coefficient {
    pub term: String,
    pub learned: f64,
    /// `None`: the exact model has no such term (a spurious term above τ).
    pub exact: Option<f64>,
}

/// The learned equation's coefficients against the exact ones: from the checkpoint's
/// `library.weights` when the run has one (full precision), else from the table in
/// `equation.txt` (four decimals). `None` for runs without a library surrogate or without
/// an exact model to compare with (Pendulum).
pub fn coefficients(
    dir: &Path,
    cfg: &TrainConfig,
    checkpoint: Option<&Checkpoint>,
) -> Result<Option<Vec<Coefficient>>, ReportError> {
    if cfg.agent != AgentKind::SparseLcTd3 {
        return Ok(None);
    }
    let Ok(problem) = Problem::by_name(&cfg.problem) else {
        return Ok(None);
    };
    if let Some(weights) = checkpoint.and_then(|c| c.tensor("library.weights")) {
        let linac = load_linac(problem, cfg.table.as_deref())?;
        let (intercept, exact) = linac.energy_equation();
        // The library the agent was built with: the same config and dimensions. Should a
        // future agent lay its library out differently, the weights will not fit and the
        // text table is used instead.
        let rows = PolynomialLibrary::new(
            cfg.constraint.library.clone(),
            problem.cavities,
            problem.cavities,
        )
        .ok()
        .and_then(|library| {
            compare_with_exact(
                &library.term_names(),
                weights.1,
                intercept,
                &exact,
                DEFAULT_TAU,
            )
            .ok()
        });
        if let Some(report) = rows {
            return Ok(Some(
                report
                    .rows
                    .into_iter()
                    .map(|r| Coefficient {
                        term: r.term,
                        learned: r.learned,
                        exact: r.exact,
                    })
                    .collect(),
            ));
        }
    }
    let path = dir.join("equation.txt");
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    parse_equation_table(&text, &path).map(Some)
}

/// The `term learned exact rel.error` table of `equation.txt` (`EquationReport`'s `Display`).
pub fn parse_equation_table(text: &str, path: &Path) -> Result<Vec<Coefficient>, ReportError> {
    let mut rows = Vec::new();
    let mut in_table = false;
    for (k, line) in text.lines().enumerate() {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.first() == Some(&"term") && fields.get(1) == Some(&"learned") {
            in_table = true;
            continue;
        }
        if !in_table {
            continue;
        }
        if fields.is_empty() {
            break;
        }
        let bad = |what: &str| bad_line(path, k as u64 + 1, format!("{what} in {line:?}"));
        if fields.len() < 3 {
            return Err(bad("expected term, learned and exact values"));
        }
        let learned: f64 = fields[1].parse().map_err(|_| bad("bad learned value"))?;
        let exact = match fields[2] {
            "-" => None,
            v => Some(v.parse::<f64>().map_err(|_| bad("bad exact value"))?),
        };
        rows.push(Coefficient {
            term: fields[0].to_string(),
            learned,
            exact,
        });
    }
    Ok(rows)
}

/// Everything a report uses of one run directory.
#[derive(Debug)]
pub struct RunData {
    pub dir: PathBuf,
    pub config: Option<TrainConfig>,
    pub summary: Option<Summary>,
    pub metrics: Option<Metrics>,
    /// In-band `(heat, trip)` points of the policy over the preferences (Pareto runs).
    pub front: Option<Vec<[f64; 2]>>,
    /// The reference optimiser's front (Pareto runs).
    pub optimum_front: Option<Vec<[f64; 2]>>,
    pub checkpoint: Option<Checkpoint>,
    pub coefficients: Option<Vec<Coefficient>>,
    pub equation_text: Option<String>,
}

impl RunData {
    /// Whether `dir` looks like a run directory.
    pub fn is_run_dir(dir: &Path) -> bool {
        ["config.toml", "metrics.csv", "summary.json"]
            .iter()
            .any(|f| dir.join(f).is_file())
    }

    pub fn load(dir: &Path) -> Result<Self, ReportError> {
        let optional = |name: &str| Some(dir.join(name)).filter(|p| p.is_file());
        let config = match optional("config.toml") {
            Some(p) => {
                let text = std::fs::read_to_string(&p).map_err(io(&p))?;
                Some(
                    toml::from_str::<TrainConfig>(&text).map_err(|e| ReportError::Parse {
                        path: p.clone(),
                        message: e.to_string(),
                    })?,
                )
            }
            None => None,
        };
        let summary = optional("summary.json")
            .map(|p| read_summary(&p))
            .transpose()?;
        let metrics = optional("metrics.csv")
            .map(|p| Metrics::read(&p))
            .transpose()?;
        let front = optional("front.csv")
            .map(|p| read_points_csv(&p))
            .transpose()?;
        let optimum_front = optional("optimum_front.csv")
            .map(|p| read_points_csv(&p))
            .transpose()?;
        let checkpoint = optional(lcrl_training::checkpoint::WEIGHTS_FILE)
            .map(|p| Checkpoint::read(&p))
            .transpose()?;
        let coefficients = match &config {
            Some(cfg) => coefficients(dir, cfg, checkpoint.as_ref())?,
            None => None,
        };
        let equation_text = optional("equation.txt")
            .map(|p| std::fs::read_to_string(&p).map_err(io(&p)))
            .transpose()?;
        Ok(Self {
            dir: dir.to_path_buf(),
            config,
            summary,
            metrics,
            front,
            optimum_front,
            checkpoint,
            coefficients,
            equation_text,
        })
    }

    /// The run's problem name (config, else summary).
    pub fn problem(&self) -> Option<&str> {
        self.config
            .as_ref()
            .map(|c| c.problem.as_str())
            .or(self.summary.as_ref().map(|s| s.problem.as_str()))
    }

    pub fn agent(&self) -> Option<String> {
        self.config
            .as_ref()
            .map(|c| c.agent.name().to_string())
            .or(self.summary.as_ref().map(|s| s.agent.clone()))
    }

    /// NH of the policy's front in the problem's box (Pareto runs on CEBAF problems).
    pub fn nh(&self) -> Option<f64> {
        front_nh(self.problem()?, self.front.as_deref()?)
    }

    pub fn optimum_nh(&self) -> Option<f64> {
        front_nh(self.problem()?, self.optimum_front.as_deref()?)
    }
}

/// NH of points in a CEBAF problem's hypervolume box.
pub fn front_nh(problem: &str, points: &[[f64; 2]]) -> Option<f64> {
    let p = Problem::by_name(problem).ok()?;
    Some(normalised_hypervolume(points, p.hv_ref, p.hv_ideal))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn points_csv_reads_named_columns_and_names_bad_lines() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "a.csv",
            "u, trip ,heat\n0,0.02,21\n\n1,0.03,20.5\n",
        );
        assert_eq!(read_points_csv(&p).unwrap(), [[21.0, 0.02], [20.5, 0.03]]);
        let p = write(d.path(), "b.csv", "heat,trip\n21,0.02\n21,oops\n");
        let e = read_points_csv(&p).unwrap_err().to_string();
        assert!(e.contains("b.csv:3") && e.contains("oops"), "{e}");
        let p = write(d.path(), "c.csv", "heat,rate\n21,0.02\n");
        let e = read_points_csv(&p).unwrap_err().to_string();
        assert!(e.contains("c.csv:1") && e.contains("\"trip\""), "{e}");
        let p = write(d.path(), "d.csv", "heat,trip\n21,NaN\n");
        assert!(
            read_points_csv(&p)
                .unwrap_err()
                .to_string()
                .contains("d.csv:2")
        );
    }

    #[test]
    fn metrics_empty_cells_are_nan() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "metrics.csv",
            "step,reward,heat\n100,-1.5,\n200,-1.0,21.5\n",
        );
        let m = Metrics::read(&p).unwrap();
        assert_eq!(m.series("reward"), [(100.0, -1.5), (200.0, -1.0)]);
        assert_eq!(m.series("heat"), [(200.0, 21.5)]);
        assert!(m.column("trip").is_none());
    }

    #[test]
    fn equation_table_round_trips_through_the_report_display() {
        let names: Vec<String> = ["1", "a0", "a1", "a0^2"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let report =
            compare_with_exact(&names, &[20.1, 0.7, 1.4, 0.2], 20.0, &[0.69, 1.48], 0.05).unwrap();
        let text = report.to_string();
        let rows = parse_equation_table(&text, Path::new("equation.txt")).unwrap();
        assert_eq!(rows.len(), report.rows.len());
        for (parsed, row) in rows.iter().zip(&report.rows) {
            assert_eq!(parsed.term, row.term);
            assert!((parsed.learned - row.learned).abs() < 1e-4);
            match (parsed.exact, row.exact) {
                (Some(a), Some(b)) => assert!((a - b).abs() < 1e-4),
                (None, None) => {}
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(rows.last().unwrap().exact, None, "a0^2 is spurious");
    }

    #[test]
    fn summary_with_nulls_and_unknown_fields_parses() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "summary.json",
            r#"{"problem":"pendulum","agent":"td3","objective":"reward","seed":3,"steps":10,
               "final_eval":{"step":10,"reward":-900.5,"heat":null,"trip":null},
               "converged":false,"gap_pct":null,"a_new_field":[1,2]}"#,
        );
        let s = read_summary(&p).unwrap();
        assert_eq!(s.seed, 3);
        assert_eq!(s.final_eval.reward, -900.5);
        assert!(s.final_eval.heat.is_nan());
        assert!(s.final_eval.energy.is_nan(), "a missing field reads as NaN");
        let p = write(d.path(), "minimal.json", r#"{"final_eval":{"heat":20.5}}"#);
        let s = read_summary(&p).unwrap();
        assert_eq!((s.final_eval.step, s.final_eval.heat), (0, 20.5));
        let p = write(d.path(), "bad.json", "{");
        assert!(
            read_summary(&p)
                .unwrap_err()
                .to_string()
                .contains("bad.json")
        );
    }
}
