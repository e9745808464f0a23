//! The reference optimum: the best configurations the analytic model allows.
//!
//! This is the yardstick every agent result is reported against ("gap to optimum"). It needs
//! the model — every cavity's Q-curve, trip parameters and bounds — which a real machine does
//! not give; on a machine only the agents run, and this module can at best be fed a fitted
//! table.
//!
//! The problem is separable:
//!
//! minimise `Σ_i f_i(G_i)` subject to `E_min ≤ Σ_i l_i G_i ≤ E_max`, `min_i ≤ G_i ≤ max_i`,
//!
//! with `f_i` the cavity's heat, its trip rate, or a weighted sum of the two. Each `f_i` is
//! convex on its bounds for every shipped table (checked in the tests, and refused at run
//! time for heat terms where it fails), so the Lagrangian dual is exact: for a multiplier `λ`
//! each `G_i` minimises `f_i(G) − λ l_i G` on its own interval (a 1-D root of
//! `f_i'(G) = λ l_i`, found by safeguarded Newton), and a bisection on `λ` puts the energy on
//! the active edge of the band (or `λ = 0` when the unconstrained minimum already lies in it).
//! The bounds and the band are hard constraints: the answer satisfies both exactly.

use crate::cavity::{Cavity, Linac};
use crate::problem::Problem;

/// How far inside the active edge the solution is placed, relative to the band's magnitude,
/// so that round-off in the energy sum never puts it outside.
const EDGE_MARGIN: f64 = 1e-12;
/// Outer (multiplier) bisection steps: enough to shrink any bracket to adjacent floats.
const LAMBDA_STEPS: usize = 400;
/// Inner (per-cavity) Newton/bisection steps; Newton converges in a handful.
const GRADIENT_STEPS: usize = 200;
/// Points per cavity at which heat convexity is checked before optimising.
const CONVEXITY_POINTS: usize = 33;
/// Weight given to the other objective at the ends of the front, so the end points are
/// Pareto optimal rather than only weakly so (a cavity that never trips, say).
const FRONT_END_WEIGHT: f64 = 1e-6;

/// Why no optimum could be computed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OptimumError {
    #[error("the linac has no cavities")]
    EmptyLinac,
    #[error("energy band [{lower}, {upper}] MeV is not a finite, ordered interval")]
    BadBand { lower: f64, upper: f64 },
    #[error(
        "energy band [{lower}, {upper}] MeV cannot be reached: the gradient bounds allow \
         [{reach_min}, {reach_max}] MeV"
    )]
    Infeasible {
        lower: f64,
        upper: f64,
        reach_min: f64,
        reach_max: f64,
    },
    #[error(
        "weights must be finite and non-negative, not both zero, with positive spans \
         (heat {heat}, trip {trip}, spans {heat_span}, {trip_span})"
    )]
    BadWeights {
        heat: f64,
        trip: f64,
        heat_span: f64,
        trip_span: f64,
    },
    #[error("cavity {id}: {reason}")]
    BadCavity { id: String, reason: String },
}

/// Weights of the objective `heat · H / heat_span + trip · T / trip_span`.
///
/// With the spans of a problem's hypervolume box (`H_ref − H_ideal`, `T_ref − T_ideal`) this
/// is `heat · Ĥ + trip · T̂` up to a constant, i.e. the normalised objectives of the spec; the
/// `multi` objective is `Weights::normalised(0.5, 0.5, ..)`. For a single objective the spans
/// do not matter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weights {
    pub heat: f64,
    pub trip: f64,
    /// Divides the heat (W) before weighting.
    pub heat_span: f64,
    /// Divides the trip rate (/h) before weighting.
    pub trip_span: f64,
}

impl Weights {
    /// Heat alone.
    pub const HEAT: Weights = Weights {
        heat: 1.0,
        trip: 0.0,
        heat_span: 1.0,
        trip_span: 1.0,
    };
    /// Trip rate alone.
    pub const TRIP: Weights = Weights {
        heat: 0.0,
        trip: 1.0,
        heat_span: 1.0,
        trip_span: 1.0,
    };

    /// Weights on the normalised objectives `Ĥ = (H − H_ideal)/(H_ref − H_ideal)` and `T̂`;
    /// `hv_ideal` and `hv_ref` are `[H, T]` corners of the problem's hypervolume box.
    pub fn normalised(heat: f64, trip: f64, hv_ideal: [f64; 2], hv_ref: [f64; 2]) -> Self {
        Weights {
            heat,
            trip,
            heat_span: hv_ref[0] - hv_ideal[0],
            trip_span: hv_ref[1] - hv_ideal[1],
        }
    }

