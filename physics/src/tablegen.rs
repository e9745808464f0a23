//! The seeded generator of the synthetic `16d`, `32d` and `north-linac` cavity tables.
//!
//! Real per-cavity values are not public, so the project ships synthetic tables drawn from
//! physically plausible ranges and then calibrated so the paper's numbers stay comparable.
//! `docs/tables.md` gives the ranges and describes the result; `examples/generate_tables.rs` writes the CSVs, and a test checks that the
//! checked-in files are exactly what this module produces.
//!
//! Per cavity, in cryomodule order (one type per cryomodule, eight cavities each):
//! - maximum gradient `max ~ U[type range]` (C20/C50 4–12, C75 9–15, C100 15–21 MV/m),
//!   rounded to 0.01 MV/m; `ops_gset_max = max_gset`;
//! - `Q0 = centre · (1 + q_spread · U[−1, 1])` with the type's centre (C20/C50 5.5e9,
//!   C75 6.5e9, C100 7.5e9), and a Q-curve with a Q-slope like the 8d table's:
//!   `c0 = Q0`, `c1 = 0`, `c2 = −q_slope · Q0 / max²` (Q falls by `q_slope` at `max`);
//! - R/Q per metre 960 Ω/m (C100: 868.9 Ω per 0.7 m cavity, 1241 Ω/m); length 0.5 m
//!   (C100 0.7 m);
//! - trip slope `B ~ U[trip_slope]`, offset `F = max + U[trip_offset]`.
//!
//! Then `bypassed` cavities are removed (drawn from the same generator), and the table is
//! calibrated with two factors, both closed-form once the uncalibrated optimum is known:
//! scaling every Q by `s` divides every heat by `s` without moving the optimum, so
//! `s = H_min,raw / H_min,target`; shifting every offset to `F_i − d / B_i` multiplies every
//! trip rate by `e^d`, so `d = ln(T_min,target / T_min,raw)`. Values are rounded to the
//! precision of the 8d table (4 significant digits for Q0 and B, 5 for c2, 0.001 MV/m for F),
//! and the calibration reported is that of the rounded table.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cavity::{Cavity, CavityType, Linac, QCurve, TripModel};
use crate::optimum::{Configuration, OptimumError, Weights, minimise};
use crate::problem::Problem;

/// Where a generated table must land: the targets of the spec's calibration table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Targets {
    /// Minimum heat, W (hit within 1 %).
    pub min_heat: f64,
    /// Minimum trip rate, /h (hit within 1 %).
    pub min_trip: f64,
    /// Range for the trip rate at the minimum-heat configuration, /h.
    pub trip_at_min_heat: (f64, f64),
    /// Range for the heat at the minimum-trip configuration, W.
    pub heat_at_min_trip: (f64, f64),
}

/// Everything that defines one synthetic table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableSpec {
    pub problem: &'static str,
    pub seed: u64,
    /// Zone number of the first cryomodule: ids are `1L{zone:02}-{cavity}`.
    pub first_zone: u32,
    /// One type per cryomodule of eight cavities, in beam order.
    pub cryomodules: &'static [CavityType],
    /// Cavities removed from the table (bypassed), drawn at random.
    pub bypassed: usize,
    /// Range of the trip slopes B, 1/(MV/m).
    pub trip_slope: (f64, f64),
    /// Range of `F − max`, MV/m.
    pub trip_offset: (f64, f64),
    /// Relative half-width of the Q0 draw around the type's centre.
    pub q_spread: f64,
    /// Fraction by which Q falls from G = 0 to the maximum gradient.
    pub q_slope: f64,
    pub targets: Targets,
}

/// Cavities per cryomodule.
pub const CAVITIES_PER_CRYOMODULE: usize = 8;

use CavityType::{C20, C50, C75, C100};

