//! Machine protection: the checks every action passes before it reaches the simulator or a
//! real machine, and the watchdog's memory of the last safe settings.
//!
//! The rules (docs/protected-machine.md says what a client sees of them):
//! - a non-finite action component is refused;
//! - a component outside `[action_low, action_high]` by more than the tolerance is refused;
//!   within the tolerance it is clamped onto the bound, so every cavity stays inside its
//!   gradient range;
//! - with a change limit, a component further than the limit from the machine's current
//!   setting is refused (an interlock: nothing is applied, not even a shortened step);
//! - with a rate limit, a component that would change faster than the limit per second,
//!   counted from when the current setting was applied, is refused the same way;
//! - resets obey both limits: a reset whose start setting is too far from the current one
//!   is refused, never ramped (see [`Protection::check_move`]);
//! - after a step, a measurement that is not finite, or (with the energy interlock) a
//!   constrained observable outside the band by more than the margin, is a fault
//!   ([`check_measurement`]): the server restores the last safe settings;
//! - after a silence the watchdog returns the machine to its last safe settings.
//!
//! A refusal never changes anything; it is answered with a [`Status`] and counted.

use std::fmt;
use std::time::{Duration, Instant};

use lcrl_proto::{Band, Status};

/// Tolerance on the action bounds when none is given: absorbs the rounding of a client's
/// own clipping, nothing more.
pub const DEFAULT_TOLERANCE: f64 = 1e-9;

/// Why an action was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    WrongDimension {
        expected: usize,
        got: usize,
    },
    NonFinite {
        index: usize,
        value: f64,
    },
    OutOfRange {
        index: usize,
        value: f64,
        low: f64,
        high: f64,
    },
    ChangeLimited {
        index: usize,
        from: f64,
        to: f64,
        limit: f64,
    },
    RateLimited {
        index: usize,
        from: f64,
        to: f64,
        per_s: f64,
        elapsed: Duration,
    },
}

impl Refusal {
    pub fn status(&self) -> Status {
        match self {
            Refusal::WrongDimension { .. } => Status::WrongDimension,
            Refusal::NonFinite { .. } => Status::NonFiniteAction,
            Refusal::OutOfRange { .. } => Status::OutOfRangeAction,
            Refusal::ChangeLimited { .. } | Refusal::RateLimited { .. } => Status::ChangeLimited,
        }
    }
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::WrongDimension { expected, got } => {
                write!(
                    f,
                    "the action has {got} components, this machine takes {expected}"
                )
            }
            Refusal::NonFinite { index, value } => {
                write!(
                    f,
                    "action[{index}] = {value:?} is not finite; nothing applied"
                )
            }
            Refusal::OutOfRange {
                index,
                value,
                low,
                high,
            } => {
                write!(
                    f,
                    "action[{index}] = {value:?} is outside [{low:?}, {high:?}]; nothing applied"
                )
            }
            Refusal::ChangeLimited {
                index,
                from,
                to,
                limit,
            } => write!(
                f,
                "action[{index}] would move from {from:?} to {to:?}, more than the per-step limit {limit:?}; \
                 nothing applied"
            ),
            Refusal::RateLimited {
                index,
                from,
                to,
                per_s,
                elapsed,
            } => write!(
                f,
                "action[{index}] would move from {from:?} to {to:?} {elapsed:?} after the last applied \
                 setting, faster than the rate limit {per_s:?} per second; nothing applied"
            ),
        }
    }
}

/// A protection setting that cannot be enforced.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtectionError {
    #[error("action bounds: {low} low and {high} high bounds given")]
    BoundsLength { low: usize, high: usize },
    #[error("action bound {index}: [{low}, {high}] is not a finite, non-empty interval")]
    BadBound { index: usize, low: f64, high: f64 },
    #[error("tolerance {0} must be finite and non-negative")]
    BadTolerance(f64),
    #[error("per-step change limit {0} must be finite and positive")]
    BadChangeLimit(f64),
    #[error("rate limit {0} per second must be finite and positive")]
    BadRateLimit(f64),
    #[error("energy interlock margin {0} must be finite and non-negative")]
    BadInterlockMargin(f64),
    #[error(
        "tolerance {tolerance} is not below the narrowest action range ({width}): every action \
         would be clamped in and none refused as out of range"
    )]
    ToleranceTooWide { tolerance: f64, width: f64 },
    #[error(
        "energy interlock margin {margin}: the band [{lower}, {upper}] widened by it covers \
         every energy the machine can reach ([{reach_low}, {reach_high}]), so the interlock \
         could never trip"
    )]
    InterlockNeverTrips {
        margin: f64,
        lower: f64,
        upper: f64,
        reach_low: f64,
        reach_high: f64,
    },
}