    /// Coefficients on raw heat and raw trip rate.
    fn coefficients(&self) -> Result<(f64, f64), OptimumError> {
        let bad = || OptimumError::BadWeights {
            heat: self.heat,
            trip: self.trip,
            heat_span: self.heat_span,
            trip_span: self.trip_span,
        };
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        let span_ok = |x: f64| x.is_finite() && x > 0.0;
        if !ok(self.heat)
            || !ok(self.trip)
            || !span_ok(self.heat_span)
            || !span_ok(self.trip_span)
            || (self.heat == 0.0 && self.trip == 0.0)
        {
            return Err(bad());
        }
        Ok((self.heat / self.heat_span, self.trip / self.trip_span))
    }
}

/// One configuration of the linac and what the model says of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Configuration {
    /// MV/m, one per cavity.
    pub gradients: Vec<f64>,
    /// The same gradients as normalised actions in [−1, 1].
    pub actions: Vec<f64>,
    /// MeV.
    pub energy: f64,
    /// W.
    pub heat: f64,
    /// Per hour.
    pub trip: f64,
}

impl Configuration {
    /// Evaluate the model at `gradients`.
    pub fn evaluate(linac: &Linac, gradients: Vec<f64>) -> Self {
        Configuration {
            actions: linac.actions_from_gradients(&gradients),
            energy: linac.energy(&gradients),
            heat: linac.heat(&gradients),
            trip: linac.trip_rate(&gradients),
            gradients,
        }
    }
}

/// One cavity's share of the objective, `a · heat(G) + b · trip(G)` on `[lo, hi]`.
struct Term<'a> {
    cavity: &'a Cavity,
    heat_weight: f64,
    trip_weight: f64,
    lo: f64,
    hi: f64,
}

impl Term<'_> {
    /// `(heat', heat'')` at `g`, from `h = k G² / Q(G)` with `k = l · 1e12 / R`.
    fn heat_derivatives(&self, g: f64) -> (f64, f64) {
        let c = self.cavity;
        let k = c.length * 1e12 / c.shunt_impedance;
        let (q, dq, ddq) = match c.q_curve {
            Some(qc) => (
                qc.c2 * g * g + qc.c1 * g + qc.c0,
                2.0 * qc.c2 * g + qc.c1,
                2.0 * qc.c2,
            ),
            None => (c.q0, 0.0, 0.0),
        };
        let num = 2.0 * g * q - g * g * dq;
        let first = k * num / (q * q);
        let second = k * ((2.0 * q - g * g * ddq) * q - 2.0 * dq * num) / (q * q * q);
        (first, second)
    }

    /// `(trip', trip'')` at `g`: the rate is `3600 exp(A + B (G − F))`.
    fn trip_derivatives(&self, g: f64) -> (f64, f64) {
        match self.cavity.trip {
            Some(t) => {
                let rate = self.cavity.trip_rate(g);
                (t.slope * rate, t.slope * t.slope * rate)
            }
            None => (0.0, 0.0),
        }
    }

    fn derivatives(&self, g: f64) -> (f64, f64) {
        let (mut d1, mut d2) = (0.0, 0.0);
        if self.heat_weight > 0.0 {
            let (h1, h2) = self.heat_derivatives(g);
            d1 += self.heat_weight * h1;
            d2 += self.heat_weight * h2;
        }
        if self.trip_weight > 0.0 {
            let (t1, t2) = self.trip_derivatives(g);
            d1 += self.trip_weight * t1;
            d2 += self.trip_weight * t2;
        }
        (d1, d2)
    }

    /// The gradient minimising `f(G) − mu G` on `[lo, hi]`. `f'` is non-decreasing (convex
    /// `f`), so the root of `f'(G) = mu` is bracketed and Newton steps are kept inside the
    /// bracket, falling back to bisection.
    fn argmin(&self, mu: f64) -> f64 {
        let (mut a, mut b) = (self.lo, self.hi);
        if self.derivatives(a).0 - mu >= 0.0 {
            return a;
        }
        if self.derivatives(b).0 - mu <= 0.0 {
            return b;
        }
        let mut g = 0.5 * (a + b);
        for _ in 0..GRADIENT_STEPS {
            let (d1, d2) = self.derivatives(g);
            let r = d1 - mu;
            if r == 0.0 {
                return g;
            }
            if r > 0.0 {
                b = g;
            } else {
                a = g;
            }
            let newton = g - r / d2;
            let next = if d2 > 0.0 && newton > a && newton < b {
                newton
            } else {
                0.5 * (a + b)
            };
            if (next - g).abs() <= 4.0 * f64::EPSILON * g.abs() || b - a <= f64::EPSILON * b {
                return next;
            }
            g = next;
        }
        g
    }
}

