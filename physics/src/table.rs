//! Cavity tables: CSV with the column names of Jefferson Lab's digital-twin table
//! (docs/tables.md), so that a lab user can drop in the real one.
//!
//! Reading rules:
//! - The header names the columns; their order is free and unknown columns are ignored.
//!   Names and cells are trimmed of surrounding whitespace; blank lines and lines starting
//!   with `#` (comments, e.g. a note that a table is synthetic) are skipped.
//! - `c2`, `c1`, `c0`: all three given (Q-curve) or all three empty (constant `Q0`).
//!   `Q0` is required either way.
//! - `trip_slope` and `trip_offset`: both given, or both empty (the cavity never trips). A
//!   lone value is refused rather than ignored, since it most likely hides a typo.
//! - `ops_gset_max` empty: `max_gset` is the upper bound; when given it must not exceed
//!   `max_gset`.
//!
//! Anything else malformed (missing column, unparsable or non-finite number, unknown type,
//! minimum ≥ maximum gradient, non-positive length, shunt impedance, `Q0` or Q(G) anywhere on
//! the operating range, duplicate cavity ids, no rows) is refused with the file, line and
//! column named: `8d.csv:5: column 'length': must be positive, got -0.5`.

use std::collections::HashMap;
use std::path::Path;

use csv::StringRecord;

use crate::cavity::{Cavity, CavityType, Linac, QCurve, TripModel};

/// The table's columns, in the spec's order (the order [`write_table`] writes).
pub const COLUMNS: [&str; 12] = [
    "cavity_id",
    "type",
    "length",
    "shunt_impedance",
    "Q0",
    "c2",
    "c1",
    "c0",
    "trip_slope",
    "trip_offset",
    "max_gset",
    "ops_gset_max",
];

// Indices into COLUMNS, so the row reader names columns without string typos.
const ID: usize = 0;
const TYPE: usize = 1;
const LENGTH: usize = 2;
const SHUNT: usize = 3;
const Q0: usize = 4;
const C2: usize = 5;
const C1: usize = 6;
const C0: usize = 7;
const TRIP_SLOPE: usize = 8;
const TRIP_OFFSET: usize = 9;
const MAX_GSET: usize = 10;
const OPS_GSET_MAX: usize = 11;

#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("{file}: {error}")]
    Io {
        file: String,
        #[source]
        error: std::io::Error,
    },
    /// A problem with one cell, or with a column as a whole (then `line` is the header's).
    #[error("{file}:{line}: column '{column}': {problem}")]
    Cell {
        file: String,
        line: u64,
        column: String,
        problem: String,
    },
    /// A problem with a row's shape that no single column explains.
    #[error("{file}:{line}: {problem}")]
    Row {
        file: String,
        line: u64,
        problem: String,
    },
    #[error("problem {problem} has no shipped table yet; give a table file instead")]
    NotShipped { problem: String },
}

/// Read a cavity table from a file; errors name the file as `path` is written.
pub fn read_table(path: &Path) -> Result<Linac, TableError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|error| TableError::Io {
        file: file.clone(),
        error,
    })?;
    parse_table(&text, &file)
}