/// Why a step's measurement is a fault: the step was applied, so the server must put the
/// machine back at its last safe settings.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    Interlock {
        value: f64,
        lower: f64,
        upper: f64,
        margin: f64,
    },
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Fault::NonFinite { what, index, value } => {
                write!(f, "the machine measured {what}[{index}] = {value:?}")
            }
            Fault::Interlock {
                value,
                lower,
                upper,
                margin,
            } => write!(
                f,
                "energy interlock: the constrained observable is {value:?}, outside the band \
                 [{lower:?}, {upper:?}] by more than the margin {margin:?}"
            ),
        }
    }
}

/// Check what a step measured: every number finite and, with an interlock margin, the
/// band's observable within `[lower - margin, upper + margin]`.
pub fn check_measurement(
    measured: &[(&'static str, &[f64])],
    band: &Band,
    interlock_margin: Option<f64>,
) -> Result<(), Fault> {
    for &(what, values) in measured {
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Fault::NonFinite { what, index, value });
        }
    }
    if let Some(margin) = interlock_margin {
        let value = measured
            .iter()
            .find(|(what, _)| *what == "observables")
            .and_then(|(_, o)| o.get(band.observable).copied())
            .unwrap_or(f64::NAN);
        // A missing observable trips too (NaN fails both comparisons).
        if !(value >= band.lower - margin && value <= band.upper + margin) {
            return Err(Fault::Interlock {
                value,
                lower: band.lower,
                upper: band.upper,
                margin,
            });
        }
    }
    Ok(())
}

/// The action checks of one machine.
#[derive(Debug, Clone, PartialEq)]
pub struct Protection {
    low: Vec<f64>,
    high: Vec<f64>,
    tolerance: f64,
    max_step_change: Option<f64>,
    max_change_per_s: Option<f64>,
}

impl Protection {
    pub fn new(
        low: Vec<f64>,
        high: Vec<f64>,
        tolerance: f64,
        max_step_change: Option<f64>,
    ) -> Result<Self, ProtectionError> {
        if low.len() != high.len() {
            return Err(ProtectionError::BoundsLength {
                low: low.len(),
                high: high.len(),
            });
        }
        if let Some((index, (&l, &h))) = low
            .iter()
            .zip(&high)
            .enumerate()
            .find(|(_, (l, h))| !(l.is_finite() && h.is_finite() && l < h))
        {
            return Err(ProtectionError::BadBound {
                index,
                low: l,
                high: h,
            });
        }
        if !(tolerance.is_finite() && tolerance >= 0.0) {
            return Err(ProtectionError::BadTolerance(tolerance));
        }
        let width = low
            .iter()
            .zip(&high)
            .map(|(l, h)| h - l)
            .fold(f64::INFINITY, f64::min);
        if tolerance >= width {
            return Err(ProtectionError::ToleranceTooWide { tolerance, width });
        }
        if let Some(limit) = max_step_change
            && !(limit.is_finite() && limit > 0.0)
        {
            return Err(ProtectionError::BadChangeLimit(limit));
        }
        Ok(Self {
            low,
            high,
            tolerance,
            max_step_change,
            max_change_per_s: None,
        })
    }

    /// The same checks plus a rate limit: no component may change by more than
    /// `per_s × t` in action units, `t` the time since the current setting was applied.
    pub fn with_rate_limit(mut self, per_s: Option<f64>) -> Result<Self, ProtectionError> {
        if let Some(rate) = per_s
            && !(rate.is_finite() && rate > 0.0)
        {
            return Err(ProtectionError::BadRateLimit(rate));
        }
        self.max_change_per_s = per_s;
        Ok(self)
    }

