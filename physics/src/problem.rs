//! The four CEBAF problems of docs/physics.md: cavity count, energy target and
//! band, the hypervolume box that normalises heat and trip, and the shipped cavity tables.

use crate::cavity::Linac;
use crate::constraint::BandConstraint;
use crate::env::{EnvError, Objective};
use crate::table::{TableError, parse_table};

/// Penalty slope of the energy constraint outside the band, per MeV (the paper's 5).
pub const CONSTRAINT_WEIGHT: f64 = 5.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Problem {
    pub name: &'static str,
    pub cavities: usize,
    /// Energy gain the linac must deliver, MeV.
    pub energy_target: f64,
    /// Half-width δE of the energy band `|E − E_target| ≤ δE`, MeV.
    pub energy_half_width: f64,
    /// Hypervolume reference point (heat W, trip /h): the "bad" corner of the box.
    pub hv_ref: [f64; 2],
    /// Hypervolume ideal point (heat W, trip /h): the "good" corner of the box.
    pub hv_ideal: [f64; 2],
}

pub const PROBLEMS: &[Problem] = &[
    Problem {
        name: "8d",
        cavities: 8,
        energy_target: 20.08,
        energy_half_width: 0.40,
        hv_ref: [22.4, 0.05],
        hv_ideal: [20.9, 0.015],
    },
    Problem {
        name: "16d",
        cavities: 16,
        energy_target: 50.00,
        energy_half_width: 0.60,
        hv_ref: [100.0, 0.40],
        hv_ideal: [88.0, 0.015],
    },
    Problem {
        name: "32d",
        cavities: 32,
        energy_target: 120.00,
        energy_half_width: 0.80,
        hv_ref: [290.0, 0.40],
        hv_ideal: [262.0, 0.01],
    },
    Problem {
        name: "north-linac",
        cavities: 197,
        energy_target: 1050.00,
        energy_half_width: 2.00,
        hv_ref: [2800.0, 5.5],
        hv_ideal: [2380.0, 0.5],
    },
];

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown problem '{name}': the CEBAF problems are 8d, 16d, 32d and north-linac \
     (pendulum is the other environment)"
)]
pub struct UnknownProblem {
    pub name: String,
}

