//! Sequentially thresholded least squares (STLSQ, the optimiser of SINDy, Brunton et al.
//! 2016) for the library weights `w` of Sparse-LC-TD3.
//!
//! Differs from the paper **(ours)**: Algorithm 2 fits `w` by one gradient step on each
//! batch's MSE and never zeroes a coefficient; the small ones are only hidden by the printing
//! threshold τ. STLSQ instead solves least squares on the whole replay buffer, zeroes every
//! coefficient below λ (in coefficient units, as pysindy does) and re-solves on the terms
//! left, until the support stops changing. It is one of the "alternative optimisers" the
//! paper proposes, here to be measured against gradient descent.
//!
//! The buffer's rows are folded into the normal equations `Σ x xᵀ`, `Σ x o` in `f64` as they
//! arrive (and can be removed again when the ring buffer overwrites them), so a refit costs
//! `terms³` and not `rows · terms²`. Each solve scales the columns to unit RMS, tries Cholesky
//! and falls back to an SVD pseudo-inverse when the system is singular or nearly so
//! (duplicate or collinear columns, e.g. `a_i` and `a_i²` on a buffer of near-identical
//! actions). Matrices are owned, column-major `DMatrix` values, so every product nalgebra
//! computes here runs on contiguous storage.

use lcrl_nn::{LengthMismatch, check_len};
use nalgebra::{DMatrix, DVector, linalg::Cholesky};
use serde::{Deserialize, Serialize};

/// Rows converted to `f64` per product when accumulating the normal equations.
const CHUNK_ROWS: usize = 512;

/// Smallest Cholesky pivot (of the unit-diagonal scaled system) still trusted; below it the
/// system's condition number exceeds ~10¹⁰ and the SVD path is used.
const MIN_PIVOT: f64 = 1e-10;

/// Columns whose RMS is below this fraction of the largest column's are treated as empty.
const EMPTY_COLUMN: f64 = 1e-6;

/// Singular values below this fraction of the largest are treated as zero by the fallback.
const SVD_RELATIVE_EPS: f64 = 1e-10;

/// STLSQ settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StlsqConfig {
    /// λ: coefficients with `|w| < λ` are zeroed, in coefficient units (the paper's τ).
    pub threshold: f64,
    /// Thresholding passes at most; 0 gives plain least squares.
    pub max_iterations: usize,
    /// α of the ridge term `α‖w‖²` added to the MSE (0: none; the solve copes with singular
    /// systems without it, and any α biases the coefficients compared with the exact ones).
    pub ridge: f64,
}