    pub fn max_change_per_s(&self) -> Option<f64> {
        self.max_change_per_s
    }

    /// Whether a setting may not jump: a change or a rate limit is on.
    pub fn limits_moves(&self) -> bool {
        self.max_step_change.is_some() || self.max_change_per_s.is_some()
    }

    /// Check a move of the machine's setting from `current` (applied `since` ago) to `to`,
    /// against the change and the rate limit. Steps and resets both pass here. A move too
    /// far is refused, not ramped: a ramp would pass through settings nobody asked for,
    /// unmeasured by the interlock, and under a rate limit it would hold the server for
    /// seconds; a client that wants a far start steps there, every step checked.
    pub fn check_move(
        &self,
        to: &[f64],
        current: Option<&[f64]>,
        since: Option<Duration>,
    ) -> Result<(), Refusal> {
        let Some(current) = current else {
            return Ok(());
        };
        for (index, (&to, &from)) in to.iter().zip(current).enumerate() {
            let change = (to - from).abs();
            // A NaN setting refuses rather than passes.
            if let Some(limit) = self.max_step_change
                && (change.is_nan() || change > limit)
            {
                return Err(Refusal::ChangeLimited {
                    index,
                    from,
                    to,
                    limit,
                });
            }
            if let (Some(per_s), Some(elapsed)) = (self.max_change_per_s, since)
                && (change.is_nan() || change > per_s * elapsed.as_secs_f64())
            {
                return Err(Refusal::RateLimited {
                    index,
                    from,
                    to,
                    per_s,
                    elapsed,
                });
            }
        }
        Ok(())
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }

    pub fn max_step_change(&self) -> Option<f64> {
        self.max_step_change
    }

    /// Check `action` against the rules; `current` is the machine's setting now (in action
    /// units), when it has one. Returns the action to apply: `action` with components that
    /// lie within the tolerance outside a bound clamped onto it, so it is always inside
    /// `[low, high]`. No rate limit applies (no time is given): see [`Self::check_at`].
    pub fn check(&self, action: &[f64], current: Option<&[f64]>) -> Result<Vec<f64>, Refusal> {
        self.check_at(action, current, None)
    }

    /// [`Self::check`] with the rate limit: the current setting was applied `since` ago.
    pub fn check_at(
        &self,
        action: &[f64],
        current: Option<&[f64]>,
        since: Option<Duration>,
    ) -> Result<Vec<f64>, Refusal> {
        if action.len() != self.dim() {
            return Err(Refusal::WrongDimension {
                expected: self.dim(),
                got: action.len(),
            });
        }
        // Non-finite first, over the whole vector: the most dangerous refusal is reported
        // even when another component is also out of range.
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(Refusal::NonFinite { index, value });
        }
        let mut applied = Vec::with_capacity(action.len());
        for (index, ((&value, &low), &high)) in
            action.iter().zip(&self.low).zip(&self.high).enumerate()
        {
            if value < low - self.tolerance || value > high + self.tolerance {
                return Err(Refusal::OutOfRange {
                    index,
                    value,
                    low,
                    high,
                });
            }
            applied.push(value.clamp(low, high));
        }
        self.check_move(&applied, current, since)?;
        Ok(applied)
    }
}

/// The watchdog's memory for one machine: when it was last spoken to, and the last settings
/// known to be safe.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeSettings {
    safe_state: Option<Vec<f64>>,
    last_activity: Instant,
    /// Activity since the last restore: a silent machine is restored once, not every tick.
    armed: bool,
}

impl SafeSettings {
    pub fn new(now: Instant) -> Self {
        Self {
            safe_state: None,
            last_activity: now,
            armed: false,
        }
    }

    /// The agent spoke to this machine.
    pub fn note_activity(&mut self, now: Instant) {
        self.last_activity = now;
        self.armed = true;
    }

    /// The machine now sits in a safe state (the start of an episode, or a step whose
    /// observables met the constraint): remember it, as a `reset_to` state.
    pub fn record_safe(&mut self, state: Vec<f64>) {
        self.safe_state = Some(state);
    }

    pub fn safe_state(&self) -> Option<&[f64]> {
        self.safe_state.as_deref()
    }

    pub fn last_activity(&self) -> Instant {
        self.last_activity
    }