/// Parse a cavity table; `source` names the file in error messages.
pub fn parse_table(text: &str, source: &str) -> Result<Linac, TableError> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .comment(Some(b'#'))
        .from_reader(text.as_bytes());
    let mut records = reader.records();
    let row_error = |line: u64, problem: String| TableError::Row {
        file: source.to_string(),
        line,
        problem,
    };
    let csv_error = |e: csv::Error| {
        let line = e.position().map_or(0, |p| p.line());
        row_error(line, e.to_string())
    };

    let header = match records.next() {
        Some(record) => record.map_err(csv_error)?,
        None => StringRecord::new(),
    };
    let header_line = header.position().map_or(1, |p| p.line());
    let columns = locate_columns(&header, source, header_line)?;

    let mut cavities = Vec::new();
    let mut first_seen: HashMap<String, u64> = HashMap::new();
    let mut last_line = header_line;
    let mut totals = [0.0f64; 3];
    for record in records {
        let record = record.map_err(csv_error)?;
        let line = record.position().map_or(0, |p| p.line());
        last_line = line;
        if record.len() > header.len() {
            return Err(row_error(
                line,
                format!(
                    "row has {} fields, the header has {}",
                    record.len(),
                    header.len()
                ),
            ));
        }
        let row = Row {
            file: source,
            line,
            record: &record,
            columns: &columns,
        };
        let cavity = row.cavity()?;
        // Each cavity's model is finite (checked in `cavity`); their sums must be too.
        let worst = model_extremes(&cavity);
        for (total, (name, value, _)) in totals.iter_mut().zip(worst) {
            *total += value;
            if !total.is_finite() {
                return Err(row_error(
                    line,
                    format!(
                        "the linac's {name} summed over the cavities up to this row is {total}: \
                         the sum must stay finite"
                    ),
                ));
            }
        }
        if let Some(first) = first_seen.insert(cavity.id.clone(), line) {
            return Err(row.error(
                ID,
                format!("duplicate cavity id {} (first on line {first})", cavity.id),
            ));
        }
        cavities.push(cavity);
    }
    if cavities.is_empty() {
        return Err(TableError::Cell {
            file: source.to_string(),
            line: last_line + 1,
            column: COLUMNS[ID].to_string(),
            problem: "no cavity rows: a table needs at least one cavity".to_string(),
        });
    }
    Ok(Linac::new(cavities))
}

/// Index of each of [`COLUMNS`] in the header.
fn locate_columns(header: &StringRecord, file: &str, line: u64) -> Result<[usize; 12], TableError> {
    let mut found = [None; 12];
    for (position, name) in header.iter().enumerate() {
        if let Some(k) = COLUMNS.iter().position(|&c| c == name) {
            if found[k].is_some() {
                return Err(TableError::Cell {
                    file: file.to_string(),
                    line,
                    column: name.to_string(),
                    problem: "appears twice in the header".to_string(),
                });
            }
            found[k] = Some(position);
        }
    }
    let mut columns = [0; 12];
    for (k, slot) in found.iter().enumerate() {
        columns[k] = slot.ok_or_else(|| TableError::Cell {
            file: file.to_string(),
            line,
            column: COLUMNS[k].to_string(),
            problem: "missing from the header".to_string(),
        })?;
    }
    Ok(columns)
}

/// One data row being read, with what is needed to name a bad cell.
struct Row<'a> {
    file: &'a str,
    line: u64,
    record: &'a StringRecord,
    columns: &'a [usize; 12],
}