/// Check what the dual method relies on: positive lengths, ordered bounds, a positive Q and
/// a convex heat on the bounds.
fn check_cavity(c: &Cavity, heat_weight: f64) -> Result<(), OptimumError> {
    let bad = |reason: String| OptimumError::BadCavity {
        id: c.id.clone(),
        reason,
    };
    let (lo, hi) = (c.min_gradient(), c.max_gradient());
    if !(c.length.is_finite() && c.length > 0.0) {
        return Err(bad(format!("length {} is not positive", c.length)));
    }
    if !(lo.is_finite() && hi.is_finite() && lo < hi) {
        return Err(bad(format!("gradient bounds [{lo}, {hi}] are not ordered")));
    }
    if heat_weight > 0.0 && !(c.shunt_impedance.is_finite() && c.shunt_impedance > 0.0) {
        return Err(bad(format!(
            "shunt impedance {} is not positive",
            c.shunt_impedance
        )));
    }
    if let Some(t) = c.trip
        && !(t.slope.is_finite() && t.slope >= 0.0 && t.offset.is_finite())
    {
        return Err(bad(format!(
            "trip slope {} and offset {} must be finite, the slope non-negative",
            t.slope, t.offset
        )));
    }
    if heat_weight > 0.0 {
        let term = Term {
            cavity: c,
            heat_weight: 1.0,
            trip_weight: 0.0,
            lo,
            hi,
        };
        for k in 0..CONVEXITY_POINTS {
            let g = lo + (hi - lo) * k as f64 / (CONVEXITY_POINTS - 1) as f64;
            let q = c.q(g);
            if !(q.is_finite() && q > 0.0) {
                return Err(bad(format!("Q({g}) = {q} is not positive")));
            }
            let (h1, h2) = term.heat_derivatives(g);
            if !(h1.is_finite() && h2.is_finite() && h2 >= 0.0) {
                return Err(bad(format!(
                    "heat is not convex at {g} MV/m (second derivative {h2}); the reference \
                     optimiser needs a convex model"
                )));
            }
        }
    }
    Ok(())
}