    /// Whether the watchdog must act: armed, and silent for at least `silence`.
    pub fn due(&self, silence: Duration, now: Instant) -> bool {
        self.armed && now.saturating_duration_since(self.last_activity) >= silence
    }

    /// Disarm and hand out the state to restore (`None` if no safe state is known yet).
    pub fn take_restore(&mut self) -> Option<&[f64]> {
        self.armed = false;
        self.safe_state.as_deref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(n: usize, limit: Option<f64>) -> Protection {
        Protection::new(vec![-1.0; n], vec![1.0; n], 1e-6, limit).unwrap()
    }

    #[test]
    fn accepts_in_range_actions_unchanged() {
        let p = unit(3, None);
        assert_eq!(p.check(&[-1.0, 0.25, 1.0], None), Ok(vec![-1.0, 0.25, 1.0]));
    }

    #[test]
    fn refuses_non_finite_components_before_anything_else() {
        let p = unit(3, None);
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            // Component 0 is also out of range; the non-finite one is what is reported.
            let r = p.check(&[5.0, 0.0, bad], None).unwrap_err();
            assert!(matches!(r, Refusal::NonFinite { index: 2, .. }), "{r:?}");
            assert_eq!(r.status(), Status::NonFiniteAction);
        }
    }

    #[test]
    fn a_tolerance_as_wide_as_an_action_range_is_refused() {
        let new = |t: f64| Protection::new(vec![-1.0, 0.0], vec![1.0, 0.5], t, None);
        // The narrowest range is 0.5 wide: a tolerance of 0.5 would clamp in any action.
        for t in [0.5, 1.0, 1e308] {
            assert!(
                matches!(new(t), Err(ProtectionError::ToleranceTooWide { .. })),
                "{t}"
            );
        }
        assert!(new(0.49).is_ok());
    }

    #[test]
    fn clamps_within_the_tolerance_and_refuses_beyond_it() {
        let p = unit(2, None);
        assert_eq!(
            p.check(&[1.0 + 5e-7, -1.0 - 5e-7], None),
            Ok(vec![1.0, -1.0])
        );
        let r = p.check(&[0.0, 1.0 + 2e-6], None).unwrap_err();
        assert_eq!(
            r,
            Refusal::OutOfRange {
                index: 1,
                value: 1.0 + 2e-6,
                low: -1.0,
                high: 1.0
            }
        );
        assert_eq!(r.status(), Status::OutOfRangeAction);
        assert!(matches!(
            p.check(&[-1e300, 0.0], None),
            Err(Refusal::OutOfRange { index: 0, .. })
        ));
        // Per-component bounds, not one shared range.
        let q = Protection::new(vec![-2.0, 0.0], vec![2.0, 0.5], 0.0, None).unwrap();
        assert!(q.check(&[1.9, 0.4], None).is_ok());
        assert!(matches!(
            q.check(&[1.9, 0.6], None),
            Err(Refusal::OutOfRange { index: 1, .. })
        ));
    }

    #[test]
    fn refuses_the_wrong_dimension_naming_both() {
        let r = unit(8, None).check(&[0.0; 7], None).unwrap_err();
        assert_eq!(
            r,
            Refusal::WrongDimension {
                expected: 8,
                got: 7
            }
        );
        let text = r.to_string();
        assert!(text.contains('7') && text.contains('8'), "{text}");
    }

    #[test]
    fn change_limit_is_relative_to_the_current_setting() {
        let p = unit(2, Some(0.1));
        let current = [0.5, -0.5];
        assert_eq!(
            p.check(&[0.59, -0.41], Some(&current)),
            Ok(vec![0.59, -0.41])
        );
        let r = p.check(&[0.5, -0.65], Some(&current)).unwrap_err();
        assert!(
            matches!(r, Refusal::ChangeLimited { index: 1, .. }),
            "{r:?}"
        );
        assert_eq!(r.status(), Status::ChangeLimited);
        // No current setting (a machine that has none yet): no limit to apply.
        assert!(p.check(&[-1.0, 1.0], None).is_ok());
        // A NaN setting cannot be moved from safely.
        assert!(p.check(&[0.0, 0.0], Some(&[f64::NAN, 0.0])).is_err());
        // Without a limit, any in-range move passes.
        assert!(
            unit(2, None)
                .check(&[-1.0, 1.0], Some(&[1.0, -1.0]))
                .is_ok()
        );
    }

