//! What a run records as it goes: [`Evaluation`], one scoring of its deterministic policy
//! (a row of `metrics.csv`, the last one in `summary.json` and in every checkpoint), and the
//! file handling its CSV logs share.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// A run file that could not be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct FileError {
    pub path: PathBuf,
    pub source: std::io::Error,
}

impl FileError {
    /// The error of an I/O operation on `path`.
    pub fn at(path: &Path) -> impl FnOnce(std::io::Error) -> FileError + '_ {
        move |source| FileError {
            path: path.to_path_buf(),
            source,
        }
    }

    /// The error of a CSV write to `path` (its I/O error).
    pub fn csv(path: &Path) -> impl FnOnce(csv::Error) -> FileError + '_ {
        move |e| FileError::at(path)(e.into())
    }
}

/// One evaluation of the deterministic policy.
///
/// In `summary.json` a value that is not finite is written as `null` (JSON has no NaN) and
/// read back as NaN, and a field a summary lacks (one from an older build) reads as NaN too
/// (a missing `step` as 0).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Evaluation {
    pub step: u64,
    /// Mean objective reward (CEBAF: of the evaluation configurations; Pendulum: mean return).
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub reward: f64,
    /// Means over the evaluation configurations (CEBAF only; NaN otherwise).
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub heat: f64,
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub trip: f64,
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub energy: f64,
    /// Fraction of configurations (CEBAF) or steps (Pendulum) inside the constraint band.
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub in_band: f64,
    /// Mean relative error of the surrogate's prediction of the constrained observable on
    /// the evaluation configurations (NaN for TD3).
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub surrogate_error: f64,
    #[serde(default = "nan", deserialize_with = "null_as_nan")]
    pub updates_per_s: f64,
    /// `pareto` runs: normalised hypervolume of the in-band front over the evaluation
    /// preferences (the means above are over those preferences' configurations, and
    /// `reward` is the mean of `α · r`).
    #[serde(default)]
    pub nh: Option<f64>,
}

fn nan() -> f64 {
    f64::NAN
}

/// `null` as NaN in `summary.json`; a binary format (the checkpoint's bincode) holds the
/// plain `f64`, NaN included.
fn null_as_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    if d.is_human_readable() {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    } else {
        f64::deserialize(d)
    }
}

/// The value when it is finite: what a table prints, "–" otherwise.
pub fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

impl Evaluation {
    /// The columns of `metrics.csv`.
    pub const CSV_COLUMNS: [&'static str; 9] = [
        "step",
        "reward",
        "heat",
        "trip",
        "energy",
        "in_band",
        "surrogate_error",
        "updates_per_s",
        "nh",
    ];

    /// This evaluation's row of `metrics.csv`: fixed decimals, an empty cell for a value
    /// that is not finite.
    pub fn csv_cells(&self) -> [String; 9] {
        let f = |x: f64| finite(x).map_or(String::new(), |x| format!("{x:.6}"));
        // The surrogate error spans many decades (1e-7 for an exact sparse model): keep its
        // significant digits.
        let e = |x: f64| finite(x).map_or(String::new(), |x| format!("{x:.4e}"));
        [
            self.step.to_string(),
            f(self.reward),
            f(self.heat),
            f(self.trip),
            f(self.energy),
            f(self.in_band),
            e(self.surrogate_error),
            f(self.updates_per_s),
            f(self.nh.unwrap_or(f64::NAN)),
        ]
    }

    pub fn converged(&self) -> bool {
        self.in_band >= 1.0
    }
}

/// A whole CSV table as text, through `csv::Writer` (a field with a comma, a quote or a
/// line break is quoted): the header's fields, then one record per row.
pub fn csv_text<R, F>(header: &[&str], rows: impl IntoIterator<Item = R>) -> String
where
    R: IntoIterator<Item = F>,
    F: AsRef<[u8]>,
{
    let mut w = csv::WriterBuilder::new()
        .flexible(true)
        .from_writer(Vec::new());
    // Into memory: no I/O error can occur, and flexible records cannot mismatch.
    w.write_record(header).expect("a CSV record into memory");
    for row in rows {
        w.write_record(row).expect("a CSV record into memory");
    }
    let bytes = w.into_inner().expect("a CSV table in memory");
    String::from_utf8(bytes).expect("CSV of UTF-8 fields")
}

/// Cuts a CSV log back to its header and its rows of steps up to `step` (the first column),
/// rewritten whole before it is reopened for appending, so the handle is the new file's.
pub fn keep_rows_up_to(path: &Path, step: u64) -> Result<(), FileError> {
    let text = std::fs::read_to_string(path).map_err(FileError::at(path))?;
    let mut kept = String::new();
    for (i, line) in text.lines().enumerate() {
        let row_step = line.split(',').next().and_then(|x| x.parse::<u64>().ok());
        if i == 0 || row_step.is_some_and(|s| s <= step) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    crate::atomic_file::write(path, kept.as_bytes()).map_err(FileError::at(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_text_quotes_what_a_plain_join_would_split() {
        let text = csv_text(&["name", "value"], [["plain", "1.5"], ["a,b", "say \"x\""]]);
        assert_eq!(text, "name,value\nplain,1.5\n\"a,b\",\"say \"\"x\"\"\"\n");
        let mut r = csv::Reader::from_reader(text.as_bytes());
        let rows: Vec<csv::StringRecord> = r.records().map(|r| r.expect("record")).collect();
        assert_eq!(&rows[1][0], "a,b");
        assert_eq!(&rows[1][1], "say \"x\"");
    }
}