impl Default for StlsqConfig {
    fn default() -> Self {
        Self {
            threshold: 0.05,
            max_iterations: 20,
            ridge: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StlsqError {
    #[error(transparent)]
    Shape(#[from] LengthMismatch),
    #[error("STLSQ needs at least one library term")]
    NoTerms,
    #[error("STLSQ has no rows to fit")]
    NoRows,
    #[error("row {row} of the STLSQ data is not finite")]
    NonFinite { row: usize },
    #[error("cannot remove {removing} rows from normal equations holding {held}")]
    RemovedTooMany { removing: usize, held: u64 },
    #[error("STLSQ {what} must be finite and non-negative, got {value}")]
    InvalidConfig { what: &'static str, value: f64 },
    #[error("STLSQ least-squares solve failed: {reason}")]
    SolveFailed { reason: String },
}

/// Result of a fit.
#[derive(Debug, Clone, PartialEq)]
pub struct StlsqFit {
    /// One weight per library term; exactly 0 off the support.
    pub weights: Vec<f32>,
    /// Number of non-zero weights.
    pub support: usize,
    /// Thresholding passes run.
    pub iterations: usize,
    /// The last pass removed no term (the support is a fixed point).
    pub converged: bool,
    /// Mean squared residual of the fitted weights over the rows held.
    pub mse: f64,
}

/// The normal equations of least squares on `(L, o)` rows: `Σ x xᵀ`, `Σ x o`, `Σ o²`.
#[derive(Debug, Clone)]
pub struct NormalEquations {
    terms: usize,
    rows: u64,
    gram: DMatrix<f64>,
    rhs: DVector<f64>,
    target_sq: f64,
}

impl NormalEquations {
    pub fn new(terms: usize) -> Result<Self, StlsqError> {
        if terms == 0 {
            return Err(StlsqError::NoTerms);
        }
        Ok(Self {
            terms,
            rows: 0,
            gram: DMatrix::zeros(terms, terms),
            rhs: DVector::zeros(terms),
            target_sq: 0.0,
        })
    }

    pub fn terms(&self) -> usize {
        self.terms
    }

    /// Rows currently folded in.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Adds `rows` rows (`features` is `rows × terms`, row-major).
    pub fn add_rows(
        &mut self,
        features: &[f32],
        targets: &[f32],
        rows: usize,
    ) -> Result<(), StlsqError> {
        self.accumulate(features, targets, rows, 1.0)?;
        self.rows += rows as u64;
        Ok(())
    }

    /// Removes rows added before (the replay buffer overwrote them). Exact up to `f64`
    /// round-off relative to the sums held.
    pub fn remove_rows(
        &mut self,
        features: &[f32],
        targets: &[f32],
        rows: usize,
    ) -> Result<(), StlsqError> {
        if rows as u64 > self.rows {
            return Err(StlsqError::RemovedTooMany {
                removing: rows,
                held: self.rows,
            });
        }
        self.accumulate(features, targets, rows, -1.0)?;
        self.rows -= rows as u64;
        Ok(())
    }

    /// The sums as one flat array, `[rows, Σ o², Σ x xᵀ (column-major), Σ x o]`, for
    /// checkpoints ([`NormalEquations::from_flat`] reads it back exactly).
    pub fn to_flat(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(2 + self.terms * (self.terms + 1));
        out.push(self.rows as f64);
        out.push(self.target_sq);
        out.extend_from_slice(self.gram.as_slice());
        out.extend_from_slice(self.rhs.as_slice());
        out
    }

    /// Normal equations of `terms` terms from [`NormalEquations::to_flat`]'s array.
    pub fn from_flat(terms: usize, flat: &[f64]) -> Result<Self, StlsqError> {
        let mut n = Self::new(terms)?;
        check_len("normal equations", 2 + terms * (terms + 1), flat.len())?;
        let rows = flat[0];
        if !(rows >= 0.0 && rows.fract() == 0.0 && rows < 2f64.powi(53)) {
            return Err(StlsqError::NonFinite { row: 0 });
        }
        n.rows = rows as u64;
        n.target_sq = flat[1];
        let g = terms * terms;
        n.gram.as_mut_slice().copy_from_slice(&flat[2..2 + g]);
        n.rhs.as_mut_slice().copy_from_slice(&flat[2 + g..]);
        Ok(n)
    }

    /// Forgets every row.
    pub fn clear(&mut self) {
        self.rows = 0;
        self.gram.fill(0.0);
        self.rhs.fill(0.0);
        self.target_sq = 0.0;
    }

    fn accumulate(
        &mut self,
        features: &[f32],
        targets: &[f32],
        rows: usize,
        sign: f64,
    ) -> Result<(), StlsqError> {
        let terms = self.terms;
        check_len("STLSQ features", rows * terms, features.len())?;
        check_len("STLSQ targets", rows, targets.len())?;
        // Refuse bad data before touching the sums, so a failed call changes nothing.
        for r in 0..rows {
            let finite = targets[r].is_finite()
                && features[r * terms..(r + 1) * terms]
                    .iter()
                    .all(|x| x.is_finite());
            if !finite {
                return Err(StlsqError::NonFinite { row: r });
            }
        }
        let mut start = 0;
        while start < rows {
            let n = CHUNK_ROWS.min(rows - start);
            let x = DMatrix::from_fn(n, terms, |i, j| {
                f64::from(features[(start + i) * terms + j])
            });
            let o = DVector::from_fn(n, |i, _| f64::from(targets[start + i]));
            let xt = x.transpose();
            self.gram.gemm(sign, &xt, &x, 1.0);
            self.rhs.gemv(sign, &xt, &o, 1.0);
            self.target_sq += sign * o.norm_squared();
            start += n;
        }
        Ok(())
    }

    /// STLSQ on the rows held.
    pub fn stlsq(&self, cfg: &StlsqConfig) -> Result<StlsqFit, StlsqError> {
        check_config("threshold", cfg.threshold)?;
        check_config("ridge", cfg.ridge)?;
        if self.rows == 0 {
            return Err(StlsqError::NoRows);
        }
        let n = self.rows as f64;
        // Column RMS. Empty columns carry no information and stay at weight 0; "empty"
        // is relative, because removing rows leaves round-off where a column was zeroed.
        let scale: Vec<f64> = (0..self.terms)
            .map(|j| (self.gram[(j, j)].max(0.0) / n).sqrt())
            .collect();
        let largest = scale.iter().copied().fold(0.0, f64::max);
        let mut active: Vec<usize> = (0..self.terms)
            .filter(|&j| scale[j] > EMPTY_COLUMN * largest)
            .collect();
        let mut w = vec![0.0f64; self.terms];
        let mut iterations = 0;
        let mut converged = false;
        loop {
            w.fill(0.0);
            if !active.is_empty() {
                let sol = self.solve(&active, &scale, cfg.ridge)?;
                for (&j, v) in active.iter().zip(sol) {
                    w[j] = v;
                }
            }
            if iterations == cfg.max_iterations {
                break;
            }
            iterations += 1;
            let keep: Vec<usize> = active
                .iter()
                .copied()
                .filter(|&j| w[j].abs() >= cfg.threshold)
                .collect();
            if keep.len() == active.len() {
                converged = true;
                break;
            }
            active = keep;
        }
        let mse = self.mse(&w);
        Ok(StlsqFit {
            weights: w.iter().map(|&v| v as f32).collect(),
            support: w.iter().filter(|v| **v != 0.0).count(),
            iterations,
            converged,
            mse,
        })
    }

    /// Least squares restricted to the `active` columns, in scaled units `z = D w`.
    fn solve(&self, active: &[usize], scale: &[f64], ridge: f64) -> Result<Vec<f64>, StlsqError> {
        let n = self.rows as f64;
        let k = active.len();
        // (G/n + α I) w = b/n, with w = D⁻¹ z: (D⁻¹ G D⁻¹ / n + α D⁻²) z = D⁻¹ b / n.
        // Symmetrised from the lower triangle, which is what Cholesky reads. Built again
        // for the fallback rather than cloned: at the term budget it is 128 MiB.
        let system = || {
            DMatrix::from_fn(k, k, |i, j| {
                let (r, c) = if i >= j { (i, j) } else { (j, i) };
                let (p, q) = (active[r], active[c]);
                let mut v = self.gram[(p, q)] / n / (scale[p] * scale[q]);
                if i == j {
                    v += ridge / (scale[p] * scale[p]);
                }
                v
            })
        };
        let b = DVector::from_fn(k, |i, _| self.rhs[active[i]] / n / scale[active[i]]);

        let z = match Cholesky::new(system()) {
            Some(ch) if min_pivot_squared(&ch) >= MIN_PIVOT => ch.solve(&b),
            _ => {
                let svd = system().svd(true, true);
                let largest = svd.singular_values.max();
                svd.solve(&b, SVD_RELATIVE_EPS * largest)
                    .map_err(|reason| StlsqError::SolveFailed {
                        reason: reason.to_string(),
                    })?
            }
        };
        let w: Vec<f64> = z.iter().zip(active).map(|(z, &j)| z / scale[j]).collect();
        if w.iter().any(|v| !v.is_finite()) {
            return Err(StlsqError::SolveFailed {
                reason: "non-finite coefficients".to_string(),
            });
        }
        Ok(w)
    }

    /// `(wᵀ G w − 2 wᵀ b + Σ o²) / n`, clamped at 0 against round-off.
    fn mse(&self, w: &[f64]) -> f64 {
        let w = DVector::from_column_slice(w);
        let gw = &self.gram * &w;
        ((w.dot(&gw) - 2.0 * w.dot(&self.rhs) + self.target_sq) / self.rows as f64).max(0.0)
    }
}

/// Smallest squared diagonal entry of the Cholesky factor: the smallest pivot of the
/// elimination, which bounds the scaled system's conditioning from below.
fn min_pivot_squared(ch: &Cholesky<f64, nalgebra::Dyn>) -> f64 {
    let l = ch.l_dirty();
    (0..l.nrows())
        .map(|i| l[(i, i)] * l[(i, i)])
        .fold(f64::INFINITY, f64::min)
}

/// STLSQ on `rows` rows of `features` (`rows × terms`, row-major) against `targets`.
pub fn stlsq(
    features: &[f32],
    targets: &[f32],
    rows: usize,
    terms: usize,
    cfg: &StlsqConfig,
) -> Result<Vec<f32>, StlsqError> {
    let mut normal = NormalEquations::new(terms)?;
    normal.add_rows(features, targets, rows)?;
    Ok(normal.stlsq(cfg)?.weights)
}

fn check_config(what: &'static str, value: f64) -> Result<(), StlsqError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(StlsqError::InvalidConfig { what, value })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::equation::compare_with_exact;
    use crate::library::{LibraryConfig, PolynomialLibrary, Variables};
    use lcrl_physics::{Cavity, CavityType, Linac};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn random_features(rows: usize, terms: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let f = (0..rows * terms)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let o = (0..rows).map(|_| rng.random_range(-5.0..5.0)).collect();
        (f, o)
    }

    #[test]
    fn normal_equations_match_naive_sums() {
        // 3 terms takes nalgebra's small-matrix path, 12 its matrixmultiply path; 1300 rows
        // span several chunks.
        for (rows, terms) in [(1300, 3), (1300, 12), (7, 9)] {
            let (f, o) = random_features(rows, terms, terms as u64);
            let mut ne = NormalEquations::new(terms).unwrap();
            ne.add_rows(&f, &o, rows).unwrap();
            for p in 0..terms {
                let mut b = 0.0;
                for r in 0..rows {
                    b += f64::from(f[r * terms + p]) * f64::from(o[r]);
                }
                assert!((ne.rhs[p] - b).abs() < 1e-9 * (1.0 + b.abs()));
                for q in 0..terms {
                    let mut g = 0.0;
                    for r in 0..rows {
                        g += f64::from(f[r * terms + p]) * f64::from(f[r * terms + q]);
                    }
                    assert!(
                        (ne.gram[(p, q)] - g).abs() < 1e-9 * (1.0 + g.abs()),
                        "({p},{q}) {} vs {g}",
                        ne.gram[(p, q)]
                    );
                }
            }
            let sq: f64 = o.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
            assert!((ne.target_sq - sq).abs() < 1e-9 * sq);
        }
    }

    #[test]
    fn removing_rows_undoes_adding_them() {
        let terms = 8;
        let (f, o) = random_features(900, terms, 11);
        let mut ne = NormalEquations::new(terms).unwrap();
        ne.add_rows(&f, &o, 900).unwrap();
        ne.remove_rows(&f[600 * terms..], &o[600..], 300).unwrap();
        let mut only = NormalEquations::new(terms).unwrap();
        only.add_rows(&f[..600 * terms], &o[..600], 600).unwrap();
        assert_eq!(ne.rows(), 600);
        for p in 0..terms {
            assert!((ne.rhs[p] - only.rhs[p]).abs() < 1e-9);
            for q in 0..terms {
                assert!((ne.gram[(p, q)] - only.gram[(p, q)]).abs() < 1e-9);
            }
        }
        // A column that only the removed rows had is empty again up to round-off, left here
        // by hand: it gets weight 0 instead of a blow-up from dividing by its RMS.
        let mut ne = NormalEquations::new(2).unwrap();
        ne.add_rows(&[1.0, 0.0, 1.0, 0.0, 1.0, 0.0], &[3.0, 3.0, 3.0], 3)
            .unwrap();
        ne.gram[(1, 1)] = 1e-30;
        ne.gram[(0, 1)] = 2e-17;
        ne.gram[(1, 0)] = 2e-17;
        ne.rhs[1] = -3e-17;
        let fit = ne.stlsq(&StlsqConfig::default()).unwrap();
        assert!((fit.weights[0] - 3.0).abs() < 1e-6, "{:?}", fit.weights);
        assert_eq!(fit.weights[1], 0.0);
        let mut ne = NormalEquations::new(terms).unwrap();
        ne.add_rows(&f[..600 * terms], &o[..600], 600).unwrap();
        assert!(matches!(
            ne.remove_rows(&f, &o, 900),
            Err(StlsqError::RemovedTooMany { .. })
        ));
    }

    struct SparseProblem {
        lib: PolynomialLibrary,
        features: Vec<f32>,
        targets: Vec<f32>,
        /// Non-zero terms of the true model.
        truth: Vec<(String, f32)>,
    }

    /// Rows of a 6-action degree-2 library with cross terms and the sparse model
    /// `2 + a0 − 0.5 a3 + 0.8 a1·a4 + 0.3 a5²`, plus Gaussian noise of σ.
    fn sparse_problem(rows: usize, sigma: f64, seed: u64) -> SparseProblem {
        let config = LibraryConfig {
            variables: Variables::Action,
            degree: 2,
            cross_terms: true,
            ..LibraryConfig::default()
        };
        let lib = PolynomialLibrary::new(config, 0, 6).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let action: Vec<f32> = (0..rows * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let targets: Vec<f32> = (0..rows)
            .map(|r| {
                let a = |i: usize| f64::from(action[r * 6 + i]);
                let e = 2.0 + a(0) - 0.5 * a(3) + 0.8 * a(1) * a(4) + 0.3 * a(5) * a(5);
                (e + noise.sample(&mut rng)) as f32
            })
            .collect();
        let mut features = vec![0.0; rows * lib.len()];
        lib.evaluate(&[], &action, rows, &mut features).unwrap();
        let truth = [
            ("1", 2.0),
            ("a0", 1.0),
            ("a3", -0.5),
            ("a1*a4", 0.8),
            ("a5^2", 0.3),
        ]
        .iter()
        .map(|&(n, c)| (n.to_string(), c))
        .collect();
        SparseProblem {
            lib,
            features,
            targets,
            truth,
        }
    }

    fn expected_weight(truth: &[(String, f32)], name: &str) -> f32 {
        truth.iter().find(|(n, _)| n == name).map_or(0.0, |t| t.1)
    }

    #[test]
    fn recovers_a_sparse_model_exactly_without_noise() {
        let rows = 2000;
        let SparseProblem {
            lib,
            features,
            targets,
            truth,
        } = sparse_problem(rows, 0.0, 21);
        let mut ne = NormalEquations::new(lib.len()).unwrap();
        ne.add_rows(&features, &targets, rows).unwrap();
        let fit = ne.stlsq(&StlsqConfig::default()).unwrap();
        assert!(fit.converged);
        assert_eq!(fit.support, truth.len());
        assert!(fit.mse < 1e-10, "mse {}", fit.mse);
        for (name, &w) in lib.term_names().iter().zip(&fit.weights) {
            let e = expected_weight(&truth, name);
            if e == 0.0 {
                assert_eq!(w, 0.0, "{name}");
            } else {
                assert!((w - e).abs() < 1e-5, "{name}: {w} vs {e}");
            }
        }
        // The free function gives the same weights.
        let w = stlsq(
            &features,
            &targets,
            rows,
            lib.len(),
            &StlsqConfig::default(),
        )
        .unwrap();
        assert_eq!(w, fit.weights);
    }

    #[test]
    fn with_noise_recovers_within_tolerance_and_zeroes_spurious_terms() {
        let rows = 4000;
        let sigma = 0.02;
        let SparseProblem {
            lib,
            features,
            targets,
            truth,
        } = sparse_problem(rows, sigma, 22);
        let mut ne = NormalEquations::new(lib.len()).unwrap();
        ne.add_rows(&features, &targets, rows).unwrap();
        // Plain least squares spreads the noise over every term.
        let plain = ne
            .stlsq(&StlsqConfig {
                max_iterations: 0,
                ..StlsqConfig::default()
            })
            .unwrap();
        let names = lib.term_names();
        let spurious_plain = names
            .iter()
            .zip(&plain.weights)
            .filter(|(n, w)| expected_weight(&truth, n) == 0.0 && w.abs() > 1e-4)
            .count();
        assert!(
            spurious_plain > 10,
            "only {spurious_plain} non-zero spurious terms"
        );
        let fit = ne.stlsq(&StlsqConfig::default()).unwrap();
        assert!(fit.converged);
        for (name, &w) in names.iter().zip(&fit.weights) {
            let e = expected_weight(&truth, name);
            if e == 0.0 {
                assert_eq!(w, 0.0, "{name}");
            } else {
                // Standard error of each coefficient is about σ/√rows · (a few) ≈ 1e-3.
                assert!((w - e).abs() < 5e-3, "{name}: {w} vs {e}");
            }
        }
        // The residual is the noise.
        assert!(
            (fit.mse.sqrt() - sigma).abs() < 0.1 * sigma,
            "rms {}",
            fit.mse.sqrt()
        );
        // A ridge term shrinks the coefficients towards zero.
        let ridged = ne
            .stlsq(&StlsqConfig {
                ridge: 0.1,
                ..StlsqConfig::default()
            })
            .unwrap();
        let t = names.iter().position(|n| n == "a0").unwrap();
        assert!(ridged.weights[t] < fit.weights[t] - 0.01);
    }

    #[test]
    fn singular_systems_fall_back_to_the_minimum_norm_solution() {
        // Columns [1, x, x, 0]: x is duplicated and the last column is empty.
        let rows = 50;
        let mut f = Vec::new();
        let mut o = Vec::new();
        for r in 0..rows {
            let x = r as f32 / 10.0 - 2.0;
            f.extend_from_slice(&[1.0, x, x, 0.0]);
            o.push(1.0 + 2.0 * x);
        }
        let mut ne = NormalEquations::new(4).unwrap();
        ne.add_rows(&f, &o, rows).unwrap();
        // The system on the three non-empty columns is singular: the fallback is taken.
        let g = DMatrix::from_fn(3, 3, |i, j| ne.gram[(i, j)]);
        assert!(Cholesky::new(g).is_none_or(|c| min_pivot_squared(&c) < MIN_PIVOT));
        let fit = ne.stlsq(&StlsqConfig::default()).unwrap();
        let w = &fit.weights;
        assert!((w[0] - 1.0).abs() < 1e-5, "{w:?}");
        // Minimum norm splits the duplicated column's coefficient evenly.
        assert!(
            (w[1] - 1.0).abs() < 1e-5 && (w[2] - 1.0).abs() < 1e-5,
            "{w:?}"
        );
        assert_eq!(w[3], 0.0);
        assert!(fit.mse < 1e-10);
    }

    #[test]
    fn bad_input_is_refused() {
        let mut ne = NormalEquations::new(2).unwrap();
        assert!(matches!(
            ne.stlsq(&StlsqConfig::default()),
            Err(StlsqError::NoRows)
        ));
        assert!(matches!(
            ne.add_rows(&[1.0, f32::NAN], &[0.0], 1),
            Err(StlsqError::NonFinite { row: 0 })
        ));
        assert_eq!(ne.rows(), 0);
        assert!(matches!(
            ne.add_rows(&[1.0, 2.0, 3.0], &[0.0], 1),
            Err(StlsqError::Shape(_))
        ));
        ne.add_rows(&[1.0, 2.0], &[0.0], 1).unwrap();
        for cfg in [
            StlsqConfig {
                threshold: -1.0,
                ..StlsqConfig::default()
            },
            StlsqConfig {
                ridge: f64::NAN,
                ..StlsqConfig::default()
            },
        ] {
            assert!(matches!(
                ne.stlsq(&cfg),
                Err(StlsqError::InvalidConfig { .. })
            ));
        }
        assert!(matches!(NormalEquations::new(0), Err(StlsqError::NoTerms)));
    }

    /// The 8d linac of docs/tables.md (zone 1L10); only lengths and gradient
    /// limits enter the energy, the other columns are the spec's too.
    fn linac_8d() -> Linac {
        let rows: [(f64, f64, f64, f64, f64); 8] = [
            (5.224e9, -3.9364e7, 1.866, 6.217, 5.76),
            (6.612e9, -2.0775e7, 1.186, 9.666, 8.92),
            (4.299e9, -1.2698e7, 1.441, 9.697, 9.2),
            (5.687e9, -4.0025e7, 2.121, 6.382, 5.96),
            (4.762e9, -7.4406e7, 2.461, 4.388, 4.0),
            (7.075e9, -3.1277e7, 1.356, 8.273, 7.52),
            (4.916e9, -2.8214e7, 1.696, 7.103, 6.6),
            (6.15e9, -2.3091e7, 1.271, 8.763, 8.16),
        ];
        Linac::new(
            rows.iter()
                .enumerate()
                .map(|(i, &(q0, c2, slope, offset, max))| Cavity {
                    id: format!("1L10-{}", i + 1),
                    kind: CavityType::C20,
                    length: 0.5,
                    shunt_impedance: 960.0,
                    q0,
                    q_curve: Some(lcrl_physics::cavity::QCurve {
                        c2,
                        c1: 0.0,
                        c0: q0,
                    }),
                    trip: Some(lcrl_physics::cavity::TripModel { slope, offset }),
                    max_gset: max,
                    ops_gset_max: Some(max),
                })
                .collect(),
        )
    }

    /// Replay-buffer-like data on 8d: half uniform actions (warm-up), half clustered around
    /// one configuration (a converging policy with small exploration noise), which makes
    /// `a_i` and `a_i²` nearly collinear on that half. States from the unit ball.
    fn buffer_8d(linac: &Linac, rows: usize, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, 1.0).unwrap();
        let centre: Vec<f64> = (0..8).map(|_| rng.random_range(-0.6..0.6)).collect();
        let (mut states, mut actions, mut energies) = (Vec::new(), Vec::new(), Vec::new());
        for r in 0..rows {
            let g: Vec<f64> = (0..10).map(|_| normal.sample(&mut rng)).collect();
            let norm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            states.extend(g[..8].iter().map(|x| (x / norm) as f32));
            let a: Vec<f64> = if r % 2 == 0 {
                (0..8).map(|_| rng.random_range(-1.0..1.0)).collect()
            } else {
                centre
                    .iter()
                    .map(|c| (c + 0.02 * normal.sample(&mut rng)).clamp(-1.0, 1.0))
                    .collect()
            };
            let a32: Vec<f32> = a.iter().map(|&x| x as f32).collect();
            // Energy from the simulator at the actions as the learner stores them.
            let a_stored: Vec<f64> = a32.iter().map(|&x| f64::from(x)).collect();
            energies.push(linac.energy(&linac.gradients_from_actions(&a_stored)) as f32);
            actions.extend(a32);
        }
        (states, actions, energies)
    }

    #[test]
    fn recovers_the_8d_energy_equation() {
        let shipped = lcrl_physics::Problem::by_name("8d")
            .unwrap()
            .shipped_table()
            .unwrap();
        // The shipped table, and the spec's values typed in here.
        for linac in [shipped, linac_8d()] {
            let (intercept, coefs) = linac.energy_equation();
            let rows = 3000;
            let (states, actions, energies) = buffer_8d(&linac, rows, 31);
            for variables in [Variables::Action, Variables::Both] {
                let config = LibraryConfig {
                    variables,
                    ..LibraryConfig::cebaf()
                };
                let lib = PolynomialLibrary::new(config, 8, 8).unwrap();
                let mut features = vec![0.0; rows * lib.len()];
                lib.evaluate(&states, &actions, rows, &mut features)
                    .unwrap();
                let w = stlsq(
                    &features,
                    &energies,
                    rows,
                    lib.len(),
                    &StlsqConfig::default(),
                )
                .unwrap();
                let names = lib.term_names();
                let report = compare_with_exact(&names, &w, intercept, &coefs, 0.05).unwrap();
                assert!(report.spurious.is_empty(), "{report}");
                assert!(report.intercept_rel_error < 1e-3, "{report}");
                assert!(report.max_coef_rel_error < 1e-2, "{report}");
                // Every term outside the exact model was zeroed, not merely below τ.
                let support = w.iter().filter(|x| **x != 0.0).count();
                assert_eq!(support, 9, "{report}");
            }
        }
    }
}
