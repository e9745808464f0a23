//! The learned surrogate as an equation, and its term-by-term comparison with the exact
//! model of the observable: CEBAF's energy `E = intercept + Σ coef_i a_i`
//! (`Linac::energy_equation`), Pendulum's kinetic energy after a step
//! (`crate::pendulum::exact_kinetic_energy`). The report's `Display` is what a sparse
//! agent's run writes to `equation.txt`.

use std::fmt;

use crate::library::{CONSTANT_NAME, action_variable_name};

/// The paper's printing threshold τ.
pub const DEFAULT_TAU: f64 = 0.05;

/// `E = 20.08 + 0.69 a0 + 1.48 a1 ...`: the terms with `|w| > tau`, in library order.
/// Names and weights are paired in order; any surplus of either is ignored.
pub fn format_equation(names: &[String], w: &[f32], tau: f64) -> String {
    format_equation_for("E", names, w, tau)
}

/// [`format_equation`] with another left-hand side (e.g. `KE'` for Pendulum).
pub fn format_equation_for(lhs: &str, names: &[String], w: &[f32], tau: f64) -> String {
    let terms = names
        .iter()
        .map(String::as_str)
        .zip(w.iter().map(|&x| f64::from(x)));
    write_equation(lhs, terms, tau)
}

fn write_equation<'a>(lhs: &str, terms: impl Iterator<Item = (&'a str, f64)>, tau: f64) -> String {
    let mut s = format!("{lhs} =");
    let mut first = true;
    for (name, c) in terms.filter(|(_, c)| c.abs() > tau) {
        let sign = if c < 0.0 { "-" } else { "+" };
        if first {
            if c < 0.0 {
                s.push_str(" -");
            }
        } else {
            s.push(' ');
            s.push_str(sign);
        }
        s.push_str(&format!(" {:.2}", c.abs()));
        if name != CONSTANT_NAME {
            s.push(' ');
            s.push_str(name);
        }
        first = false;
    }
    if first {
        s.push_str(" 0");
    }
    s
}

/// An exact equation `lhs = Σ coef · term`, its terms named as the library names them
/// (`1`, `a0`, `s1*s2`, ...), in the order the comparison lists them.
#[derive(Debug, Clone, PartialEq)]
pub struct ExactModel {
    pub lhs: String,
    pub terms: Vec<(String, f64)>,
}

impl ExactModel {
    /// CEBAF's `E = intercept + Σ coefs_i a_i`.
    pub fn linear(intercept: f64, coefs: &[f64]) -> Self {
        Self {
            lhs: "E".to_string(),
            terms: std::iter::once((CONSTANT_NAME.to_string(), intercept))
                .chain(
                    coefs
                        .iter()
                        .enumerate()
                        .map(|(i, &c)| (action_variable_name(i), c)),
                )
                .collect(),
        }
    }