impl Row<'_> {
    fn error(&self, column: usize, problem: String) -> TableError {
        TableError::Cell {
            file: self.file.to_string(),
            line: self.line,
            column: COLUMNS[column].to_string(),
            problem,
        }
    }

    /// The cell's text; a short row reads as empty cells, so the first missing one is named.
    fn text(&self, column: usize) -> &str {
        self.record.get(self.columns[column]).unwrap_or("")
    }

    fn optional(&self, column: usize) -> Result<Option<f64>, TableError> {
        let text = self.text(column);
        if text.is_empty() {
            return Ok(None);
        }
        let value: f64 = text
            .parse()
            .map_err(|_| self.error(column, format!("'{text}' is not a number")))?;
        if !value.is_finite() {
            return Err(self.error(column, format!("'{text}' is not finite")));
        }
        Ok(Some(value))
    }

    fn required(&self, column: usize) -> Result<f64, TableError> {
        self.optional(column)?.ok_or_else(|| {
            let problem = if self.columns[column] >= self.record.len() {
                format!("missing: the row ends after {} fields", self.record.len())
            } else {
                "empty; a number is required".to_string()
            };
            self.error(column, problem)
        })
    }

    fn positive(&self, column: usize) -> Result<f64, TableError> {
        let value = self.required(column)?;
        if value <= 0.0 {
            return Err(self.error(column, format!("must be positive, got {value}")));
        }
        Ok(value)
    }

    fn cavity(&self) -> Result<Cavity, TableError> {
        let id = self.text(ID);
        if id.is_empty() {
            return Err(self.error(ID, "empty; every cavity needs an id".to_string()));
        }
        let kind_text = self.text(TYPE);
        let kind = CavityType::parse(kind_text).ok_or_else(|| {
            self.error(
                TYPE,
                format!("unknown type '{kind_text}' (known: C20, C50, C75, C100)"),
            )
        })?;
        let length = self.positive(LENGTH)?;
        let shunt_impedance = self.positive(SHUNT)?;
        let q0 = self.positive(Q0)?;
        let q_curve = self.q_curve()?;
        let trip = self.trip()?;

        let min = kind.min_gradient();
        let max_gset = self.required(MAX_GSET)?;
        if max_gset <= min {
            return Err(self.error(
                MAX_GSET,
                format!(
                    "{max_gset} MV/m is not above the {} minimum of {min} MV/m",
                    kind.name()
                ),
            ));
        }
        let ops_gset_max = self.optional(OPS_GSET_MAX)?;
        if let Some(ops) = ops_gset_max {
            if ops <= min {
                return Err(self.error(
                    OPS_GSET_MAX,
                    format!(
                        "{ops} MV/m is not above the {} minimum of {min} MV/m",
                        kind.name()
                    ),
                ));
            }
            if ops > max_gset {
                return Err(self.error(
                    OPS_GSET_MAX,
                    format!("{ops} MV/m is above the hardware maximum max_gset = {max_gset} MV/m"),
                ));
            }
        }

        let cavity = Cavity {
            id: id.to_string(),
            kind,
            length,
            shunt_impedance,
            q0,
            q_curve,
            trip,
            max_gset,
            ops_gset_max,
        };
        if q_curve.is_some() {
            let (lo, hi) = (cavity.min_gradient(), cavity.max_gradient());
            let (g, q) = lowest_q(&cavity, lo, hi);
            if !(q > 0.0 && q.is_finite()) {
                return Err(self.error(
                    C2,
                    format!(
                        "the Q-curve c2,c1,c0 gives Q = {q} at G = {g} MV/m; \
                         Q must stay positive over [{lo}, {hi}] MV/m"
                    ),
                ));
            }
        }
        // What the simulator serves must be a number everywhere on the operating range: an
        // overflowing heat, trip rate or energy (a huge trip_slope or length, a tiny shunt
        // impedance) would otherwise reach a client as inf with status Ok.
        for (name, value, g) in model_extremes(&cavity) {
            if !value.is_finite() {
                let (column, parts) = match name {
                    "heat" => (SHUNT, "length, shunt_impedance and Q0 or c2,c1,c0"),
                    "trip rate" => (TRIP_SLOPE, "trip_slope and trip_offset"),
                    _ => (LENGTH, "length"),
                };
                return Err(self.error(
                    column,
                    format!(
                        "the model's {name} is {value} at G = {g} MV/m (from {parts}); it \
                         must be finite over [{}, {}] MV/m",
                        cavity.min_gradient(),
                        cavity.max_gradient()
                    ),
                ));
            }
        }
        Ok(cavity)
    }

    fn q_curve(&self) -> Result<Option<QCurve>, TableError> {
        let coefficients = [self.optional(C2)?, self.optional(C1)?, self.optional(C0)?];
        match coefficients {
            [Some(c2), Some(c1), Some(c0)] => Ok(Some(QCurve { c2, c1, c0 })),
            [None, None, None] => Ok(None),
            _ => {
                let k = [C2, C1, C0][coefficients.iter().position(Option::is_none).unwrap_or(0)];
                Err(self.error(
                    k,
                    "empty while other Q-curve coefficients are given: \
                     give all of c2, c1, c0 or none (constant Q0)"
                        .to_string(),
                ))
            }
        }
    }

    fn trip(&self) -> Result<Option<TripModel>, TableError> {
        match (self.optional(TRIP_SLOPE)?, self.optional(TRIP_OFFSET)?) {
            (Some(slope), Some(offset)) => Ok(Some(TripModel { slope, offset })),
            (None, None) => Ok(None),
            (Some(_), None) => Err(self.error(
                TRIP_OFFSET,
                "empty while trip_slope is given: give both or neither (never trips)".to_string(),
            )),
            (None, Some(_)) => Err(self.error(
                TRIP_SLOPE,
                "empty while trip_offset is given: give both or neither (never trips)".to_string(),
            )),
        }
    }
}