/// The three generated tables. Ranges are the spec's (B ∈ [0.3, 5], F − max ∈ [−0.5, 3]) with
/// the Q0 spread widened to ±50 %, as in the spec's north-linac note; the spread of a draw's
/// trade-off then depends on the seed alone, and each seed is the first from 0 whose
/// calibrated table meets its targets ([`find_seed`], checked by a test). The two
/// calibration factors follow from the targets.
pub const TABLE_SPECS: &[TableSpec] = &[
    TableSpec {
        problem: "16d",
        seed: 425,
        first_zone: 11,
        cryomodules: &[C20, C50],
        bypassed: 0,
        trip_slope: (0.3, 5.0),
        trip_offset: (-0.5, 3.0),
        q_spread: 0.5,
        q_slope: 0.25,
        targets: Targets {
            min_heat: 87.5,
            min_trip: 0.0068,
            trip_at_min_heat: (0.35, 1.4),
            heat_at_min_trip: (125.0, 140.0),
        },
    },
    TableSpec {
        problem: "32d",
        seed: 140,
        first_zone: 11,
        cryomodules: &[C20, C50, C50, C75],
        bypassed: 0,
        trip_slope: (0.3, 5.0),
        trip_offset: (-0.5, 3.0),
        q_spread: 0.5,
        q_slope: 0.25,
        targets: Targets {
            min_heat: 261.0,
            min_trip: 0.0078,
            trip_at_min_heat: (0.5, 2.0),
            heat_at_min_trip: (330.0, 365.0),
        },
    },
    TableSpec {
        problem: "north-linac",
        seed: 0,
        first_zone: 2,
        cryomodules: &[
            C20, C20, C20, C50, C20, C50, C20, C20, C50, C20, C50, C20, C20, C50, C50, C20, C75,
            C75, C75, C75, C100, C100, C100, C100, C100,
        ],
        bypassed: 3,
        trip_slope: (0.3, 5.0),
        trip_offset: (-0.5, 3.0),
        q_spread: 0.5,
        q_slope: 0.25,
        targets: Targets {
            min_heat: 2400.0,
            min_trip: 0.48,
            trip_at_min_heat: (4.0, 10.0),
            heat_at_min_trip: (2600.0, 2800.0),
        },
    },
];

/// The generator spec of a problem, if its table is generated (8d's is the spec's own).
pub fn table_spec(problem: &str) -> Option<&'static TableSpec> {
    TABLE_SPECS.iter().find(|s| s.problem == problem)
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TableGenError {
    #[error("{problem}: not a CEBAF problem")]
    UnknownProblem { problem: String },
    #[error("{problem}: the generated table has {got} cavities, the problem {expected}")]
    WrongCount {
        problem: String,
        expected: usize,
        got: usize,
    },
    #[error("{problem}: {source}")]
    Optimum {
        problem: String,
        #[source]
        source: OptimumError,
    },
    #[error(
        "{problem}: calibration factor {name} = {value} is unusable (Q scale: finite and positive; trip shift: finite)"
    )]
    BadFactor {
        problem: String,
        name: &'static str,
        value: f64,
    },
}

/// The two calibration factors and the optimum of the calibrated (rounded) table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// Every Q multiplied by this (heat divided by it).
    pub q_scale: f64,
    /// Every trip offset moved to `F − trip_shift / B` (trip rate multiplied by `e^shift`).
    pub trip_shift: f64,
    /// Minimum heat before calibration, W, and the trip rate there, /h.
    pub raw_min_heat: f64,
    pub raw_trip_at_min_heat: f64,
    /// Minimum trip rate before calibration, /h, and the heat there, W.
    pub raw_min_trip: f64,
    pub raw_heat_at_min_trip: f64,
    /// The calibrated table's minimum heat, W, with the trip rate (/h) and energy (MeV) there.
    pub min_heat: f64,
    pub trip_at_min_heat: f64,
    pub energy_at_min_heat: f64,
    /// The calibrated table's minimum trip rate, /h, with the heat (W) and energy (MeV) there.
    pub min_trip: f64,
    pub heat_at_min_trip: f64,
    pub energy_at_min_trip: f64,
}

impl Calibration {
    /// Whether the calibrated optimum meets `targets`: both minima within 1 %, the other ends
    /// inside their ranges.
    pub fn meets(&self, targets: &Targets) -> bool {
        let within = |x: f64, target: f64| ((x - target) / target).abs() <= 0.01;
        let inside = |x: f64, (lo, hi): (f64, f64)| lo <= x && x <= hi;
        within(self.min_heat, targets.min_heat)
            && within(self.min_trip, targets.min_trip)
            && inside(self.trip_at_min_heat, targets.trip_at_min_heat)
            && inside(self.heat_at_min_trip, targets.heat_at_min_trip)
    }
}