    fn coefficient(&self, name: &str) -> Option<f64> {
        self.terms.iter().find(|(n, _)| n == name).map(|(_, c)| *c)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EquationError {
    #[error("{names} term names but {weights} weights")]
    Shape { names: usize, weights: usize },
}

/// One line of the comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct EquationRow {
    pub term: String,
    pub learned: f64,
    /// The exact coefficient, `None` for terms outside the exact model.
    pub exact: Option<f64>,
    /// `|learned − exact| / |exact|`, where the exact coefficient is non-zero.
    pub rel_error: Option<f64>,
    /// Above τ but not in the exact model.
    pub spurious: bool,
}

/// Learned equation beside the exact one.
#[derive(Debug, Clone, PartialEq)]
pub struct EquationReport {
    pub tau: f64,
    pub learned_equation: String,
    pub exact_equation: String,
    /// The exact model's terms, then any other term above τ, in library order; an exact
    /// term the library lacks comes last with a learned value of 0.
    pub rows: Vec<EquationRow>,
    /// Largest relative error over the exact model's non-zero terms, and its term.
    pub max_rel_error: f64,
    pub max_rel_error_term: Option<String>,
    /// 0 when the exact model has no constant (Pendulum).
    pub intercept_rel_error: f64,
    /// Largest relative error over the exact model's other terms (CEBAF: the linear action
    /// coefficients).
    pub max_coef_rel_error: f64,
    /// Terms above τ that the exact model does not have.
    pub spurious: Vec<String>,
}

/// Compares learned weights (one per library term, named as `PolynomialLibrary::term_names`)
/// with the exact linear model `exact_intercept + Σ exact_coefs[i] a_i`.
pub fn compare_with_exact(
    names: &[String],
    w: &[f32],
    exact_intercept: f64,
    exact_coefs: &[f64],
    tau: f64,
) -> Result<EquationReport, EquationError> {
    compare_with_model(
        names,
        w,
        &ExactModel::linear(exact_intercept, exact_coefs),
        tau,
    )
}

/// Compares learned weights (one per library term, named as `PolynomialLibrary::term_names`)
/// with an exact model, term by term.
pub fn compare_with_model(
    names: &[String],
    w: &[f32],
    exact: &ExactModel,
    tau: f64,
) -> Result<EquationReport, EquationError> {
    if names.len() != w.len() {
        return Err(EquationError::Shape {
            names: names.len(),
            weights: w.len(),
        });
    }

    let mut rows = Vec::new();
    for (name, &learned) in names.iter().zip(w) {
        let learned = f64::from(learned);
        let exact = exact.coefficient(name);
        if exact.is_none() && learned.abs() <= tau {
            continue;
        }
        rows.push(row(name, learned, exact, tau));
    }
    for (name, value) in &exact.terms {
        if !names.contains(name) {
            rows.push(row(name, 0.0, Some(*value), tau));
        }
    }

    let mut report = EquationReport {
        tau,
        learned_equation: format_equation_for(&exact.lhs, names, w, tau),
        exact_equation: write_equation(
            &exact.lhs,
            exact.terms.iter().map(|(n, c)| (n.as_str(), *c)),
            0.0,
        ),
        max_rel_error: 0.0,
        max_rel_error_term: None,
        intercept_rel_error: 0.0,
        max_coef_rel_error: 0.0,
        spurious: rows
            .iter()
            .filter(|r| r.spurious)
            .map(|r| r.term.clone())
            .collect(),
        rows,
    };
    for r in &report.rows {
        let Some(e) = r.rel_error else { continue };
        if r.term == CONSTANT_NAME {
            report.intercept_rel_error = e;
        } else {
            report.max_coef_rel_error = report.max_coef_rel_error.max(e);
        }
        if report.max_rel_error_term.is_none() || e > report.max_rel_error {
            report.max_rel_error = e;
            report.max_rel_error_term = Some(r.term.clone());
        }
    }
    Ok(report)
}

fn row(name: &str, learned: f64, exact: Option<f64>, tau: f64) -> EquationRow {
    let rel_error = exact
        .filter(|e| *e != 0.0)
        .map(|e| (learned - e).abs() / e.abs());
    // An exact coefficient of 0 (a cavity that gives no energy) counts as outside the model.
    let in_model = exact.is_some_and(|e| e != 0.0);
    EquationRow {
        term: name.to_string(),
        learned,
        exact,
        rel_error,
        spurious: !in_model && learned.abs() > tau,
    }
}

impl fmt::Display for EquationReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "learned (terms with |w| > {}):", self.tau)?;
        writeln!(f, "  {}", self.learned_equation)?;
        writeln!(f, "exact:")?;
        writeln!(f, "  {}", self.exact_equation)?;
        writeln!(f)?;
        writeln!(
            f,
            "{:<12} {:>12} {:>12} {:>12}",
            "term", "learned", "exact", "rel. error"
        )?;
        for r in &self.rows {
            let exact = r.exact.map_or("-".to_string(), |e| format!("{e:.4}"));
            let err = match (r.rel_error, r.spurious) {
                (_, true) => "spurious".to_string(),
                (Some(e), false) => format!("{:.3} %", 100.0 * e),
                (None, false) => "-".to_string(),
            };
            writeln!(
                f,
                "{:<12} {:>12.4} {:>12} {:>12}",
                r.term, r.learned, exact, err
            )?;
        }
        writeln!(f)?;
        let has_intercept = self
            .rows
            .iter()
            .any(|r| r.term == CONSTANT_NAME && r.rel_error.is_some());
        match &self.max_rel_error_term {
            Some(t) if has_intercept => writeln!(
                f,
                "largest relative error: {:.3} % ({t}); intercept {:.3} %, coefficients {:.3} %",
                100.0 * self.max_rel_error,
                100.0 * self.intercept_rel_error,
                100.0 * self.max_coef_rel_error
            )?,
            Some(t) => writeln!(
                f,
                "largest relative error: {:.3} % ({t})",
                100.0 * self.max_rel_error
            )?,
            None => writeln!(f, "largest relative error: - (no exact terms)")?,
        }
        if self.spurious.is_empty() {
            writeln!(f, "spurious terms above tau: none")
        } else {
            writeln!(f, "spurious terms above tau: {}", self.spurious.join(", "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn format_keeps_terms_above_tau_with_signs() {
        let n = names(&["1", "a0", "a1", "a0^2", "a1^2", "a0*a1"]);
        let w = [20.03, 0.69, -1.48, 0.01, 0.3, -0.04];
        assert_eq!(
            format_equation(&n, &w, 0.05),
            "E = 20.03 + 0.69 a0 - 1.48 a1 + 0.30 a1^2"
        );
        // Leading negative term, and nothing above τ.
        assert_eq!(
            format_equation(&n[1..], &[-0.5, 0.0, 0.0, 0.0, 0.0], 0.05),
            "E = - 0.50 a0"
        );
        assert_eq!(format_equation(&n, &[0.0; 6], 0.05), "E = 0");
        assert_eq!(
            format_equation_for("KE'", &n[..2], &[0.1, 2.0], 0.05),
            "KE' = 0.10 + 2.00 a0"
        );
    }

    #[test]
    fn report_flags_spurious_terms_and_the_largest_error() {
        let n = names(&["1", "a0", "a1", "a0^2", "a1^2", "a0*a1"]);
        let w = [20.2f32, 1.01, 1.9, 0.08, 0.01, -0.2];
        let report = compare_with_exact(&n, &w, 20.0, &[1.0, 2.0], 0.05).unwrap();
        // Relative errors: intercept 0.2/20, a0 0.01/1, a1 0.1/2.
        let err = |t: &str| report.rows.iter().find(|r| r.term == t).unwrap().rel_error;
        assert!((err("1").unwrap() - 0.01).abs() < 1e-6);
        assert!((err("a0").unwrap() - 0.01).abs() < 1e-6);
        assert!((err("a1").unwrap() - 0.05).abs() < 1e-6);
        assert!((report.max_rel_error - 0.05).abs() < 1e-6);
        assert_eq!(report.max_rel_error_term.as_deref(), Some("a1"));
        assert!((report.intercept_rel_error - 0.01).abs() < 1e-6);
        assert!((report.max_coef_rel_error - 0.05).abs() < 1e-6);
        assert_eq!(report.spurious, ["a0^2", "a0*a1"]);
        // a1^2 is below τ and not in the model: no row.
        let terms: Vec<&str> = report.rows.iter().map(|r| r.term.as_str()).collect();
        assert_eq!(terms, ["1", "a0", "a1", "a0^2", "a0*a1"]);
        assert_eq!(report.exact_equation, "E = 20.00 + 1.00 a0 + 2.00 a1");
        let text = report.to_string();
        assert!(text.contains("E = 20.20 + 1.01 a0 + 1.90 a1 + 0.08 a0^2 - 0.20 a0*a1"));
        assert!(text.contains("spurious terms above tau: a0^2, a0*a1"));
        assert!(text.contains("5.000 % (a1)"), "{text}");
    }

    #[test]
    fn report_compares_a_model_without_intercept_term_by_term() {
        let exact = ExactModel {
            lhs: "KE'".into(),
            terms: vec![("s1^2".into(), 0.1), ("s1*s2".into(), 0.25)],
        };
        let n = names(&["1", "s1", "s1^2", "s1*s2", "a0^2"]);
        let w = [0.01f32, 0.0, 0.11, 0.25, 0.06];
        let report = compare_with_model(&n, &w, &exact, 0.05).unwrap();
        let terms: Vec<&str> = report.rows.iter().map(|r| r.term.as_str()).collect();
        assert_eq!(terms, ["s1^2", "s1*s2", "a0^2"]);
        assert_eq!(report.spurious, ["a0^2"]);
        assert!((report.max_rel_error - 0.1).abs() < 1e-6);
        assert_eq!(report.max_rel_error_term.as_deref(), Some("s1^2"));
        assert_eq!(report.intercept_rel_error, 0.0);
        assert_eq!(report.exact_equation, "KE' = 0.10 s1^2 + 0.25 s1*s2");
        let text = report.to_string();
        assert!(
            text.contains("KE' = 0.11 s1^2 + 0.25 s1*s2 + 0.06 a0^2"),
            "{text}"
        );
        assert!(
            text.contains("largest relative error: 10.000 % (s1^2)\n"),
            "{text}"
        );
    }

    #[test]
    fn report_counts_missing_exact_terms_as_fully_wrong() {
        // The library has no a1: its learned value is 0, so its relative error is 100 %.
        let n = names(&["1", "a0"]);
        let report = compare_with_exact(&n, &[5.0, 1.0], 5.0, &[1.0, 0.5], 0.05).unwrap();
        let last = report.rows.last().unwrap();
        assert_eq!(last.term, "a1");
        assert_eq!(last.rel_error, Some(1.0));
        assert_eq!(report.max_rel_error, 1.0);
        assert!(report.spurious.is_empty());
        assert!(compare_with_exact(&n, &[1.0], 5.0, &[1.0], 0.05).is_err());
    }
}