    #[test]
    fn rate_limit_scales_with_the_time_since_the_setting_was_applied() {
        let p = unit(2, None).with_rate_limit(Some(2.0)).unwrap();
        let current = [0.0, 0.0];
        let ms = Duration::from_millis;
        // 0.1 at 2 per second needs 50 ms.
        let r = p.check_at(&[0.1, 0.0], Some(&current), Some(ms(40)));
        assert!(
            matches!(r, Err(Refusal::RateLimited { index: 0, .. })),
            "{r:?}"
        );
        assert_eq!(r.unwrap_err().status(), Status::ChangeLimited);
        assert!(
            p.check_at(&[0.1, -0.1], Some(&current), Some(ms(50)))
                .is_ok()
        );
        // No time given (the plain check), or no setting yet: nothing to measure from.
        assert!(p.check(&[1.0, 1.0], Some(&current)).is_ok());
        assert!(p.check_move(&[1.0, 1.0], None, Some(ms(0))).is_ok());
        assert!(p.limits_moves() && !unit(2, None).limits_moves());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(unit(1, None).with_rate_limit(Some(bad)).is_err());
        }
    }

    #[test]
    fn measurements_must_be_finite_and_inside_the_interlock() {
        let band = Band {
            observable: 0,
            lower: 9.5,
            upper: 10.5,
            weight: 5.0,
        };
        let ok = [("observables", &[10.9, 1.0][..]), ("reward", &[-1.0][..])];
        assert_eq!(check_measurement(&ok, &band, None), Ok(()));
        assert_eq!(check_measurement(&ok, &band, Some(0.5)), Ok(()));
        assert!(matches!(
            check_measurement(&ok, &band, Some(0.3)),
            Err(Fault::Interlock { .. })
        ));
        let nan = [("observables", &[10.0, f64::NAN][..])];
        let fault = check_measurement(&nan, &band, None).unwrap_err();
        assert_eq!(
            fault.to_string(),
            "the machine measured observables[1] = NaN"
        );
        // A missing constrained observable trips the interlock.
        let none = [("observables", &[][..])];
        assert!(check_measurement(&none, &band, Some(1.0)).is_err());
    }

    #[test]
    fn refuses_settings_that_cannot_be_enforced() {
        assert!(matches!(
            Protection::new(vec![0.0], vec![], 0.0, None),
            Err(ProtectionError::BoundsLength { .. })
        ));
        assert!(matches!(
            Protection::new(vec![1.0], vec![1.0], 0.0, None),
            Err(ProtectionError::BadBound { .. })
        ));
        assert!(Protection::new(vec![f64::NEG_INFINITY], vec![1.0], 0.0, None).is_err());
        assert!(Protection::new(vec![0.0], vec![1.0], f64::NAN, None).is_err());
        assert!(Protection::new(vec![0.0], vec![1.0], 0.0, Some(0.0)).is_err());
        assert!(Protection::new(vec![0.0], vec![1.0], 0.0, Some(f64::INFINITY)).is_err());
    }

    #[test]
    fn watchdog_fires_once_per_silence_and_hands_out_the_last_safe_state() {
        let t0 = Instant::now();
        let silence = Duration::from_millis(100);
        let mut s = SafeSettings::new(t0);
        assert!(
            !s.due(silence, t0 + silence * 5),
            "never spoken to: nothing to guard"
        );
        s.note_activity(t0);
        s.record_safe(vec![0.1, 0.2]);
        assert!(!s.due(silence, t0 + silence / 2));
        assert!(s.due(silence, t0 + silence));
        assert_eq!(s.take_restore(), Some(&[0.1, 0.2][..]));
        assert!(
            !s.due(silence, t0 + silence * 3),
            "restored once, then quiet"
        );
        s.note_activity(t0 + silence * 3);
        s.record_safe(vec![0.3, 0.4]);
        assert!(s.due(silence, t0 + silence * 4));
        assert_eq!(s.take_restore(), Some(&[0.3, 0.4][..]));
    }
}