impl Problem {
    /// The CEBAF problem of this name (`pendulum` is not one: it has its own environment).
    pub fn by_name(name: &str) -> Result<&'static Problem, UnknownProblem> {
        PROBLEMS
            .iter()
            .find(|p| p.name == name)
            .ok_or_else(|| UnknownProblem {
                name: name.to_string(),
            })
    }

    /// The cavity table checked in under `physics/tables/`, compiled into the binary.
    pub fn shipped_table(&self) -> Result<Linac, TableError> {
        let (text, file) = match self.name {
            "8d" => (include_str!("../tables/8d.csv"), "physics/tables/8d.csv"),
            "16d" => (include_str!("../tables/16d.csv"), "physics/tables/16d.csv"),
            "32d" => (include_str!("../tables/32d.csv"), "physics/tables/32d.csv"),
            "north-linac" => (
                include_str!("../tables/north-linac.csv"),
                "physics/tables/north-linac.csv",
            ),
            _ => {
                return Err(TableError::NotShipped {
                    problem: self.name.to_string(),
                });
            }
        };
        parse_table(text, file)
    }

    /// The energy constraint on observable 0 (E): zero inside `[target − δE, target + δE]`.
    pub fn band(&self) -> BandConstraint {
        BandConstraint {
            observable: 0,
            lower: self.energy_target - self.energy_half_width,
            upper: self.energy_target + self.energy_half_width,
            weight: CONSTRAINT_WEIGHT,
        }
    }

    /// `Ĥ = (H − H_ideal) / (H_ref − H_ideal)`: 0 at the ideal point, 1 at the reference.
    pub fn normalised_heat(&self, heat: f64) -> f64 {
        (heat - self.hv_ideal[0]) / (self.hv_ref[0] - self.hv_ideal[0])
    }

    /// `T̂ = (T − T_ideal) / (T_ref − T_ideal)`.
    pub fn normalised_trip(&self, trip: f64) -> f64 {
        (trip - self.hv_ideal[1]) / (self.hv_ref[1] - self.hv_ideal[1])
    }

    /// The objective reward(s) of a configuration with this heat and trip rate, without the
    /// constraint: heat `[−Ĥ]`, trip `[−T̂]`, multi `[−½(Ĥ + T̂)]`, vector `[−Ĥ, −T̂]`.
    /// Normalising by the hypervolume box keeps heat (tens of W) from swamping trip
    /// (hundredths per hour) in `multi`.
    pub fn objective_reward(
        &self,
        objective: Objective,
        heat: f64,
        trip: f64,
    ) -> Result<Vec<f64>, EnvError> {
        let (h, t) = (self.normalised_heat(heat), self.normalised_trip(trip));
        match objective {
            Objective::Heat => Ok(vec![-h]),
            Objective::Trip => Ok(vec![-t]),
            Objective::Multi => Ok(vec![-0.5 * (h + t)]),
            Objective::Vector => Ok(vec![-h, -t]),
            Objective::Reward => Err(EnvError::BadObjective {
                objective: objective.name().to_string(),
                problem: self.name.to_string(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problems_are_found_by_name_and_unknown_names_list_the_known_ones() {
        for name in ["8d", "16d", "32d", "north-linac"] {
            assert_eq!(Problem::by_name(name).unwrap().name, name);
        }
        assert_eq!(Problem::by_name("north-linac").unwrap().cavities, 197);
        let msg = Problem::by_name("pendulum").unwrap_err().to_string();
        for name in [
            "'pendulum'",
            "8d",
            "16d",
            "32d",
            "north-linac",
            "pendulum is",
        ] {
            assert!(msg.contains(name), "{msg}");
        }
    }

    #[test]
    fn band_is_the_papers_energy_band() {
        let b = Problem::by_name("8d").unwrap().band();
        assert_eq!(b.observable, 0);
        assert!((b.lower - 19.68).abs() < 1e-12 && (b.upper - 20.48).abs() < 1e-12);
        assert_eq!(b.weight, 5.0);
        // 0.1 MeV above the top edge costs 0.5.
        assert!((b.value(20.58) + 0.5).abs() < 1e-9);
        let n = Problem::by_name("north-linac").unwrap().band();
        assert!((n.lower - 1048.0).abs() < 1e-12 && (n.upper - 1052.0).abs() < 1e-12);
    }

    #[test]
    fn rewards_are_normalised_by_the_hypervolume_box() {
        let p = Problem::by_name("8d").unwrap();
        // The box corners map to 0 and 1.
        assert_eq!(p.normalised_heat(20.9), 0.0);
        assert!((p.normalised_heat(22.4) - 1.0).abs() < 1e-12);
        assert!((p.normalised_trip(0.05) - 1.0).abs() < 1e-12);
        // H = 21.65 W is half-way: Ĥ = 0.75 / 1.5; T = 0.022 /h: T̂ = 0.007 / 0.035 = 0.2.
        let (heat, trip) = (21.65, 0.022);
        let r = |o| p.objective_reward(o, heat, trip).unwrap();
        assert!((r(Objective::Heat)[0] + 0.5).abs() < 1e-12);
        assert!((r(Objective::Trip)[0] + 0.2).abs() < 1e-12);
        assert!((r(Objective::Multi)[0] + 0.35).abs() < 1e-12);
        let v = r(Objective::Vector);
        assert_eq!(v.len(), 2);
        assert!((v[0] + 0.5).abs() < 1e-12 && (v[1] + 0.2).abs() < 1e-12);
        assert!(matches!(
            p.objective_reward(Objective::Reward, heat, trip),
            Err(EnvError::BadObjective { .. })
        ));
    }

    #[test]
    fn shipped_8d_table_has_the_papers_energy_equation() {
        let p = Problem::by_name("8d").unwrap();
        let linac = p.shipped_table().unwrap();
        assert_eq!(linac.len(), p.cavities);
        // The paper's learned equation: E = 20.08 + 0.69 a0 + 1.48 a1 + ... + 1.29 a7.
        let paper = [0.69, 1.48, 1.55, 0.74, 0.25, 1.13, 0.90, 1.29];
        let (intercept, coefficients) = linac.energy_equation();
        for (c, want) in coefficients.iter().zip(paper) {
            assert!((c - want).abs() < 0.005, "{coefficients:?}");
        }
        // Σ l (max + min)/2 = 0.25 (Σ max + 8·3) = 0.25 (56.12 + 24).
        assert!((intercept - 20.03).abs() < 1e-9, "{intercept}");
        // The equation is exact: it agrees with E at a few configurations.
        for a in [
            [-1.0; 8],
            [1.0; 8],
            [0.3, -0.2, 0.9, -0.7, 0.0, 0.5, -1.0, 0.1],
        ] {
            let g = linac.gradients_from_actions(&a);
            let linear: f64 =
                intercept + coefficients.iter().zip(a).map(|(c, a)| c * a).sum::<f64>();
            assert!((linac.energy(&g) - linear).abs() < 1e-9);
        }
    }
}
