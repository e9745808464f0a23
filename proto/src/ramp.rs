//! Ramped moves on a protected machine: how a client takes the setting from where it is to
//! a target in straight-line steps, each inside the limits the env-server advertises.
//!
//! A protected server refuses a move larger than its per-step change limit, or faster than
//! its rate limit, and never shortens one. A client that wants a far setting must walk
//! there. The plan here splits the move into equal steps of at most [`SAFETY`] times the
//! step limit, and waits before each until the rate limit would allow [`SAFETY`]⁻¹ times
//! the step: the server measures its rate from when it applied the previous setting, which
//! is before the client hears of it, so the client's clock can only be late.
//!
//! CEBAF's energy is linear in the gradients (physics: `E = E₀ + Σ cᵢ aᵢ`), so every point
//! of a straight ramp between two in-band settings is a convex combination of them and lies
//! in band too: a ramp between safe settings never trips the energy interlock.

use std::time::Duration;

use crate::ProtectionInfo;

/// The share of an advertised limit a planned step uses: room for rounding, for a server's
/// clock that runs ahead of ours, and for readback noise on a real machine.
pub const SAFETY: f64 = 0.9;

/// The most steps one ramp may take: a full sweep of a gradient range (2 action units) in
/// steps of 0.001 is 2,223; a plan longer than this is a limit set far too small for the
/// move, and is refused rather than run for hours.
pub const MAX_RAMP_STEPS: usize = 10_000;

/// A move the limits would split into more than [`MAX_RAMP_STEPS`] steps.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "a ramp of {largest} action units in steps of at most {step} would take {steps} steps, \
     more than {MAX_RAMP_STEPS}; nothing sent (is the server's --max-step-change meant?)"
)]
pub struct RampTooLong {
    pub largest: f64,
    pub step: f64,
    pub steps: f64,
}

/// The limits a ramp keeps to, from a server's spec.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RampPlan {
    /// Largest change of any component in one step (action units).
    pub max_step_change: Option<f64>,
    /// Largest change per second.
    pub max_change_per_s: Option<f64>,
}

impl RampPlan {
    /// The plan for a server's advertised protection.
    pub fn of(protection: &ProtectionInfo) -> Self {
        Self {
            max_step_change: protection.max_step_change,
            max_change_per_s: protection.max_change_per_s,
        }
    }

    /// The settings a ramp from `from` to `to` applies in turn: equal steps along the
    /// straight line, each of at most [`SAFETY`] × the step limit in every component; the
    /// last is `to` itself. One setting, `to`, without a step limit or for a move within it
    /// (and for a non-finite target, which the server refuses by name).
    pub fn waypoints(&self, from: &[f64], to: &[f64]) -> Result<Vec<Vec<f64>>, RampTooLong> {
        let largest = largest_change(from, to);
        let steps = match self.max_step_change {
            Some(limit) if largest > 0.0 && largest.is_finite() => {
                let steps = (largest / (SAFETY * limit)).ceil().max(1.0);
                if steps > MAX_RAMP_STEPS as f64 {
                    return Err(RampTooLong {
                        largest,
                        step: SAFETY * limit,
                        steps,
                    });
                }
                steps as usize
            }
            _ => 1,
        };
        let mut out: Vec<Vec<f64>> = (1..steps)
            .map(|k| {
                let t = k as f64 / steps as f64;
                from.iter().zip(to).map(|(a, b)| a + t * (b - a)).collect()
            })
            .collect();
        out.push(to.to_vec());
        Ok(out)
    }

    /// How long after the previous setting was applied a move of `change` (its largest
    /// component) may go out under the rate limit; zero without one.
    pub fn pause_before(&self, change: f64) -> Duration {
        match self.max_change_per_s {
            Some(per_s) if change > 0.0 => Duration::from_secs_f64(change / (SAFETY * per_s)),
            _ => Duration::ZERO,
        }
    }
}

/// The largest change of any component from `from` to `to`.
pub fn largest_change(from: &[f64], to: &[f64]) -> f64 {
    from.iter()
        .zip(to)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(step: Option<f64>, rate: Option<f64>) -> RampPlan {
        RampPlan {
            max_step_change: step,
            max_change_per_s: rate,
        }
    }

    #[test]
    fn waypoints_are_equal_steps_inside_the_limit_ending_at_the_target() {
        let (from, to) = ([-1.0, 0.0, 0.5], [1.0, 0.3, 0.5]);
        let limit = 0.05;
        let points = plan(Some(limit), None).waypoints(&from, &to).unwrap();
        // 2.0 in steps of at most 0.045: 45 of them.
        assert_eq!(points.len(), 45);
        assert_eq!(points.last().unwrap(), &to.to_vec());
        let mut at = from.to_vec();
        for p in &points {
            let change = largest_change(&at, p);
            assert!(change <= SAFETY * limit + 1e-12, "{change}");
            assert!(change >= 0.9 * SAFETY * limit, "steps are equal: {change}");
            at.clone_from(p);
        }
        // On the straight line: the third component never moves.
        assert!(points.iter().all(|p| p[2] == 0.5));
    }

    #[test]
    fn a_move_within_the_limit_or_without_one_is_one_step() {
        let (from, to) = ([0.0; 4], [0.04; 4]);
        let one = |p: RampPlan, to: &[f64]| p.waypoints(&from, to).unwrap();
        assert_eq!(one(plan(Some(0.05), None), &to), vec![to.to_vec()]);
        assert_eq!(one(plan(None, Some(1.0)), &[1.0; 4]).len(), 1);
        assert_eq!(one(plan(Some(0.05), None), &from), vec![from.to_vec()]);
        assert_eq!(one(plan(Some(0.05), None), &[f64::NAN; 4]).len(), 1);
    }

    #[test]
    fn a_limit_far_too_small_for_the_move_is_refused_not_run() {
        let e = plan(Some(1e-6), None)
            .waypoints(&[0.0], &[1.0])
            .expect_err("over a million steps");
        assert!(e.steps > MAX_RAMP_STEPS as f64, "{e}");
        assert!(plan(Some(0.001), None).waypoints(&[-1.0], &[1.0]).is_ok());
    }

    #[test]
    fn the_pause_keeps_the_rate_with_the_safety_factor() {
        let p = plan(None, Some(2.0));
        assert_eq!(p.pause_before(0.9), Duration::from_secs_f64(0.5));
        assert_eq!(p.pause_before(0.0), Duration::ZERO);
        assert_eq!(plan(Some(0.1), None).pause_before(1.0), Duration::ZERO);
    }

    #[test]
    fn a_straight_ramp_between_in_band_settings_stays_in_band() {
        // A linear energy, as CEBAF's: E = e0 + c·a, with a band around 20.
        let (e0, c) = (20.0, [0.7, 1.5, 0.3, 1.1]);
        let energy = |a: &[f64]| e0 + c.iter().zip(a).map(|(c, a)| c * a).sum::<f64>();
        let (lower, upper) = (19.6, 20.4);
        // Two in-band settings far apart (energies 19.76 and 20.25).
        let from = [0.9, -0.4, -0.9, 0.0];
        let to = [-0.6, 0.4, 0.6, -0.1];
        for s in [&from[..], &to[..]] {
            assert!(
                (lower..=upper).contains(&energy(s)),
                "premise: {}",
                energy(s)
            );
        }
        let points = plan(Some(0.01), None).waypoints(&from, &to).unwrap();
        assert!(points.len() > 100);
        for p in &points {
            assert!(
                (lower..=upper).contains(&energy(p)),
                "{} at {p:?}",
                energy(p)
            );
        }
    }
}