/// The largest energy gain (MeV), trip rate (/h) and heat (W) of a cavity over its operating
/// range, each with its name and the gradient where it is reached (a NaN wins, so it is
/// reported). Energy `G l` and the trip rate `exp(A + s (G − G0))` are monotonic in G, so
/// their extremes are at the ends; the heat `G² l / (R Q(G))`, with Q positive over the
/// range, has its only interior stationary point where `c1 G + 2 c0 = 0`.
fn model_extremes(cavity: &Cavity) -> [(&'static str, f64, f64); 3] {
    let (lo, hi) = (cavity.min_gradient(), cavity.max_gradient());
    let mut heat_points = vec![lo, hi];
    if let Some(c) = cavity.q_curve
        && c.c1 != 0.0
    {
        let g = -2.0 * c.c0 / c.c1;
        if g > lo && g < hi {
            heat_points.push(g);
        }
    }
    let key = |x: f64| if x.is_nan() { f64::INFINITY } else { x };
    let largest = |points: &[f64], f: &dyn Fn(f64) -> f64| {
        points
            .iter()
            .map(|&g| (f(g), g))
            .max_by(|a, b| key(a.0).total_cmp(&key(b.0)))
            .unwrap_or((f(lo), lo))
    };
    let (heat, g_heat) = largest(&heat_points, &|g| cavity.heat(g));
    let (trip, g_trip) = largest(&[lo, hi], &|g| cavity.trip_rate(g));
    let (energy, g_energy) = largest(&[lo, hi], &|g| cavity.energy(g).abs());
    // Energy first: a length that overflows it overflows the heat too, and is named so.
    [
        ("energy gain", energy, g_energy),
        ("trip rate", trip, g_trip),
        ("heat", heat, g_heat),
    ]
}

/// Where on `[lo, hi]` the cavity's Q is lowest, and that Q: an end point, or the vertex of
/// an upward parabola when it falls inside. A NaN (from overflowing coefficients) wins, so
/// it is reported rather than hidden.
fn lowest_q(cavity: &Cavity, lo: f64, hi: f64) -> (f64, f64) {
    let mut points = vec![lo, hi];
    if let Some(c) = cavity.q_curve
        && c.c2 > 0.0
    {
        let vertex = -c.c1 / (2.0 * c.c2);
        if vertex > lo && vertex < hi {
            points.push(vertex);
        }
    }
    let key = |q: f64| if q.is_nan() { f64::NEG_INFINITY } else { q };
    points
        .into_iter()
        .map(|g| (g, cavity.q(g)))
        .min_by(|a, b| key(a.1).total_cmp(&key(b.1)))
        .unwrap_or((lo, cavity.q(lo)))
}

/// The linac as CSV: the spec's columns in the spec's order, one row per cavity, empty cells
/// for absent Q-curve, trip and operational-maximum values. Numbers use Rust's shortest
/// round-trip formatting, so `parse_table(&write_table(l), _) == Ok(l)` for every table that
/// parses.
pub fn write_table(linac: &Linac) -> String {
    let number = |x: f64| format!("{x}");
    let mut out = COLUMNS.join(",");
    out.push('\n');
    for c in &linac.cavities {
        let (c2, c1, c0) = match c.q_curve {
            Some(q) => (number(q.c2), number(q.c1), number(q.c0)),
            None => (String::new(), String::new(), String::new()),
        };
        let (slope, offset) = match c.trip {
            Some(t) => (number(t.slope), number(t.offset)),
            None => (String::new(), String::new()),
        };
        let fields = [
            quote_id(&c.id),
            c.kind.name().to_string(),
            number(c.length),
            number(c.shunt_impedance),
            number(c.q0),
            c2,
            c1,
            c0,
            slope,
            offset,
            number(c.max_gset),
            c.ops_gset_max.map(number).unwrap_or_default(),
        ];
        out.push_str(&fields.join(","));
        out.push('\n');
    }
    out
}

/// Quote an id that the reader would otherwise split, or take for a comment.
fn quote_id(id: &str) -> String {
    if id.contains([',', '"', '\n', '\r']) || id.starts_with('#') {
        format!("\"{}\"", id.replace('"', "\"\""))
    } else {
        id.to_string()
    }
}

/// Stable 64-bit hash of a linac's parameters: FNV-1a over [`write_table`]'s text. It depends
/// only on the values (through their shortest round-trip decimal form), not on the platform,
/// the compiler or the order of hash maps, so actor, learner and env-server processes on any
/// machine agree. It changes only if `write_table`'s format changes, which the tests pin.
pub fn table_hash(linac: &Linac) -> u64 {
    fnv1a64(write_table(linac).as_bytes())
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    const OFFSET_BASIS: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    bytes
        .iter()
        .fold(OFFSET_BASIS, |h, &b| (h ^ u64::from(b)).wrapping_mul(PRIME))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const HEADER: &str = "cavity_id,type,length,shunt_impedance,Q0,c2,c1,c0,trip_slope,trip_offset,max_gset,ops_gset_max";
    const GOOD_ROW: &str = "A-1,C20,0.5,960,5e9,-3e7,0,5e9,1.5,7,6,5.5";

    /// A table of a good first row and then `row` (line 3).
    fn with_row(row: &str) -> String {
        format!("{HEADER}\n{GOOD_ROW}\n{row}\n")
    }

    fn refusal(text: &str) -> String {
        match parse_table(text, "t.csv") {
            Ok(l) => panic!("table was accepted: {l:?}"),
            Err(e) => e.to_string(),
        }
    }

    /// The message names the file, the line and the column.
    fn assert_refused(text: &str, line: u64, column: &str) {
        let msg = refusal(text);
        let want = format!("t.csv:{line}: column '{column}': ");
        assert!(msg.starts_with(&want), "wanted '{want}...', got '{msg}'");
    }

    #[test]
    fn reads_q_curve_constant_q_trip_and_bounds() {
        // Columns reordered, an unknown column, spaces, a comment and a blank line.
        let text = "# synthetic\n\
            type, cavity_id ,notes,length,shunt_impedance,Q0,c2,c1,c0,trip_slope,trip_offset,max_gset,ops_gset_max\n\
            C20,1L10-1,x,0.5,960,5.224e9,-3.9364e7,0,5.224e9,1.866,6.217,5.76,5.76\n\
            \n\
            C100, 2L22-8 ,,0.7,1241,8e9,,,,,,21,\n";
        let linac = parse_table(text, "t.csv").unwrap();
        assert_eq!(linac.len(), 2);
        let a = &linac.cavities[0];
        assert_eq!(a.id, "1L10-1");
        assert_eq!(a.kind, CavityType::C20);
        assert_eq!(
            a.q_curve,
            Some(QCurve {
                c2: -3.9364e7,
                c1: 0.0,
                c0: 5.224e9
            })
        );
        assert_eq!(
            a.trip,
            Some(TripModel {
                slope: 1.866,
                offset: 6.217
            })
        );
        assert_eq!((a.min_gradient(), a.max_gradient()), (3.0, 5.76));
        // Q-curve row: Q(5) = -3.9364e7 * 25 + 5.224e9.
        assert!((a.q(5.0) - (5.224e9 - 9.841e8)).abs() < 1.0);
        let b = &linac.cavities[1];
        assert_eq!(b.id, "2L22-8");
        assert_eq!(b.kind, CavityType::C100);
        assert_eq!((b.q_curve, b.trip, b.ops_gset_max), (None, None, None));
        // Constant-Q row, minimum 5 MV/m for C100, max_gset is the bound when ops is empty.
        assert_eq!((b.q(5.0), b.q(21.0)), (8e9, 8e9));
        assert_eq!((b.min_gradient(), b.max_gradient()), (5.0, 21.0));
        // A cavity without trip parameters never trips.
        assert_eq!(b.trip_rate(21.0), 0.0);
    }

    #[test]
    fn every_malformed_table_is_refused_with_file_line_and_column() {
        // Missing column (named at the header line).
        assert_refused(&HEADER.replace(",length", ""), 1, "length");
        assert_refused("", 1, "cavity_id");
        assert_refused(&format!("{HEADER},length\n{GOOD_ROW},1\n"), 1, "length");
        // Empty table: header only.
        assert_refused(&format!("{HEADER}\n"), 2, "cavity_id");
        // Unparsable and non-finite numbers.
        assert_refused(&with_row("A-2,C20,half,960,5e9,,,,,,6,"), 3, "length");
        assert_refused(&with_row("A-2,C20,0.5,960,5e9,,,,,,NaN,"), 3, "max_gset");
        assert_refused(
            &with_row("A-2,C20,0.5,inf,5e9,,,,,,6,"),
            3,
            "shunt_impedance",
        );
        assert_refused(
            &with_row("A-2,C20,0.5,960,5e9,,,,1e999,7,6,"),
            3,
            "trip_slope",
        );
        assert_refused(&with_row("A-2,C20,0.5,960,,,,,,,6,"), 3, "Q0");
        // Unknown type.
        assert_refused(&with_row("A-2,C30,0.5,960,5e9,,,,,,6,"), 3, "type");
        // Minimum ≥ maximum gradient (minimum 3 for C20, 5 for C75).
        assert_refused(&with_row("A-2,C20,0.5,960,5e9,,,,,,3,"), 3, "max_gset");
        assert_refused(
            &with_row("A-2,C75,0.5,960,5e9,,,,,,12,4.5"),
            3,
            "ops_gset_max",
        );
        assert_refused(&with_row("A-2,C75,0.5,960,5e9,,,,,,4.8,"), 3, "max_gset");
        // Operational maximum above the hardware maximum.
        assert_refused(
            &with_row("A-2,C20,0.5,960,5e9,,,,,,6,6.5"),
            3,
            "ops_gset_max",
        );
        // Non-positive length, shunt impedance, Q0.
        assert_refused(&with_row("A-2,C20,0,960,5e9,,,,,,6,"), 3, "length");
        assert_refused(
            &with_row("A-2,C20,0.5,-960,5e9,,,,,,6,"),
            3,
            "shunt_impedance",
        );
        assert_refused(&with_row("A-2,C20,0.5,960,0,,,,,,6,"), 3, "Q0");
        // Q(G) not positive somewhere on [3, 8]: at the top end (-1e9 * 64 + 5e10 < 0)...
        assert_refused(&with_row("A-2,C20,0.5,960,5e9,-1e9,0,5e10,,,8,"), 3, "c2");
        // ...and inside only: Q = 1e9 G² - 1e10 G + 2.49e10 is 3.9e9 at 3, 8.9e9 at 8,
        // but -1e8 at the vertex G = 5.
        assert_refused(
            &with_row("A-2,C20,0.5,960,5e9,1e9,-1e10,2.49e10,,,8,"),
            3,
            "c2",
        );
        // Partial Q-curve and lone trip parameters.
        assert_refused(&with_row("A-2,C20,0.5,960,5e9,-1e7,,5e9,,,6,"), 3, "c1");
        assert_refused(
            &with_row("A-2,C20,0.5,960,5e9,,,,1.2,,6,"),
            3,
            "trip_offset",
        );
        assert_refused(&with_row("A-2,C20,0.5,960,5e9,,,,,7,6,"), 3, "trip_slope");
        // Duplicate and empty cavity ids.
        assert_refused(&with_row("A-1,C20,0.5,960,5e9,,,,,,6,"), 3, "cavity_id");
        assert_refused(&with_row(",C20,0.5,960,5e9,,,,,,6,"), 3, "cavity_id");
        // A short row names the first missing required column; trailing optional cells may
        // be left off.
        assert_refused(&with_row("A-2,C20,0.5,960,5e9,,,,,"), 3, "max_gset");
        assert!(
            refusal(&with_row("A-2,C20,0.5,960,5e9,,,,,")).contains("row ends after 10 fields")
        );
        assert!(parse_table(&with_row("A-2,C20,0.5,960,5e9,,,,,,6"), "t.csv").is_ok());
        // Line numbers count comment and blank lines.
        assert_refused(
            &format!("# note\n{HEADER}\n\n{GOOD_ROW}\nA-2,C20,0,960,5e9,,,,,,6,\n"),
            5,
            "length",
        );
    }

    #[test]
    fn a_model_that_overflows_on_the_operating_range_is_refused_naming_the_row() {
        // exp(A + 1000 (6 − 7)) is 0 at the low end but inf at max_gset: trip = inf.
        let msg = refusal(&with_row("A-2,C20,0.5,960,5e9,,,,1000,-7,6,"));
        assert!(
            msg.starts_with("t.csv:3: column 'trip_slope': the model's trip rate is inf"),
            "{msg}"
        );
        // A shunt impedance so small that the heat overflows.
        let msg = refusal(&with_row("A-2,C20,0.5,1e-306,5e9,,,,,,6,"));
        assert!(
            msg.starts_with("t.csv:3: column 'shunt_impedance': the model's heat is inf"),
            "{msg}"
        );
        // A length whose energy gain overflows.
        let msg = refusal(&with_row("A-2,C20,1e308,960,5e9,,,,,,6,"));
        assert!(msg.starts_with("t.csv:3: column 'length'"), "{msg}");
        assert!(msg.contains("energy gain is inf"), "{msg}");
        // Heat finite at both ends (about 9e303 W) but not in between: Q(G) = G² − 8G +
        // 16.000001 stays positive, and at the heat's stationary point G = 2 c0 / −c1 ≈ 4 it
        // is 1e-6, where G² l / (R Q) overflows.
        let text = with_row("A-2,C20,1,1e-291,5e9,1,-8,16.000001,,,6,");
        let msg = refusal(&text);
        assert!(
            msg.starts_with("t.csv:3: column 'shunt_impedance'"),
            "{msg}"
        );
        assert!(msg.contains("heat is inf at G = 4.0000"), "{msg}");
        // Each cavity finite, the linac's sum not: named at the row where it overflows.
        let big = "A-2,C20,0.5,960,5e9,,,,1,-705.2,6,";
        let msg = refusal(&format!("{HEADER}\n{big}\n{}\n", big.replace("A-2", "A-3")));
        assert!(
            msg.starts_with("t.csv:3: the linac's trip rate summed over the cavities"),
            "{msg}"
        );
    }

    #[test]
    fn a_long_row_is_refused_with_file_and_line() {
        let msg = refusal(&with_row("A-2,C20,0.5,960,5e9,,,,,,6,,extra"));
        assert!(msg.starts_with("t.csv:3: row has 13 fields"), "{msg}");
    }

    #[test]
    fn read_table_names_the_file() {
        let dir = std::env::temp_dir().join(format!("lcrl-table-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let missing = dir.join("absent.csv");
        let msg = read_table(&missing).unwrap_err().to_string();
        assert!(msg.starts_with(&missing.display().to_string()), "{msg}");
        let bad = dir.join("bad.csv");
        std::fs::write(&bad, with_row("A-2,C20,0,960,5e9,,,,,,6,")).unwrap();
        let msg = read_table(&bad).unwrap_err().to_string();
        assert!(
            msg.starts_with(&format!("{}:3: column 'length'", bad.display())),
            "{msg}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn write_uses_the_spec_columns_and_shortest_numbers() {
        let linac = Linac::new(vec![
            Cavity {
                id: "1L10-1".into(),
                kind: CavityType::C20,
                length: 0.5,
                shunt_impedance: 960.0,
                q0: 5.224e9,
                q_curve: Some(QCurve {
                    c2: -3.9364e7,
                    c1: 0.0,
                    c0: 5.224e9,
                }),
                trip: Some(TripModel {
                    slope: 1.866,
                    offset: 6.217,
                }),
                max_gset: 5.76,
                ops_gset_max: Some(5.76),
            },
            Cavity {
                id: "odd,\"id\"".into(),
                kind: CavityType::C100,
                length: 0.7,
                shunt_impedance: 1241.0,
                q0: 0.1 + 0.2,
                q_curve: None,
                trip: None,
                max_gset: 21.0,
                ops_gset_max: None,
            },
        ]);
        let want = format!(
            "{HEADER}\n\
             1L10-1,C20,0.5,960,5224000000,-39364000,0,5224000000,1.866,6.217,5.76,5.76\n\
             \"odd,\"\"id\"\"\",C100,0.7,1241,0.30000000000000004,,,,,,21,\n"
        );
        assert_eq!(write_table(&linac), want);
        assert_eq!(parse_table(&want, "t.csv").unwrap(), linac);
    }

    #[test]
    fn write_then_parse_is_exact() {
        let shipped = parse_table(include_str!("../tables/8d.csv"), "8d.csv").unwrap();
        assert_eq!(
            parse_table(&write_table(&shipped), "w.csv").unwrap(),
            shipped
        );

        // Random values with full-precision mantissas, and every optional column both ways.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let kinds = [
            CavityType::C20,
            CavityType::C50,
            CavityType::C75,
            CavityType::C100,
        ];
        let cavities = (0..200)
            .map(|i| {
                let kind = kinds[i % 4];
                let max_gset = kind.min_gradient() + rng.random_range(0.1..16.0);
                Cavity {
                    id: if i % 7 == 0 {
                        format!("#{i}")
                    } else {
                        format!("X{i}")
                    },
                    kind,
                    length: rng.random_range(0.1..1.0),
                    shunt_impedance: rng.random_range(500.0..1500.0),
                    q0: rng.random_range(1e9..1e10),
                    q_curve: (i % 2 == 0).then(|| QCurve {
                        c2: -rng.random_range(0.0..1e6),
                        c1: rng.random_range(-1e5..1e5),
                        c0: rng.random_range(4e9..9e9),
                    }),
                    trip: (i % 3 != 0).then(|| TripModel {
                        slope: rng.random_range(0.3..5.0),
                        offset: rng.random_range(0.0..25.0),
                    }),
                    max_gset,
                    ops_gset_max: (i % 5 != 0).then(|| max_gset - rng.random_range(0.0..0.05)),
                }
            })
            .collect();
        let linac = Linac::new(cavities);
        let text = write_table(&linac);
        assert_eq!(parse_table(&text, "w.csv").unwrap(), linac);
        assert_eq!(write_table(&parse_table(&text, "w.csv").unwrap()), text);
    }

    #[test]
    fn hash_is_fnv1a_of_the_written_table() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(fnv1a64(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x85944171f73967e8);
        let a = parse_table(&with_row("A-2,C20,0.5,960,5e9,,,,,,6,"), "t.csv").unwrap();
        assert_eq!(table_hash(&a), fnv1a64(write_table(&a).as_bytes()));
        // Same values written differently hash the same; one changed value does not.
        let b = parse_table(
            &with_row("A-2,C20,5e-1,960.0,5000000000,,,,,,6.0,"),
            "u.csv",
        )
        .unwrap();
        assert_eq!(table_hash(&a), table_hash(&b));
        let mut c = a.clone();
        c.cavities[1].max_gset = f64::from_bits(6.0f64.to_bits() + 1);
        assert_ne!(table_hash(&a), table_hash(&c));
    }
}
