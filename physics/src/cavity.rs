//! One SRF cavity and a linac made of them: the analytic heat, trip and energy model of
//! docs/physics.md. Gradients `G` are in MV/m.

use serde::{Deserialize, Serialize};

/// Per-cavity trip-rate constant `A` of `exp(A + B (G - F))` (per second).
pub const TRIP_A: f64 = -10.268;
/// Seconds per hour: the table's trip model is per second, reported rates are per hour.
pub const SECONDS_PER_HOUR: f64 = 3600.0;

/// Cryomodule generation; it sets the minimum gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum CavityType {
    C20,
    C50,
    C75,
    C100,
}

impl CavityType {
    /// Lowest gradient an operator may set, MV/m.
    pub fn min_gradient(self) -> f64 {
        match self {
            CavityType::C20 | CavityType::C50 => 3.0,
            CavityType::C75 | CavityType::C100 => 5.0,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            CavityType::C20 => "C20",
            CavityType::C50 => "C50",
            CavityType::C75 => "C75",
            CavityType::C100 => "C100",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s.trim() {
            "C20" => Some(CavityType::C20),
            "C50" => Some(CavityType::C50),
            "C75" => Some(CavityType::C75),
            "C100" => Some(CavityType::C100),
            _ => None,
        }
    }
}

/// Quadratic Q-curve `Q(G) = c2 G² + c1 G + c0`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QCurve {
    pub c2: f64,
    pub c1: f64,
    pub c0: f64,
}

/// Trip model parameters: rate `exp(A + slope (G - offset))` per second.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TripModel {
    pub slope: f64,
    pub offset: f64,
}

/// One row of a cavity table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cavity {
    pub id: String,
    pub kind: CavityType,
    /// Active length, m.
    pub length: f64,
    /// R/Q per metre, Ω/m (heat uses `l`, not `l²`).
    pub shunt_impedance: f64,
    /// Quality factor used when there is no Q-curve.
    pub q0: f64,
    pub q_curve: Option<QCurve>,
    /// `None`: this cavity never trips.
    pub trip: Option<TripModel>,
    /// Hardware maximum gradient, MV/m.
    pub max_gset: f64,
    /// Operational maximum; when present it is the upper bound used.
    pub ops_gset_max: Option<f64>,
}

impl Cavity {
    pub fn min_gradient(&self) -> f64 {
        self.kind.min_gradient()
    }

    pub fn max_gradient(&self) -> f64 {
        self.ops_gset_max.unwrap_or(self.max_gset)
    }

    /// Quality factor at gradient `g`.
    pub fn q(&self, g: f64) -> f64 {
        match self.q_curve {
            Some(c) => c.c2 * g * g + c.c1 * g + c.c0,
            None => self.q0,
        }
    }

    /// Dissipated RF heat, W.
    pub fn heat(&self, g: f64) -> f64 {
        g * g * self.length * 1e12 / (self.shunt_impedance * self.q(g))
    }

    /// Trip rate, per hour.
    pub fn trip_rate(&self, g: f64) -> f64 {
        match self.trip {
            Some(t) => SECONDS_PER_HOUR * (TRIP_A + t.slope * (g - t.offset)).exp(),
            None => 0.0,
        }
    }

    /// Energy gain, MeV.
    pub fn energy(&self, g: f64) -> f64 {
        g * self.length
    }

    /// Normalised action in [-1, 1] to gradient; out-of-range actions are clipped.
    pub fn gradient_from_action(&self, a: f64) -> f64 {
        let a = a.clamp(-1.0, 1.0);
        (a + 1.0) / 2.0 * (self.max_gradient() - self.min_gradient()) + self.min_gradient()
    }

    /// Inverse of [`Cavity::gradient_from_action`].
    pub fn action_from_gradient(&self, g: f64) -> f64 {
        2.0 * (g - self.min_gradient()) / (self.max_gradient() - self.min_gradient()) - 1.0
    }

    /// Exact energy coefficient of this cavity's normalised action: `l (max - min) / 2`.
    pub fn energy_coefficient(&self) -> f64 {
        self.length * (self.max_gradient() - self.min_gradient()) / 2.0
    }
}

/// A linac: an ordered list of cavities. Vectors of gradients index it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Linac {
    pub cavities: Vec<Cavity>,
}

impl Linac {
    pub fn new(cavities: Vec<Cavity>) -> Self {
        Self { cavities }
    }

    pub fn len(&self) -> usize {
        self.cavities.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cavities.is_empty()
    }

    pub fn heat(&self, g: &[f64]) -> f64 {
        self.cavities.iter().zip(g).map(|(c, &g)| c.heat(g)).sum()
    }

    pub fn trip_rate(&self, g: &[f64]) -> f64 {
        self.cavities
            .iter()
            .zip(g)
            .map(|(c, &g)| c.trip_rate(g))
            .sum()
    }

    pub fn energy(&self, g: &[f64]) -> f64 {
        self.cavities.iter().zip(g).map(|(c, &g)| c.energy(g)).sum()
    }

    pub fn gradients_from_actions(&self, a: &[f64]) -> Vec<f64> {
        self.cavities
            .iter()
            .zip(a)
            .map(|(c, &a)| c.gradient_from_action(a))
            .collect()
    }

    pub fn actions_from_gradients(&self, g: &[f64]) -> Vec<f64> {
        self.cavities
            .iter()
            .zip(g)
            .map(|(c, &g)| c.action_from_gradient(g))
            .collect()
    }

    /// Exact linear energy model in normalised actions: `E = intercept + Σ coef_i a_i`.
    /// Returns `(intercept, coefficients)`; the intercept is `Σ l_i (max_i + min_i)/2`.
    pub fn energy_equation(&self) -> (f64, Vec<f64>) {
        let intercept = self
            .cavities
            .iter()
            .map(|c| c.length * (c.max_gradient() + c.min_gradient()) / 2.0)
            .sum();
        let coefs = self
            .cavities
            .iter()
            .map(Cavity::energy_coefficient)
            .collect();
        (intercept, coefs)
    }
}
