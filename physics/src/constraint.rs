//! The constraint on one observable: zero inside a band, a linear penalty outside it.
//!
//! CEBAF: `C(E) = 0` for `E_min ≤ E ≤ E_max`, `−w |E − E_max|` above, `−w |E − E_min|` below
//! (w = 5). Pendulum: the kinetic energy's upper bound only (`lower = −∞`).
//! TD3 adds `C` to its reward; the LC agents apply it to the surrogate's prediction, so the
//! derivative is needed too.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BandConstraint {
    /// Index of the constrained observable in the observables vector.
    pub observable: usize,
    pub lower: f64,
    pub upper: f64,
    /// Penalty slope outside the band (5 in the paper's setting).
    pub weight: f64,
}

impl BandConstraint {
    /// `C(o)`, always ≤ 0.
    pub fn value(&self, o: f64) -> f64 {
        if o > self.upper {
            -self.weight * (o - self.upper)
        } else if o < self.lower {
            -self.weight * (self.lower - o)
        } else {
            0.0
        }
    }

    /// `dC/do` (0 inside the band; the kinks take the inside value).
    pub fn derivative(&self, o: f64) -> f64 {
        if o > self.upper {
            -self.weight
        } else if o < self.lower {
            self.weight
        } else {
            0.0
        }
    }

    pub fn contains(&self, o: f64) -> bool {
        o >= self.lower && o <= self.upper
    }

    /// The same constraint with the band narrowed by `margin` on each finite side: the
    /// training margin that keeps a policy aiming at the band edge from straddling it.
    pub fn tightened(&self, margin: f64) -> Self {
        Self {
            lower: if self.lower.is_finite() {
                self.lower + margin
            } else {
                self.lower
            },
            upper: if self.upper.is_finite() {
                self.upper - margin
            } else {
                self.upper
            },
            ..*self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_and_derivative_match_the_spec() {
        let c = BandConstraint {
            observable: 0,
            lower: 19.68,
            upper: 20.48,
            weight: 5.0,
        };
        assert_eq!(c.value(20.0), 0.0);
        assert!((c.value(21.0) - (-5.0 * 0.52)).abs() < 1e-12);
        assert!((c.value(19.0) - (-5.0 * 0.68)).abs() < 1e-12);
        assert_eq!(c.derivative(21.0), -5.0);
        assert_eq!(c.derivative(19.0), 5.0);
        assert_eq!(c.derivative(20.0), 0.0);
        let t = c.tightened(0.05);
        assert!((t.lower - 19.73).abs() < 1e-12 && (t.upper - 20.43).abs() < 1e-12);
        let ke = BandConstraint {
            observable: 0,
            lower: f64::NEG_INFINITY,
            upper: 2.0,
            weight: 5.0,
        };
        assert_eq!(ke.value(-1e9), 0.0);
        assert_eq!(ke.tightened(0.1).lower, f64::NEG_INFINITY);
    }
}