/// Round to `digits` significant digits. Dividing by an exact power of ten gives the double
/// nearest the decimal, so the shortest printed form is the rounded one.
fn round_significant(x: f64, digits: i32) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let exponent = digits - 1 - x.abs().log10().floor() as i32;
    round_decimals(x, exponent)
}

/// Round to `decimals` places after the point (negative: before it).
fn round_decimals(x: f64, decimals: i32) -> f64 {
    if decimals >= 0 {
        let p = 10f64.powi(decimals);
        (x * p).round() / p
    } else {
        let p = 10f64.powi(-decimals);
        (x / p).round() * p
    }
}

/// The type's ranges: (length m, R/Q per metre Ω/m, Q0 centre, max gradient range MV/m).
fn type_ranges(kind: CavityType) -> (f64, f64, f64, (f64, f64)) {
    match kind {
        C20 | C50 => (0.5, 960.0, 5.5e9, (4.0, 12.0)),
        C75 => (0.5, 960.0, 6.5e9, (9.0, 15.0)),
        // 868.9 Ω per 0.7 m cavity.
        C100 => (0.7, round_significant(868.9 / 0.7, 4), 7.5e9, (15.0, 21.0)),
    }
}

/// A cavity's Q-curve and Q0 for a given Q0, rounded as the table prints them.
fn q_columns(q0: f64, q_slope: f64, max: f64) -> (f64, QCurve) {
    let q0 = round_significant(q0, 4);
    let c2 = round_significant(-q_slope * q0 / (max * max), 5);
    (
        q0,
        QCurve {
            c2,
            c1: 0.0,
            c0: q0,
        },
    )
}

/// Draw the uncalibrated table.
pub fn draw(spec: &TableSpec) -> Linac {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut cavities = Vec::with_capacity(spec.cryomodules.len() * CAVITIES_PER_CRYOMODULE);
    for (m, &kind) in spec.cryomodules.iter().enumerate() {
        let zone = spec.first_zone + m as u32;
        let (length, shunt, q_centre, (max_lo, max_hi)) = type_ranges(kind);
        for k in 1..=CAVITIES_PER_CRYOMODULE {
            let max = round_decimals(rng.random_range(max_lo..=max_hi), 2);
            let q0 = q_centre * (1.0 + spec.q_spread * rng.random_range(-1.0..=1.0));
            let (q0, q_curve) = q_columns(q0, spec.q_slope, max);
            let slope =
                round_significant(rng.random_range(spec.trip_slope.0..=spec.trip_slope.1), 4);
            let offset = round_decimals(
                max + rng.random_range(spec.trip_offset.0..=spec.trip_offset.1),
                3,
            );
            cavities.push(Cavity {
                id: format!("1L{zone:02}-{k}"),
                kind,
                length,
                shunt_impedance: shunt,
                q0,
                q_curve: Some(q_curve),
                trip: Some(TripModel { slope, offset }),
                max_gset: max,
                ops_gset_max: Some(max),
            });
        }
    }
    for _ in 0..spec.bypassed.min(cavities.len()) {
        let i = rng.random_range(0..cavities.len());
        cavities.remove(i);
    }
    Linac::new(cavities)
}

/// Apply the two calibration factors, rounding as the table prints.
fn calibrate(linac: &Linac, spec: &TableSpec, q_scale: f64, trip_shift: f64) -> Linac {
    let cavities = linac
        .cavities
        .iter()
        .map(|c| {
            let (q0, q_curve) = q_columns(c.q0 * q_scale, spec.q_slope, c.max_gset);
            let trip = c.trip.map(|t| TripModel {
                slope: t.slope,
                offset: round_decimals(t.offset - trip_shift / t.slope, 3),
            });
            Cavity {
                q0,
                q_curve: Some(q_curve),
                trip,
                ..c.clone()
            }
        })
        .collect();
    Linac::new(cavities)
}