/// Minimise the weighted objective over the gradient bounds and the energy band
/// `band = (E_min, E_max)` in MeV. The returned energy lies inside the band (on the active
/// edge, to within a relative 1e-12 on the inside).
pub fn minimise(
    linac: &Linac,
    band: (f64, f64),
    weights: Weights,
) -> Result<Configuration, OptimumError> {
    let (lower, upper) = band;
    if linac.is_empty() {
        return Err(OptimumError::EmptyLinac);
    }
    if !(lower.is_finite() && upper.is_finite() && lower <= upper) {
        return Err(OptimumError::BadBand { lower, upper });
    }
    let (heat_weight, trip_weight) = weights.coefficients()?;
    for c in &linac.cavities {
        check_cavity(c, heat_weight)?;
    }
    let terms: Vec<Term> = linac
        .cavities
        .iter()
        .map(|c| Term {
            cavity: c,
            heat_weight,
            trip_weight,
            lo: c.min_gradient(),
            hi: c.max_gradient(),
        })
        .collect();
    let lows: Vec<f64> = terms.iter().map(|t| t.lo).collect();
    let highs: Vec<f64> = terms.iter().map(|t| t.hi).collect();
    let (reach_min, reach_max) = (linac.energy(&lows), linac.energy(&highs));
    if upper < reach_min || lower > reach_max {
        return Err(OptimumError::Infeasible {
            lower,
            upper,
            reach_min,
            reach_max,
        });
    }

    let solve = |lambda: f64| -> Vec<f64> {
        terms
            .iter()
            .map(|t| t.argmin(lambda * t.cavity.length))
            .collect()
    };
    let unconstrained = solve(0.0);
    let e0 = linac.energy(&unconstrained);
    if (lower..=upper).contains(&e0) {
        return Ok(Configuration::evaluate(linac, unconstrained));
    }

    // Aim just inside the active edge (and never past the reachable range), so that
    // round-off in the energy sum cannot leave the band.
    let margin = (EDGE_MARGIN * lower.abs().max(upper.abs()).max(1.0)).min(0.5 * (upper - lower));
    let raise = e0 < lower;
    let target = if raise {
        (lower + margin).min(reach_max)
    } else {
        (upper - margin).max(reach_min)
    };
    // At λ = max f_i'(max_i)/l_i every cavity sits at its maximum (λ = min f_i'(min_i)/l_i:
    // at its minimum), so these bracket the multiplier. The widening covers round-off in
    // λ·l_i and flat terms (f' = 0), which only leave their lower bound for λ > 0.
    let widen = |x: f64| x.abs() * 1e-12 + f64::MIN_POSITIVE;
    let (mut lam_lo, mut lam_hi) = if raise {
        let top = terms
            .iter()
            .map(|t| t.derivatives(t.hi).0 / t.cavity.length)
            .fold(0.0_f64, f64::max);
        (0.0, top + widen(top))
    } else {
        let bottom = terms
            .iter()
            .map(|t| t.derivatives(t.lo).0 / t.cavity.length)
            .fold(0.0_f64, f64::min);
        (bottom - widen(bottom), 0.0)
    };
    let mut g_lo = solve(lam_lo);
    let mut g_hi = solve(lam_hi);
    for _ in 0..LAMBDA_STEPS {
        let mid = 0.5 * (lam_lo + lam_hi);
        if mid <= lam_lo || mid >= lam_hi {
            break;
        }
        let g = solve(mid);
        if linac.energy(&g) < target {
            lam_lo = mid;
            g_lo = g;
        } else {
            lam_hi = mid;
            g_hi = g;
        }
    }
    // Both ends minimise the Lagrangian at (almost) the same λ, so any mixture of them does
    // too; the mixture that meets the target energy is the constrained optimum. This also
    // covers cavities whose objective is flat (they jump between bounds at one λ).
    let (e_lo, e_hi) = (linac.energy(&g_lo), linac.energy(&g_hi));
    let t = if e_hi > e_lo {
        ((target - e_lo) / (e_hi - e_lo)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let gradients = g_lo
        .iter()
        .zip(&g_hi)
        .zip(&terms)
        .map(|((&a, &b), term)| (a + t * (b - a)).clamp(term.lo, term.hi))
        .collect();
    Ok(Configuration::evaluate(linac, gradients))
}

/// The reference optimum of one problem: both ends of the heat–trip trade-off, the `multi`
/// objective's optimum and a Pareto front.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceOptimum {
    /// Minimum heat.
    pub min_heat: Configuration,
    /// Minimum trip rate.
    pub min_trip: Configuration,
    /// Minimum of `0.5 (Ĥ + T̂)`, the `multi` objective, normalised by the problem's box.
    pub min_multi: Configuration,
    /// Pareto points (heat vs trip), sorted by increasing heat, none dominated by another.
    pub front: Vec<Configuration>,
}

/// Compute the reference optimum of `problem` on `linac` (its shipped table or a real one),
/// with the band `|E − E_target| ≤ δE`.
///
/// The front comes from `front_points` weighted sums `w Ĥ' + (1 − w) T̂'`, with `w` evenly
/// spaced over [0, 1] (the ends nudged by 1e-6 so every point is Pareto optimal) and the
/// objectives scaled by the span between the two ends of the trade-off, so the points spread
/// over the whole front. Points that coincide or are dominated are dropped, so the front may
/// hold fewer than `front_points`; `front_points = 1` gives the `multi` optimum alone.
pub fn reference_optimum(
    problem: &Problem,
    linac: &Linac,
    front_points: usize,
) -> Result<ReferenceOptimum, OptimumError> {
    let band = (
        problem.energy_target - problem.energy_half_width,
        problem.energy_target + problem.energy_half_width,
    );
    let min_heat = minimise(linac, band, Weights::HEAT)?;
    let min_trip = minimise(linac, band, Weights::TRIP)?;
    let min_multi = minimise(
        linac,
        band,
        Weights::normalised(0.5, 0.5, problem.hv_ideal, problem.hv_ref),
    )?;

    let heat_span = min_trip.heat - min_heat.heat;
    let trip_span = min_heat.trip - min_trip.trip;
    let mut front = Vec::with_capacity(front_points);
    if front_points == 1 {
        front.push(min_multi.clone());
    } else if front_points > 1 {
        // A degenerate trade-off (one point is best for both) still needs positive spans.
        let spans = if heat_span > 0.0 && trip_span > 0.0 {
            (heat_span, trip_span)
        } else {
            (min_heat.heat.max(1.0), min_trip.trip.max(f64::MIN_POSITIVE))
        };
        for k in 0..front_points {
            let w = (k as f64 / (front_points - 1) as f64)
                .clamp(FRONT_END_WEIGHT, 1.0 - FRONT_END_WEIGHT);
            let weights = Weights {
                heat: w,
                trip: 1.0 - w,
                heat_span: spans.0,
                trip_span: spans.1,
            };
            front.push(minimise(linac, band, weights)?);
        }
    }
    Ok(ReferenceOptimum {
        min_heat,
        min_trip,
        min_multi,
        front: non_dominated(front),
    })
}

/// Sort by heat and keep only the points no other point dominates (ties: the first).
fn non_dominated(mut points: Vec<Configuration>) -> Vec<Configuration> {
    points.sort_by(|a, b| a.heat.total_cmp(&b.heat).then(a.trip.total_cmp(&b.trip)));
    let mut kept: Vec<Configuration> = Vec::with_capacity(points.len());
    for p in points {
        // Sorted by heat, p is dominated exactly when a kept point has trip ≤ p's.
        if kept.last().is_none_or(|last| p.trip < last.trip) {
            kept.push(p);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cavity::{CavityType, QCurve, TripModel};
    use crate::problem::PROBLEMS;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn eight_d() -> (&'static Problem, Linac) {
        let p = Problem::by_name("8d").unwrap();
        (p, p.shipped_table().unwrap())
    }

    fn band_of(p: &Problem) -> (f64, f64) {
        (
            p.energy_target - p.energy_half_width,
            p.energy_target + p.energy_half_width,
        )
    }

    /// Every shipped table there is (the generated ones appear once their CSVs exist).
    fn shipped() -> Vec<(&'static Problem, Linac)> {
        PROBLEMS
            .iter()
            .filter_map(|p| p.shipped_table().ok().map(|l| (p, l)))
            .collect()
    }

    fn assert_feasible(linac: &Linac, band: (f64, f64), c: &Configuration) {
        for (cav, &g) in linac.cavities.iter().zip(&c.gradients) {
            assert!(
                g >= cav.min_gradient() && g <= cav.max_gradient(),
                "{} at {g}",
                cav.id
            );
        }
        let e = linac.energy(&c.gradients);
        assert!(band.0 <= e && e <= band.1, "energy {e} outside {band:?}");
        assert!((c.energy - e).abs() < 1e-12 && (c.heat - linac.heat(&c.gradients)).abs() < 1e-12);
        assert!((c.trip - linac.trip_rate(&c.gradients)).abs() < 1e-15);
    }

    /// A random in-bounds configuration moved toward the upper or lower bounds until its
    /// energy is a random point of the band (always feasible when the band is reachable).
    fn random_feasible(linac: &Linac, band: (f64, f64), rng: &mut ChaCha8Rng) -> Vec<f64> {
        let lo: Vec<f64> = linac.cavities.iter().map(Cavity::min_gradient).collect();
        let hi: Vec<f64> = linac.cavities.iter().map(Cavity::max_gradient).collect();
        let mut g: Vec<f64> = lo
            .iter()
            .zip(&hi)
            .map(|(&a, &b)| rng.random_range(a..=b))
            .collect();
        let target = rng.random_range(band.0..=band.1);
        let e = linac.energy(&g);
        let bound = if e < target { &hi } else { &lo };
        let t = (target - e) / (linac.energy(bound) - e);
        for (x, &b) in g.iter_mut().zip(bound) {
            *x += t * (b - *x);
        }
        g
    }

    #[test]
    fn eight_d_optimum_matches_the_spec() {
        let (p, linac) = eight_d();
        let r = reference_optimum(p, &linac, 11).unwrap();
        let close = |x: f64, want: f64| ((x - want) / want).abs() < 0.01;
        assert!(close(r.min_heat.heat, 20.90), "{:?}", r.min_heat);
        assert!(close(r.min_heat.trip, 0.036), "{:?}", r.min_heat);
        assert!(close(r.min_trip.trip, 0.0165), "{:?}", r.min_trip);
        assert!(close(r.min_trip.heat, 22.28), "{:?}", r.min_trip);
        assert!(
            (r.min_heat.energy - 19.68).abs() < 1e-9 && (r.min_trip.energy - 19.68).abs() < 1e-9
        );
    }

    #[test]
    fn the_optimum_satisfies_bounds_and_band() {
        for (p, linac) in shipped() {
            let r = reference_optimum(p, &linac, 5).unwrap();
            for c in [&r.min_heat, &r.min_trip, &r.min_multi]
                .into_iter()
                .chain(&r.front)
            {
                assert_feasible(&linac, band_of(p), c);
                let a = linac.actions_from_gradients(&c.gradients);
                assert_eq!(a, c.actions);
                assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
            }
        }
        // A band in the middle of the range, with the unconstrained optimum below it, and
        // one so wide that the unconstrained optimum (all at minimum) is inside it.
        let (_, linac) = eight_d();
        for band in [(25.0, 25.5), (10.0, 30.0)] {
            for w in [Weights::HEAT, Weights::TRIP] {
                assert_feasible(&linac, band, &minimise(&linac, band, w).unwrap());
            }
        }
        let all_min = minimise(&linac, (10.0, 30.0), Weights::HEAT).unwrap();
        assert!(
            linac
                .cavities
                .iter()
                .zip(&all_min.gradients)
                .all(|(c, &g)| g == c.min_gradient())
        );
    }

    #[test]
    fn the_optimum_beats_random_feasible_configurations() {
        for (p, linac) in shipped() {
            let band = band_of(p);
            let heat = minimise(&linac, band, Weights::HEAT).unwrap();
            let trip = minimise(&linac, band, Weights::TRIP).unwrap();
            let multi_w = Weights::normalised(0.5, 0.5, p.hv_ideal, p.hv_ref);
            let multi = minimise(&linac, band, multi_w).unwrap();
            let score = |h: f64, t: f64| 0.5 * (p.normalised_heat(h) + p.normalised_trip(t));
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            for _ in 0..10_000 {
                let g = random_feasible(&linac, band, &mut rng);
                let e = linac.energy(&g);
                assert!(band.0 - 1e-9 <= e && e <= band.1 + 1e-9);
                let (h, t) = (linac.heat(&g), linac.trip_rate(&g));
                assert!(heat.heat <= h, "{}: random {h} beats {}", p.name, heat.heat);
                assert!(trip.trip <= t, "{}: random {t} beats {}", p.name, trip.trip);
                assert!(score(multi.heat, multi.trip) <= score(h, t), "{}", p.name);
            }
        }
    }

    /// Moving energy from one cavity to another along the band edge (δ MeV out of i, into j)
    /// must not lower the objective, nor may raising the energy into the band.
    #[test]
    fn no_feasible_perturbation_improves_the_optimum() {
        for (p, linac) in shipped() {
            let band = band_of(p);
            let weights = [
                Weights::HEAT,
                Weights::TRIP,
                Weights::normalised(0.5, 0.5, p.hv_ideal, p.hv_ref),
            ];
            for w in weights {
                let c = minimise(&linac, band, w).unwrap();
                let f = |g: &[f64]| {
                    w.heat * linac.heat(g) / w.heat_span + w.trip * linac.trip_rate(g) / w.trip_span
                };
                let best = f(&c.gradients);
                // Up to 12 cavities spread along the linac, every ordered pair of them.
                let picks: Vec<usize> = (0..12.min(linac.len()))
                    .map(|k| k * linac.len() / 12.min(linac.len()))
                    .collect();
                let inside = |g: &[f64]| {
                    linac
                        .cavities
                        .iter()
                        .zip(g)
                        .all(|(cav, &x)| x >= cav.min_gradient() && x <= cav.max_gradient())
                };
                for delta in [1e-3, 1e-5] {
                    for &i in &picks {
                        for &j in &picks {
                            if i == j {
                                continue;
                            }
                            let mut g = c.gradients.clone();
                            g[i] -= delta / linac.cavities[i].length;
                            g[j] += delta / linac.cavities[j].length;
                            if inside(&g) {
                                assert!(
                                    f(&g) >= best * (1.0 - 1e-12),
                                    "{} {i}->{j}: {} < {best}",
                                    p.name,
                                    f(&g)
                                );
                            }
                        }
                        let mut g = c.gradients.clone();
                        g[i] += delta / linac.cavities[i].length;
                        if inside(&g) && linac.energy(&g) <= band.1 {
                            assert!(f(&g) >= best * (1.0 - 1e-12), "{} raising {i}", p.name);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_front_is_non_dominated_and_monotone() {
        for (p, linac) in shipped() {
            let r = reference_optimum(p, &linac, 15).unwrap();
            assert!(r.front.len() >= 10, "{}: {} points", p.name, r.front.len());
            for pair in r.front.windows(2) {
                assert!(
                    pair[0].heat < pair[1].heat && pair[0].trip > pair[1].trip,
                    "{}",
                    p.name
                );
            }
            // The ends approach the single-objective optima, and nothing beats them.
            let first = &r.front[0];
            let last = &r.front[r.front.len() - 1];
            assert!((first.heat - r.min_heat.heat) / r.min_heat.heat < 1e-3);
            assert!((last.trip - r.min_trip.trip) / r.min_trip.trip < 1e-3);
            for q in &r.front {
                assert!(
                    q.heat >= r.min_heat.heat * (1.0 - 1e-12)
                        && q.trip >= r.min_trip.trip * (1.0 - 1e-12)
                );
            }
            // The multi optimum is no worse than any front point on its own objective.
            let score = |c: &Configuration| p.normalised_heat(c.heat) + p.normalised_trip(c.trip);
            assert!(
                r.front
                    .iter()
                    .all(|q| score(&r.min_multi) <= score(q) + 1e-12)
            );
        }
        let (p, linac) = eight_d();
        assert_eq!(reference_optimum(p, &linac, 0).unwrap().front, vec![]);
        let one = reference_optimum(p, &linac, 1).unwrap();
        assert_eq!(one.front, vec![one.min_multi.clone()]);
    }

    /// Second differences of each cavity's heat and trip on a grid over its bounds: the dual
    /// method is exact only for convex terms.
    #[test]
    fn each_cavity_term_is_convex_on_its_bounds() {
        for (p, linac) in shipped() {
            for c in &linac.cavities {
                let (lo, hi) = (c.min_gradient(), c.max_gradient());
                let h = (hi - lo) / 200.0;
                for k in 1..200 {
                    let g = lo + k as f64 * h;
                    let heat = c.heat(g - h) - 2.0 * c.heat(g) + c.heat(g + h);
                    let trip = c.trip_rate(g - h) - 2.0 * c.trip_rate(g) + c.trip_rate(g + h);
                    assert!(
                        heat >= -1e-9 * c.heat(g),
                        "{} {}: heat concave at {g}",
                        p.name,
                        c.id
                    );
                    assert!(
                        trip >= -1e-12 * c.trip_rate(g),
                        "{} {}: trip concave at {g}",
                        p.name,
                        c.id
                    );
                }
            }
        }
    }

    #[test]
    fn analytic_derivatives_match_finite_differences() {
        let (_, linac) = eight_d();
        let c = &linac.cavities[2];
        let term = Term {
            cavity: c,
            heat_weight: 0.7,
            trip_weight: 30.0,
            lo: 3.0,
            hi: c.max_gradient(),
        };
        let f = |g: f64| 0.7 * c.heat(g) + 30.0 * c.trip_rate(g);
        for g in [3.5, 6.0, 9.0] {
            let h = 1e-4;
            let (d1, d2) = term.derivatives(g);
            let fd1 = (f(g + h) - f(g - h)) / (2.0 * h);
            let fd2 = (f(g + h) - 2.0 * f(g) + f(g - h)) / (h * h);
            assert!((d1 - fd1).abs() < 1e-6 * d1.abs(), "{d1} vs {fd1}");
            assert!((d2 - fd2).abs() < 1e-4 * d2.abs(), "{d2} vs {fd2}");
        }
    }

    fn cavity(id: &str, max: f64, q_curve: Option<QCurve>, trip: Option<TripModel>) -> Cavity {
        Cavity {
            id: id.to_string(),
            kind: CavityType::C20,
            length: 0.5,
            shunt_impedance: 960.0,
            q0: 5e9,
            q_curve,
            trip,
            max_gset: max,
            ops_gset_max: None,
        }
    }

    /// Two constant-Q cavities: minimum heat at energy E has G_i ∝ Q_i (equal lengths and
    /// impedances), the closed form of the Lagrange condition 2 G_i / Q_i = const.
    #[test]
    fn two_cavity_minimum_heat_has_the_closed_form() {
        let mut a = cavity("A-1", 10.0, None, None);
        let mut b = cavity("A-2", 10.0, None, None);
        a.q0 = 4e9;
        b.q0 = 6e9;
        let linac = Linac::new(vec![a, b]);
        let c = minimise(&linac, (6.0, 6.5), Weights::HEAT).unwrap();
        // 0.5 (G1 + G2) = 6 with G1/G2 = 4/6: G1 = 4.8, G2 = 7.2.
        assert!(
            (c.gradients[0] - 4.8).abs() < 1e-9 && (c.gradients[1] - 7.2).abs() < 1e-9,
            "{:?}",
            c.gradients
        );
        // The bounds give at least 0.5 (3 + 3) = 3 MeV: a band below is out of reach.
        assert!(matches!(
            minimise(&linac, (1.0, 2.0), Weights::HEAT),
            Err(OptimumError::Infeasible { .. })
        ));
    }

    /// With a rising Q-curve `Q = 1e9 (G − 2)` the heat `k G² / Q` is convex on [3, 10] with
    /// its minimum at G = 4 (`d/dG [G²/(G − 2)] = G (G − 4)/(G − 2)²`), so for two such
    /// cavities the unconstrained optimum (E = 4 MeV) lies above a band [3, 3.5]: the top
    /// edge is active (a negative multiplier) and symmetry puts both cavities at 3.5 MV/m.
    #[test]
    fn the_top_edge_is_active_when_the_unconstrained_optimum_lies_above_the_band() {
        let rising = Some(QCurve {
            c2: 0.0,
            c1: 1e9,
            c0: -2e9,
        });
        let linac = Linac::new(vec![
            cavity("D-1", 10.0, rising, None),
            cavity("D-2", 10.0, rising, None),
        ]);
        let c = minimise(&linac, (3.0, 3.5), Weights::HEAT).unwrap();
        assert!(c.energy <= 3.5 && c.energy > 3.5 - 1e-9, "{}", c.energy);
        for g in &c.gradients {
            assert!((g - 3.5).abs() < 1e-8, "{:?}", c.gradients);
        }
        // In a band around 4 MeV the optimum is the unconstrained one.
        let c = minimise(&linac, (3.8, 4.2), Weights::HEAT).unwrap();
        assert!(
            c.gradients.iter().all(|g| (g - 4.0).abs() < 1e-8),
            "{:?}",
            c.gradients
        );
    }

    /// A cavity that never trips costs nothing in the trip objective: the optimiser must give
    /// it all the energy it can before raising the other (a flat term, a jump in E(λ)).
    #[test]
    fn cavities_without_trip_parameters_take_the_energy_first() {
        let trips = Some(TripModel {
            slope: 2.0,
            offset: 8.0,
        });
        let linac = Linac::new(vec![
            cavity("B-1", 10.0, None, trips),
            cavity("B-2", 6.0, None, None),
        ]);
        // E_min = 6.5 MeV: B-2 at its max 6 gives 3, so B-1 must give 3.5 (G = 7).
        let c = minimise(&linac, (6.5, 7.0), Weights::TRIP).unwrap();
        assert!(
            (c.gradients[1] - 6.0).abs() < 1e-9 && (c.gradients[0] - 7.0).abs() < 1e-6,
            "{:?}",
            c.gradients
        );
        assert!((c.energy - 6.5).abs() < 1e-9);
        // In a band B-2 alone can cover, the trip rate is B-1's at its minimum.
        let c = minimise(&linac, (4.0, 5.0), Weights::TRIP).unwrap();
        assert_eq!(c.gradients[0], 3.0);
        assert!((c.trip - linac.cavities[0].trip_rate(3.0)).abs() < 1e-18);
        assert!(c.energy >= 4.0 && c.energy <= 5.0);
        // When nothing trips every feasible configuration is optimal; one in band comes back.
        let never = Linac::new(vec![
            cavity("E-1", 10.0, None, None),
            cavity("E-2", 6.0, None, None),
        ]);
        for band in [(6.5, 7.0), (3.0, 3.5), (7.9, 8.0)] {
            let c = minimise(&never, band, Weights::TRIP).unwrap();
            assert!(
                band.0 <= c.energy && c.energy <= band.1,
                "{band:?}: {}",
                c.energy
            );
            assert_eq!(c.trip, 0.0);
        }
    }

    #[test]
    fn bad_inputs_are_refused() {
        let (_, linac) = eight_d();
        let band = (19.68, 20.48);
        assert_eq!(
            minimise(&Linac::new(vec![]), band, Weights::HEAT),
            Err(OptimumError::EmptyLinac)
        );
        assert!(matches!(
            minimise(&linac, (21.0, 20.0), Weights::HEAT),
            Err(OptimumError::BadBand { .. })
        ));
        assert!(matches!(
            minimise(&linac, (f64::NAN, 20.0), Weights::HEAT),
            Err(OptimumError::BadBand { .. })
        ));
        // All at maximum gives Σ 0.5 max = 28.06 MeV.
        let err = minimise(&linac, (40.0, 41.0), Weights::HEAT).unwrap_err();
        assert!(err.to_string().contains("28.06"), "{err}");
        for w in [
            Weights {
                heat: 0.0,
                trip: 0.0,
                heat_span: 1.0,
                trip_span: 1.0,
            },
            Weights {
                heat: -1.0,
                trip: 1.0,
                heat_span: 1.0,
                trip_span: 1.0,
            },
            Weights {
                heat: 1.0,
                trip: f64::NAN,
                heat_span: 1.0,
                trip_span: 1.0,
            },
            Weights {
                heat: 1.0,
                trip: 1.0,
                heat_span: 0.0,
                trip_span: 1.0,
            },
        ] {
            assert!(
                matches!(
                    minimise(&linac, band, w),
                    Err(OptimumError::BadWeights { .. })
                ),
                "{w:?}"
            );
        }
        // A Q-curve that goes through zero inside the bounds makes heat meaningless.
        let bad_q = Some(QCurve {
            c2: -1e8,
            c1: 0.0,
            c0: 5e9,
        });
        let l = Linac::new(vec![cavity("C-1", 10.0, bad_q, None)]);
        let err = minimise(&l, (3.0, 4.0), Weights::HEAT).unwrap_err();
        assert!(
            matches!(err, OptimumError::BadCavity { ref id, .. } if id == "C-1"),
            "{err}"
        );
    }
}