/// The minimum-heat and minimum-trip configurations of `linac` in the problem's band.
fn ends(problem: &Problem, linac: &Linac) -> Result<(Configuration, Configuration), TableGenError> {
    let band = problem.band();
    let wrap = |source| TableGenError::Optimum {
        problem: problem.name.to_string(),
        source,
    };
    let heat = minimise(linac, (band.lower, band.upper), Weights::HEAT).map_err(wrap)?;
    let trip = minimise(linac, (band.lower, band.upper), Weights::TRIP).map_err(wrap)?;
    Ok((heat, trip))
}

/// Generate the calibrated table of `spec`, with the calibration it needed.
pub fn generate(spec: &TableSpec) -> Result<(Linac, Calibration), TableGenError> {
    let problem = Problem::by_name(spec.problem).map_err(|_| TableGenError::UnknownProblem {
        problem: spec.problem.to_string(),
    })?;
    let raw = draw(spec);
    if raw.len() != problem.cavities {
        return Err(TableGenError::WrongCount {
            problem: spec.problem.to_string(),
            expected: problem.cavities,
            got: raw.len(),
        });
    }
    let (raw_heat, raw_trip) = ends(problem, &raw)?;
    let (raw_min_heat, raw_min_trip) = (raw_heat.heat, raw_trip.trip);
    let q_scale = raw_min_heat / spec.targets.min_heat;
    let trip_shift = (spec.targets.min_trip / raw_min_trip).ln();
    for (name, value, ok) in [
        ("q_scale", q_scale, q_scale.is_finite() && q_scale > 0.0),
        ("trip_shift", trip_shift, trip_shift.is_finite()),
    ] {
        if !ok {
            return Err(TableGenError::BadFactor {
                problem: spec.problem.to_string(),
                name,
                value,
            });
        }
    }
    let linac = calibrate(&raw, spec, q_scale, trip_shift);
    let (heat, trip) = ends(problem, &linac)?;
    Ok((
        linac,
        Calibration {
            q_scale,
            trip_shift,
            raw_min_heat,
            raw_trip_at_min_heat: raw_heat.trip,
            raw_min_trip,
            raw_heat_at_min_trip: raw_trip.heat,
            min_heat: heat.heat,
            trip_at_min_heat: heat.trip,
            energy_at_min_heat: heat.energy,
            min_trip: trip.trip,
            heat_at_min_trip: trip.heat,
            energy_at_min_trip: trip.energy,
        },
    ))
}

/// The first seed in `seeds` whose calibrated table meets `spec`'s targets, with its table
/// and calibration. A draw whose bounds cannot reach the energy band does not meet them;
/// other errors (an unknown problem, a wrong cavity count) are the spec's and are returned.
pub fn find_seed(
    spec: &TableSpec,
    seeds: impl IntoIterator<Item = u64>,
) -> Result<Option<(u64, Linac, Calibration)>, TableGenError> {
    for seed in seeds {
        let candidate = TableSpec { seed, ..*spec };
        match generate(&candidate) {
            Ok((linac, calibration)) if calibration.meets(&spec.targets) => {
                return Ok(Some((seed, linac, calibration)));
            }
            Ok(_) | Err(TableGenError::Optimum { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(None)
}

/// The CSV file as shipped: a comment saying the table is synthetic and how it was made,
/// then [`write_table`](crate::table::write_table)'s text.
pub fn table_file(spec: &TableSpec, linac: &Linac, calibration: &Calibration) -> String {
    format!(
        "# Synthetic {} table (not measured values): seed {}, Q scale {:.6}, trip shift {:.6}.\n\
         # Generated by `cargo run -p lcrl-physics --example generate_tables`; see docs/tables.md.\n{}",
        spec.problem,
        spec.seed,
        calibration.q_scale,
        calibration.trip_shift,
        crate::table::write_table(linac)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optimum::reference_optimum;
    use crate::table::parse_table;

    fn checked_in(problem: &str) -> &'static str {
        match problem {
            "16d" => include_str!("../tables/16d.csv"),
            "32d" => include_str!("../tables/32d.csv"),
            "north-linac" => include_str!("../tables/north-linac.csv"),
            _ => panic!("no generated table for {problem}"),
        }
    }

    #[test]
    fn checked_in_tables_are_exactly_what_the_generator_writes() {
        for spec in TABLE_SPECS {
            let (linac, calibration) = generate(spec).unwrap();
            let text = table_file(spec, &linac, &calibration);
            assert!(
                text == checked_in(spec.problem),
                "{}: rerun the generate_tables example",
                spec.problem
            );
            // And the file reads back as the generated linac.
            assert_eq!(parse_table(&text, spec.problem).unwrap(), linac);
        }
    }

    /// The spec's calibration table, written out here rather than taken from `TABLE_SPECS`.
    fn spec_targets() -> [(&'static str, Targets); 3] {
        let t = |min_heat, min_trip, trip_at_min_heat, heat_at_min_trip| Targets {
            min_heat,
            min_trip,
            trip_at_min_heat,
            heat_at_min_trip,
        };
        [
            ("16d", t(87.5, 0.0068, (0.35, 1.4), (125.0, 140.0))),
            ("32d", t(261.0, 0.0078, (0.5, 2.0), (330.0, 365.0))),
            (
                "north-linac",
                t(2400.0, 0.48, (4.0, 10.0), (2600.0, 2800.0)),
            ),
        ]
    }

    #[test]
    fn shipped_tables_meet_the_calibration_targets() {
        for (name, want) in spec_targets() {
            let problem = Problem::by_name(name).unwrap();
            let linac = problem.shipped_table().unwrap();
            assert_eq!(linac.len(), problem.cavities);
            let r = reference_optimum(problem, &linac, 0).unwrap();
            let within = |x: f64, target: f64| ((x - target) / target).abs() < 0.01;
            let inside = |x: f64, (lo, hi): (f64, f64)| lo <= x && x <= hi;
            assert!(
                within(r.min_heat.heat, want.min_heat),
                "{name}: {:?}",
                r.min_heat
            );
            assert!(
                within(r.min_trip.trip, want.min_trip),
                "{name}: {:?}",
                r.min_trip
            );
            assert!(
                inside(r.min_heat.trip, want.trip_at_min_heat),
                "{name}: {:?}",
                r.min_heat
            );
            assert!(
                inside(r.min_trip.heat, want.heat_at_min_trip),
                "{name}: {:?}",
                r.min_trip
            );
            // The generator's own copy of the targets is the spec's.
            assert_eq!(table_spec(name).unwrap().targets, want);
        }
    }

    #[test]
    fn each_seed_is_the_first_that_meets_its_targets() {
        for spec in TABLE_SPECS {
            let found = find_seed(spec, 0..=spec.seed)
                .unwrap()
                .map(|(seed, ..)| seed);
            assert_eq!(found, Some(spec.seed), "{}", spec.problem);
        }
    }

    /// The premise of the closed-form calibration: Q × s divides heat by s and keeps the
    /// minimum-heat configuration; F − d/B multiplies trip by e^d and keeps the minimum-trip one.
    #[test]
    fn the_two_scalings_are_exact() {
        let spec = table_spec("16d").unwrap();
        let problem = Problem::by_name("16d").unwrap();
        let band = (problem.band().lower, problem.band().upper);
        let raw = draw(spec);
        let (s, d) = (0.8, 0.7);
        let mut scaled = raw.clone();
        for c in &mut scaled.cavities {
            c.q0 *= s;
            c.q_curve = c.q_curve.map(|q| QCurve {
                c2: q.c2 * s,
                c1: q.c1 * s,
                c0: q.c0 * s,
            });
            c.trip = c.trip.map(|t| TripModel {
                slope: t.slope,
                offset: t.offset - d / t.slope,
            });
        }
        let (h0, h1) = (
            minimise(&raw, band, Weights::HEAT).unwrap(),
            minimise(&scaled, band, Weights::HEAT).unwrap(),
        );
        assert!((h1.heat * s - h0.heat).abs() < 1e-9 * h0.heat);
        let (t0, t1) = (
            minimise(&raw, band, Weights::TRIP).unwrap(),
            minimise(&scaled, band, Weights::TRIP).unwrap(),
        );
        assert!((t1.trip - t0.trip * d.exp()).abs() < 1e-9 * t1.trip);
        for (a, b) in h0
            .gradients
            .iter()
            .zip(&h1.gradients)
            .chain(t0.gradients.iter().zip(&t1.gradients))
        {
            assert!((a - b).abs() < 1e-7, "{a} vs {b}");
        }
    }

    #[test]
    fn draws_follow_the_documented_ranges() {
        for spec in TABLE_SPECS {
            let linac = draw(spec);
            let problem = Problem::by_name(spec.problem).unwrap();
            assert_eq!(linac.len(), spec.cryomodules.len() * 8 - spec.bypassed);
            assert_eq!(linac.len(), problem.cavities);
            for c in &linac.cavities {
                let (max_range, q_centre, length, shunt) = match c.kind {
                    C20 | C50 => ((4.0, 12.0), 5.5e9, 0.5, 960.0),
                    C75 => ((9.0, 15.0), 6.5e9, 0.5, 960.0),
                    C100 => ((15.0, 21.0), 7.5e9, 0.7, 1241.0),
                };
                assert!(
                    max_range.0 <= c.max_gset && c.max_gset <= max_range.1,
                    "{}",
                    c.id
                );
                assert_eq!(c.ops_gset_max, Some(c.max_gset));
                assert_eq!((c.length, c.shunt_impedance), (length, shunt));
                let spread = (c.q0 / q_centre - 1.0).abs();
                assert!(spread <= spec.q_spread + 1e-3, "{}: Q0 {}", c.id, c.q0);
                // Q falls by a quarter from 0 to the maximum gradient.
                assert!((c.q(c.max_gset) / c.q0 - 0.75).abs() < 1e-3, "{}", c.id);
                let t = c.trip.unwrap();
                assert!((0.3..=5.0).contains(&t.slope), "{}: B {}", c.id, t.slope);
                let f = t.offset - c.max_gset;
                assert!(
                    (-0.5 - 1e-9..=3.0 + 1e-9).contains(&f),
                    "{}: F − max {f}",
                    c.id
                );
            }
            // Ids name zone and cavity: `1L11-1` .. in beam order, cryomodule types constant.
            let first = format!("1L{:02}-1", spec.first_zone);
            if spec.bypassed == 0 {
                assert_eq!(linac.cavities[0].id, first);
            }
            for c in &linac.cavities {
                let (zone, k) = c.id.strip_prefix("1L").unwrap().split_once('-').unwrap();
                let m = zone.parse::<u32>().unwrap() - spec.first_zone;
                assert_eq!(c.kind, spec.cryomodules[m as usize], "{}", c.id);
                assert!((1..=8).contains(&k.parse::<u32>().unwrap()));
            }
            // The band can be reached inside the bounds.
            let lows: Vec<f64> = linac.cavities.iter().map(|c| c.min_gradient()).collect();
            let highs: Vec<f64> = linac.cavities.iter().map(|c| c.max_gradient()).collect();
            assert!(linac.energy(&lows) < problem.band().lower);
            assert!(linac.energy(&highs) > problem.band().upper);
        }
        // The north linac's 200 cavities less 3 bypassed: three ids are missing.
        let north = draw(table_spec("north-linac").unwrap());
        let ids: std::collections::HashSet<&str> =
            north.cavities.iter().map(|c| c.id.as_str()).collect();
        let missing = (2..=26)
            .flat_map(|z| (1..=8).map(move |k| format!("1L{z:02}-{k}")))
            .filter(|id| !ids.contains(id.as_str()))
            .count();
        assert_eq!(missing, 3);
    }

    #[test]
    fn rounding_keeps_the_printed_digits() {
        assert_eq!(round_significant(5.22449e9, 4), 5.224e9);
        assert_eq!(round_significant(-3.936449e7, 5), -3.9364e7);
        assert_eq!(round_significant(1.86649, 4), 1.866);
        assert_eq!(round_decimals(6.21749, 3), 6.217);
        assert_eq!(format!("{}", round_decimals(5.7649, 2)), "5.76");
        assert_eq!(round_significant(0.0, 3), 0.0);
    }
}
