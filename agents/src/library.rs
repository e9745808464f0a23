//! The candidate-term library `L(s, a)` of Sparse-LC-TD3 (Algorithm 2): polynomials of the
//! state and action components, so that the surrogate's prediction is `o' = L(s, a) w`.
//!
//! Term 0 is always the constant 1 (the intercept). Then come the degree-1 terms, then the
//! degree-2 terms, and so on; within a degree the monomials are in lexicographic order of
//! their variables, state components before action components. A term is a product of
//! `(variable, power)` factors; without cross terms every factor list has one entry.
//!
//! Batches are `f32` and row-major (`batch × state_dim`, `batch × action_dim`), as the
//! learner's networks use them.

use lcrl_nn::{LengthMismatch, check_len};
use serde::{Deserialize, Serialize};

/// Highest polynomial degree a library may have.
pub const MAX_DEGREE: u32 = 4;

/// Default term budget. STLSQ keeps a `terms × terms` normal matrix in `f64` and factors it
/// (`terms³/3` flops); at 4096 terms that is 128 MiB and about 2·10¹⁰ flops, the most we want
/// to pay inside a training run. Gradient descent alone could afford more, so it is a config
/// value.
pub const DEFAULT_MAX_TERMS: usize = 4096;

/// Which components the library's polynomials are built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variables {
    State,
    Action,
    Both,
}

/// Shape of the library: which variables, the maximum total degree, and whether products
/// of different variables (cross terms) are included.
///
/// Defaults **(ours)**: actions only, degree 2, no cross terms, for every CEBAF size.
/// - Actions only: in the CEBAF problems the energy after a step depends on the gradients
///   the action sets, not on the previous ones in the state; state terms only add columns,
///   and the prototype's full library tangled the intercept with the `s_i²` terms (states
///   come from the unit ball, so `Σ s_i²` is nearly constant) for thousands of updates.
/// - Degree 2 rather than 1: the library should be able to express a non-linear answer, so
///   that a learned linear equation (the paper's finding) is a result and not an assumption.
/// - No cross terms: the energy is separable per cavity, `E = Σ l_i G_i`. With cross terms
///   the library grows as `(n+1)(n+2)/2` — 45 terms at n = 8, 153 at 16, 561 at 32, 19 701
///   at 197 (over the term budget) — and on 8D the prototype's full degree-2 library left
///   spurious cross terms up to 0.11 (above τ), while `[1, a_i, a_i²]` was clean (0.3 %).
///   Cross terms stay available by config wherever they fit the budget (n ≤ 32 at degree 2).
///   Over both s and a at n = 197 a full degree-2 library would have 78 210 terms.
///
/// Without cross terms the library has `1 + v·d` terms for `v` variables and degree `d`
/// (17 at n = 8, 395 at n = 197); with them `C(v + d, d)`. Each [`UnitCircle`] pair removes
/// some (see [`LibraryConfig::term_count`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LibraryConfig {
    pub variables: Variables,
    /// Maximum total degree, 1..=MAX_DEGREE.
    pub degree: u32,
    pub cross_terms: bool,
    /// Largest library accepted; a bigger one is refused with its size named.
    pub max_terms: usize,
    /// State components that are the cosine and sine of one angle; only read when the
    /// library uses the state. Empty (`[]`) for none.
    pub unit_circle: Vec<UnitCircle>,
}

/// Two state components `cos`, `sin` with `cos² + sin² = 1` (Pendulum's `cos θ`, `sin θ`).
///
/// On such states the columns `1`, `cos²` and `sin²` are linearly dependent, and so is
/// `cos²·x` with `x` and `sin²·x` for any other factor `x`: the least-squares fit of `w` has
/// no unique solution and gradient descent drifts along the free direction (on Pendulum it
/// learned `0.89 − 0.89 s0² − 0.80 s1²`, which is `0.09 s1²` in disguise). The library
/// therefore leaves out every term with `cos` to a power of 2 or more **(ours)**: on the
/// circle, `cos^k` reduces to `cos^(k mod 2)` times a polynomial in `sin` of no higher
/// degree, so the terms kept span the same functions and are independent; the fit is
/// unique. `cos²` rather than `sin²` goes because Pendulum's kinetic energy has
/// `sin² θ` (gravity's torque is `∝ sin θ`) and no `cos θ`: its exact equation stays one term,
/// `0.09 s1²`, instead of `0.09 − 0.09 s0²`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnitCircle {
    pub cos: usize,
    pub sin: usize,
}

impl Default for LibraryConfig {
    fn default() -> Self {
        Self::cebaf()
    }
}

impl LibraryConfig {
    /// The CEBAF default, the same for 8D to the north linac (reasons on the type).
    pub fn cebaf() -> Self {
        Self {
            variables: Variables::Action,
            degree: 2,
            cross_terms: false,
            max_terms: DEFAULT_MAX_TERMS,
            unit_circle: Vec::new(),
        }
    }

    /// Pendulum: the kinetic energy after a step,
    /// `½ I [θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt]²`, is a degree-2 polynomial with cross
    /// terms in the observation (s0, s1, s2) = (cos θ, sin θ, θ̇) and the action a0 (the
    /// torque is `u = 2 a0`), so the library needs both and their products: 15 terms, less
    /// `s0²`, which `cos² θ + sin² θ = 1` makes redundant ([`UnitCircle`]). The exact
    /// equation is `crate::pendulum::exact_kinetic_energy`; it holds wherever the speed is not
    /// clipped to ±8 rad/s.
    pub fn pendulum() -> Self {
        Self {
            variables: Variables::Both,
            degree: 2,
            cross_terms: true,
            max_terms: DEFAULT_MAX_TERMS,
            unit_circle: vec![UnitCircle { cos: 0, sin: 1 }],
        }
    }

    /// Number of terms this configuration gives over `variables` variables (the
    /// [`UnitCircle`] pairs among them when the library reads the state), without building
    /// it; saturates instead of overflowing.
    pub fn term_count(&self, variables: usize) -> u128 {
        let v = variables as u128;
        let d = u128::from(self.degree);
        let circles = if self.variables == Variables::Action {
            0
        } else {
            self.unit_circle.len() as u128
        };
        if self.cross_terms {
            // Monomials of degree ≤ d in which each of the k cosines has power 0 or 1: j of
            // them at power 1 times any monomial of degree ≤ d − j in the other v − k
            // variables, Σ_j C(k, j)·C(v − k + d − j, d − j).
            let k = circles.min(v);
            (0..=k.min(d))
                .map(|j| binomial(k, j).saturating_mul(binomial(v - k + d - j, d - j)))
                .fold(0, u128::saturating_add)
        } else {
            // Each cosine keeps only its degree-1 term.
            (1 + v * d).saturating_sub(circles * d.saturating_sub(1))
        }
    }
}

/// `C(n, k)`, built as `C(n − k + i, i) = C(n − k + i − 1, i − 1)·(n − k + i)/i`, exact at
/// every step; saturates.
fn binomial(n: u128, k: u128) -> u128 {
    if k > n {
        return 0;
    }
    let mut c: u128 = 1;
    for i in 1..=k {
        c = c.saturating_mul(n - k + i) / i;
    }
    c
}

/// Why a library cannot be built or used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LibraryError {
    #[error("library degree {degree} is outside 1..={MAX_DEGREE}")]
    InvalidDegree { degree: u32 },
    #[error(
        "library over {variables:?} has no variables (state_dim {state_dim}, action_dim \
         {action_dim})"
    )]
    NoVariables {
        variables: Variables,
        state_dim: usize,
        action_dim: usize,
    },
    #[error(
        "library over {variables} variables at degree {degree} (cross terms: {cross_terms}) \
         would have {terms} terms, over the budget of {budget}; lower the degree, drop cross \
         terms or the state variables, or raise max_terms"
    )]
    TooManyTerms {
        variables: usize,
        degree: u32,
        cross_terms: bool,
        terms: u128,
        budget: usize,
    },
    #[error(
        "library unit_circle pair (cos {cos}, sin {sin}) must name two different state \
         components below state_dim {state_dim}, each in one pair only"
    )]
    UnitCircle {
        cos: usize,
        sin: usize,
        state_dim: usize,
    },
    #[error("the library has no term {name}")]
    MissingTerm { name: String },
    #[error(transparent)]
    Shape(#[from] LengthMismatch),
}

/// Where a library variable is read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    State(usize),
    Action(usize),
}

impl Source {
    fn name(self) -> String {
        match self {
            Source::State(i) => state_variable_name(i),
            Source::Action(i) => action_variable_name(i),
        }
    }
}

/// Name of state component `i` in term names (`s2`).
pub fn state_variable_name(i: usize) -> String {
    format!("s{i}")
}

/// Name of action component `i` in term names (`a3`); the equation report matches the exact
/// model's linear terms by it.
pub fn action_variable_name(i: usize) -> String {
    format!("a{i}")
}

/// Name of the constant term.
pub const CONSTANT_NAME: &str = "1";

/// One factor `x^power` of a term.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Factor {
    source: Source,
    power: u32,
}

impl Factor {
    #[inline]
    fn read(&self, state: &[f32], action: &[f32]) -> f32 {
        match self.source {
            Source::State(i) => state[i],
            Source::Action(i) => action[i],
        }
    }
}

/// The library: its terms as factor lists, flattened (`factors[offsets[t]..offsets[t + 1]]`
/// are term t's factors; the constant has none).
#[derive(Debug, Clone)]
pub struct PolynomialLibrary {
    config: LibraryConfig,
    state_dim: usize,
    action_dim: usize,
    factors: Vec<Factor>,
    offsets: Vec<usize>,
}

impl PolynomialLibrary {
    /// Builds the library of `config` for a problem with these dimensions.
    pub fn new(
        config: LibraryConfig,
        state_dim: usize,
        action_dim: usize,
    ) -> Result<Self, LibraryError> {
        if config.degree == 0 || config.degree > MAX_DEGREE {
            return Err(LibraryError::InvalidDegree {
                degree: config.degree,
            });
        }
        let mut variables = Vec::new();
        if matches!(config.variables, Variables::State | Variables::Both) {
            variables.extend((0..state_dim).map(Source::State));
        }
        if matches!(config.variables, Variables::Action | Variables::Both) {
            variables.extend((0..action_dim).map(Source::Action));
        }
        if variables.is_empty() {
            return Err(LibraryError::NoVariables {
                variables: config.variables,
                state_dim,
                action_dim,
            });
        }
        let reads_state = matches!(config.variables, Variables::State | Variables::Both);
        let cosines = if reads_state {
            unit_circle_cosines(&config.unit_circle, state_dim)?
        } else {
            Vec::new()
        };
        // Refuse before enumerating: a refused library may be far too large to build.
        let terms = config.term_count(variables.len());
        if terms > config.max_terms as u128 {
            return Err(LibraryError::TooManyTerms {
                variables: variables.len(),
                degree: config.degree,
                cross_terms: config.cross_terms,
                terms,
                budget: config.max_terms,
            });
        }

        let mut factors = Vec::new();
        let mut offsets = vec![0];
        // Constant term: no factors.
        offsets.push(0);
        for degree in 1..=config.degree as usize {
            if config.cross_terms {
                // Every non-decreasing sequence of variable indices of this length is one
                // monomial; runs of equal indices become powers.
                let mut idx = vec![0usize; degree];
                loop {
                    let start = factors.len();
                    push_monomial(&variables, &idx, &mut factors);
                    if redundant_on_circle(&factors[start..], &cosines) {
                        factors.truncate(start);
                    } else {
                        offsets.push(factors.len());
                    }
                    if !next_multiset(&mut idx, variables.len()) {
                        break;
                    }
                }
            } else {
                for &source in &variables {
                    let factor = Factor {
                        source,
                        power: degree as u32,
                    };
                    if !redundant_on_circle(&[factor], &cosines) {
                        factors.push(factor);
                        offsets.push(factors.len());
                    }
                }
            }
        }
        debug_assert_eq!(offsets.len() as u128 - 1, terms);
        Ok(Self {
            config,
            state_dim,
            action_dim,
            factors,
            offsets,
        })
    }

    pub fn config(&self) -> &LibraryConfig {
        &self.config
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Number of terms (the length of `w`).
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Never true: every library has at least its constant term.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether the library reads state components (and so needs the state batch).
    pub fn uses_state(&self) -> bool {
        matches!(self.config.variables, Variables::State | Variables::Both)
    }

    fn term(&self, t: usize) -> &[Factor] {
        &self.factors[self.offsets[t]..self.offsets[t + 1]]
    }

    /// Human-readable term names: `1`, `a0`, `s2`, `a0^2`, `a0*a3`, `s1*a0^2`.
    pub fn term_names(&self) -> Vec<String> {
        (0..self.len())
            .map(|t| {
                let factors = self.term(t);
                if factors.is_empty() {
                    return CONSTANT_NAME.to_string();
                }
                factors
                    .iter()
                    .map(|f| match f.power {
                        1 => f.source.name(),
                        p => format!("{}^{p}", f.source.name()),
                    })
                    .collect::<Vec<_>>()
                    .join("*")
            })
            .collect()
    }

    /// Index of the degree-1 term `a_i`, if the library has it.
    pub fn linear_action_term(&self, i: usize) -> Option<usize> {
        (0..self.len()).find(|&t| {
            matches!(
                self.term(t),
                [Factor { source: Source::Action(j), power: 1 }] if *j == i
            )
        })
    }

    /// Weights that make `L(s, a) w` the linear model `intercept + Σ coefs_i a_i` (the exact
    /// CEBAF energy equation), or an error if the library lacks one of its terms.
    pub fn linear_action_weights(
        &self,
        intercept: f64,
        coefs: &[f64],
    ) -> Result<Vec<f32>, LibraryError> {
        let mut w = vec![0.0; self.len()];
        w[0] = intercept as f32;
        for (i, &c) in coefs.iter().enumerate() {
            let t = self
                .linear_action_term(i)
                .ok_or_else(|| LibraryError::MissingTerm {
                    name: action_variable_name(i),
                })?;
            w[t] = c as f32;
        }
        Ok(w)
    }

    /// Weights that make `L(s, a) w` the equation `Σ coef · term` given by term name (as
    /// [`PolynomialLibrary::term_names`] spells them), or an error naming a term the library
    /// lacks.
    pub fn weights_for_terms(&self, terms: &[(String, f64)]) -> Result<Vec<f32>, LibraryError> {
        let names = self.term_names();
        let mut w = vec![0.0; self.len()];
        for (name, c) in terms {
            let t = names
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| LibraryError::MissingTerm { name: name.clone() })?;
            w[t] = *c as f32;
        }
        Ok(w)
    }

    /// Zero weights except the intercept, set to the mean of `targets` **(ours)**. Starting
    /// gradient descent at 0 leaves the intercept (20 MeV on 8D, 1050 on the north linac)
    /// to be walked up at Adam's step size, ~lr per update; starting at the mean removes
    /// that transient. The paper does not say how it initialised `w`.
    pub fn intercept_initialised_weights(&self, targets: &[f32]) -> Vec<f32> {
        let mut w = vec![0.0; self.len()];
        if !targets.is_empty() {
            let sum: f64 = targets.iter().map(|&o| f64::from(o)).sum();
            w[0] = (sum / targets.len() as f64) as f32;
        }
        w
    }

    /// Checks the batch shapes; the state may be empty when the library does not use it.
    fn check_inputs(
        &self,
        state: &[f32],
        action: &[f32],
        batch: usize,
    ) -> Result<(), LibraryError> {
        if self.uses_state() {
            check_len("state batch", batch * self.state_dim, state.len())?;
        }
        check_len("action batch", batch * self.action_dim, action.len())?;
        Ok(())
    }

    fn row<'a>(&self, state: &'a [f32], action: &'a [f32], b: usize) -> (&'a [f32], &'a [f32]) {
        let s = if self.uses_state() {
            &state[b * self.state_dim..(b + 1) * self.state_dim]
        } else {
            &[]
        };
        let a = &action[b * self.action_dim..(b + 1) * self.action_dim];
        (s, a)
    }

    #[inline]
    fn term_value(&self, t: usize, s: &[f32], a: &[f32]) -> f32 {
        self.term(t)
            .iter()
            .map(|f| power(f.read(s, a), f.power))
            .product()
    }

    /// `out = L(s, a)`, `batch × len`, row-major.
    pub fn evaluate(
        &self,
        state: &[f32],
        action: &[f32],
        batch: usize,
        out: &mut [f32],
    ) -> Result<(), LibraryError> {
        self.check_inputs(state, action, batch)?;
        let len = self.len();
        check_len("library features", batch * len, out.len())?;
        rows_in_halves(out, len, batch * len, |b, out_row| {
            let (s, a) = self.row(state, action, b);
            for (t, x) in out_row.iter_mut().enumerate() {
                *x = self.term_value(t, s, a);
            }
        });
        Ok(())
    }

    /// `out_pred = L(s, a) w`, one prediction per row.
    pub fn predict(
        &self,
        w: &[f32],
        state: &[f32],
        action: &[f32],
        batch: usize,
        out_pred: &mut [f32],
    ) -> Result<(), LibraryError> {
        self.check_inputs(state, action, batch)?;
        check_len("library weights", self.len(), w.len())?;
        check_len("predictions", batch, out_pred.len())?;
        rows_in_halves(out_pred, 1, batch * w.len(), |b, p| {
            let (s, a) = self.row(state, action, b);
            p[0] = w
                .iter()
                .enumerate()
                .map(|(t, &wt)| wt * self.term_value(t, s, a))
                .sum();
        });
        Ok(())
    }

    /// `out = ∂(L(s, a) w)/∂a`, `batch × action_dim`: what the actor loss
    /// `β·C(L(s, π(s)) w)` needs to back-propagate through the surrogate into π.
    pub fn action_gradient(
        &self,
        w: &[f32],
        state: &[f32],
        action: &[f32],
        batch: usize,
        out: &mut [f32],
    ) -> Result<(), LibraryError> {
        self.check_inputs(state, action, batch)?;
        check_len("library weights", self.len(), w.len())?;
        check_len("action gradient", batch * self.action_dim, out.len())?;
        out.fill(0.0);
        rows_in_halves(out, self.action_dim, batch * w.len(), |b, g| {
            let (s, a) = self.row(state, action, b);
            for (t, &wt) in w.iter().enumerate() {
                if wt == 0.0 {
                    continue;
                }
                let factors = self.term(t);
                for (k, f) in factors.iter().enumerate() {
                    let Source::Action(j) = f.source else {
                        continue;
                    };
                    // d/da_j (a_j^p · rest) = p a_j^(p−1) · rest.
                    let mut d = f.power as f32 * power(a[j], f.power - 1);
                    for (m, other) in factors.iter().enumerate() {
                        if m != k {
                            d *= power(other.read(s, a), other.power);
                        }
                    }
                    g[j] += wt * d;
                }
            }
        });
        Ok(())
    }
}

/// Row-wise work below this many term evaluations stays on one thread (a few tens of
/// microseconds, against a few for a rayon `join`): the north linac's 395 terms over a batch
/// of 256 split, 8D's 17 do not.
const SPLIT_MIN_TERMS: usize = 1 << 15;

/// `row(b, out_row)` for every row b of `out` (rows `width` wide, in order); on a pool of two
/// threads (`td3.threads = 2`), when `terms` (the work) is large enough, the first and second
/// halves of the rows at once. Each row is computed alone, so the split changes no bit.
fn rows_in_halves(
    out: &mut [f32],
    width: usize,
    terms: usize,
    row: impl Fn(usize, &mut [f32]) + Sync,
) {
    if width == 0 {
        return;
    }
    let run = |first: usize, out: &mut [f32]| {
        for (i, out_row) in out.chunks_exact_mut(width).enumerate() {
            row(first + i, out_row);
        }
    };
    let rows = out.len() / width;
    if rows >= 2 && terms >= SPLIT_MIN_TERMS && lcrl_nn::on_pool_of_two_or_more() {
        let mid = rows / 2;
        let (top, bottom) = out.split_at_mut(mid * width);
        rayon::join(|| run(0, top), || run(mid, bottom));
    } else {
        run(0, out);
    }
}

/// `x^p` by binary exponentiation: the multiplications of `f32::powi` (compiler-builtins'
/// `__powisf2`) in the same order, so the same bits, but inlined. `powi` is an out-of-line
/// call per factor, and the library's loops make hundreds of thousands of them per update
/// (the north linac: 395 terms per row); `__powisf2` alone was 3 % of that update.
#[inline]
fn power(mut x: f32, mut p: u32) -> f32 {
    let mut r = 1.0f32;
    loop {
        if p & 1 == 1 {
            r *= x;
        }
        p >>= 1;
        if p == 0 {
            return r;
        }
        x *= x;
    }
}

/// The cosine components of `pairs`, checked: two different components below `state_dim`
/// per pair, no component in two pairs.
fn unit_circle_cosines(pairs: &[UnitCircle], state_dim: usize) -> Result<Vec<usize>, LibraryError> {
    let mut seen = Vec::new();
    for &UnitCircle { cos, sin } in pairs {
        if cos == sin
            || cos >= state_dim
            || sin >= state_dim
            || seen.contains(&cos)
            || seen.contains(&sin)
        {
            return Err(LibraryError::UnitCircle {
                cos,
                sin,
                state_dim,
            });
        }
        seen.extend([cos, sin]);
    }
    Ok(pairs.iter().map(|p| p.cos).collect())
}

/// Whether a term has one of the `cosines` to a power ≥ 2 (left out, see [`UnitCircle`]).
fn redundant_on_circle(term: &[Factor], cosines: &[usize]) -> bool {
    term.iter()
        .any(|f| f.power >= 2 && matches!(f.source, Source::State(i) if cosines.contains(&i)))
}

/// Appends the factors of the monomial whose (sorted) variable indices are `idx`.
fn push_monomial(variables: &[Source], idx: &[usize], factors: &mut Vec<Factor>) {
    let mut k = 0;
    while k < idx.len() {
        let mut run = 1;
        while k + run < idx.len() && idx[k + run] == idx[k] {
            run += 1;
        }
        factors.push(Factor {
            source: variables[idx[k]],
            power: run as u32,
        });
        k += run;
    }
}

/// Advances `idx` to the next non-decreasing sequence over `0..n` in lexicographic order;
/// false after the last one.
fn next_multiset(idx: &mut [usize], n: usize) -> bool {
    for pos in (0..idx.len()).rev() {
        if idx[pos] + 1 < n {
            let v = idx[pos] + 1;
            for x in &mut idx[pos..] {
                *x = v;
            }
            return true;
        }
    }
    false
}

/// Gradient-descent fit of the weights `w`, as in Algorithm 2: the batch MSE
/// `(1/B) Σ (L(s, a) w − o)²` and its gradient `(2/B) Lᵀ (L w − o)`. The agent applies its
/// optimiser (Adam) to the gradient; this only owns the scratch buffers.
#[derive(Debug, Clone, Default)]
pub struct WeightFit {
    features: Vec<f32>,
    residual: Vec<f32>,
}

impl WeightFit {
    pub fn new() -> Self {
        Self::default()
    }

    /// Evaluates the library on the batch, writes the MSE gradient into `grad` and returns
    /// the MSE.
    #[allow(clippy::too_many_arguments)]
    pub fn loss_and_gradient(
        &mut self,
        library: &PolynomialLibrary,
        w: &[f32],
        state: &[f32],
        action: &[f32],
        targets: &[f32],
        batch: usize,
        grad: &mut [f32],
    ) -> Result<f32, LibraryError> {
        self.features.resize(batch * library.len(), 0.0);
        library.evaluate(state, action, batch, &mut self.features)?;
        self.residual.resize(batch, 0.0);
        mse_gradient_into(
            &self.features,
            targets,
            w,
            batch,
            library.len(),
            grad,
            &mut self.residual,
        )
    }

    /// The features `L(s, a)` of the last batch (`batch × len`, row-major).
    pub fn features(&self) -> &[f32] {
        &self.features
    }
}

/// MSE of `features · w` against `targets` and its gradient `(2/rows) Lᵀ (L w − o)` into
/// `grad`; `features` is `rows × terms`, row-major.
pub fn mse_gradient(
    features: &[f32],
    targets: &[f32],
    w: &[f32],
    rows: usize,
    terms: usize,
    grad: &mut [f32],
) -> Result<f32, LibraryError> {
    let mut residual = vec![0.0; rows];
    mse_gradient_into(features, targets, w, rows, terms, grad, &mut residual)
}

fn mse_gradient_into(
    features: &[f32],
    targets: &[f32],
    w: &[f32],
    rows: usize,
    terms: usize,
    grad: &mut [f32],
    residual: &mut [f32],
) -> Result<f32, LibraryError> {
    check_len("library features", rows * terms, features.len())?;
    check_len("surrogate targets", rows, targets.len())?;
    check_len("library weights", terms, w.len())?;
    check_len("weight gradient", terms, grad.len())?;
    if rows == 0 {
        grad.fill(0.0);
        return Ok(0.0);
    }
    let mut sse = 0.0f64;
    for (b, r) in residual.iter_mut().enumerate() {
        let row = &features[b * terms..(b + 1) * terms];
        let pred: f32 = row.iter().zip(w).map(|(x, w)| x * w).sum();
        *r = pred - targets[b];
        sse += f64::from(*r) * f64::from(*r);
    }
    grad.fill(0.0);
    let scale = 2.0 / rows as f32;
    for (b, &r) in residual.iter().enumerate() {
        let row = &features[b * terms..(b + 1) * terms];
        let k = scale * r;
        for (g, x) in grad.iter_mut().zip(row) {
            *g += k * x;
        }
    }
    Ok((sse / rows as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cfg(variables: Variables, degree: u32, cross_terms: bool) -> LibraryConfig {
        LibraryConfig {
            variables,
            degree,
            cross_terms,
            max_terms: DEFAULT_MAX_TERMS,
            unit_circle: Vec::new(),
        }
    }

    /// Number of exponent vectors over `v` variables with total degree ≤ d (all monomials),
    /// or with a single non-zero exponent (no cross terms), and exponent ≤ 1 on the first
    /// `cosines` variables, by brute force.
    fn brute_force_count(v: usize, d: u32, cross: bool, cosines: usize) -> usize {
        let mut count = 0;
        let mut e = vec![0u32; v];
        loop {
            let total: u32 = e.iter().sum();
            let nonzero = e.iter().filter(|&&x| x > 0).count();
            let circle_ok = e[..cosines].iter().all(|&x| x <= 1);
            if total <= d && (cross || nonzero <= 1) && circle_ok {
                count += 1;
            }
            // Odometer over {0..=d}^v.
            let mut pos = 0;
            loop {
                if pos == v {
                    return count;
                }
                e[pos] += 1;
                if e[pos] <= d {
                    break;
                }
                e[pos] = 0;
                pos += 1;
            }
        }
    }

    #[test]
    fn term_counts_match_brute_force_enumeration() {
        let cases = [
            (Variables::Action, 8, 3, 2, true),
            (Variables::Action, 8, 3, 2, false),
            (Variables::Action, 8, 3, 3, true),
            (Variables::Action, 5, 2, 4, true),
            (Variables::State, 8, 3, 2, true),
            (Variables::Both, 3, 1, 2, true),
            (Variables::Both, 4, 4, 1, false),
            (Variables::Both, 4, 4, 3, false),
        ];
        for (vars, n, s, d, cross) in cases {
            // Library over n actions (state dim s) or s states.
            let (state_dim, action_dim) = (s, n);
            let lib = PolynomialLibrary::new(cfg(vars, d, cross), state_dim, action_dim).unwrap();
            let v = match vars {
                Variables::State => state_dim,
                Variables::Action => action_dim,
                Variables::Both => state_dim + action_dim,
            };
            assert_eq!(
                lib.len(),
                brute_force_count(v, d, cross, 0),
                "{vars:?} v={v} d={d}"
            );
            assert_eq!(lib.len() as u128, lib.config().term_count(v));
            let names = lib.term_names();
            let unique: std::collections::HashSet<_> = names.iter().collect();
            assert_eq!(unique.len(), names.len(), "term names repeat: {names:?}");
        }
        // The numbers quoted in the brief and the config's comment.
        let full8 = PolynomialLibrary::new(cfg(Variables::Action, 2, true), 8, 8).unwrap();
        assert_eq!(full8.len(), 45);
        let default8 = PolynomialLibrary::new(LibraryConfig::default(), 8, 8).unwrap();
        assert_eq!(default8.len(), 17);
        let north = PolynomialLibrary::new(LibraryConfig::cebaf(), 197, 197).unwrap();
        assert_eq!(north.len(), 395);
        let pendulum = PolynomialLibrary::new(LibraryConfig::pendulum(), 3, 1).unwrap();
        assert_eq!(pendulum.len(), 14);
    }

    #[test]
    fn unit_circle_pairs_drop_the_powers_of_their_cosine() {
        // (state_dim, action_dim, degree, cross terms, pairs): the cosines are the state
        // components 0, 2, ... so that brute force can take them as the first variables
        // after reordering; the counts do not depend on the order.
        let cases = [
            (3, 1, 2, true, 1),
            (3, 1, 3, true, 1),
            (3, 1, 4, true, 1),
            (4, 2, 3, true, 2),
            (4, 2, 2, false, 2),
            (3, 1, 4, false, 1),
            (2, 1, 1, true, 1),
        ];
        for (sd, ad, d, cross, pairs) in cases {
            let mut config = cfg(Variables::Both, d, cross);
            config.unit_circle = (0..pairs)
                .map(|p| UnitCircle {
                    cos: 2 * p,
                    sin: 2 * p + 1,
                })
                .collect();
            let lib = PolynomialLibrary::new(config.clone(), sd, ad).unwrap();
            assert_eq!(
                lib.len(),
                brute_force_count(sd + ad, d, cross, pairs),
                "{config:?}"
            );
            assert_eq!(lib.len() as u128, config.term_count(sd + ad), "{config:?}");
            let names = lib.term_names();
            for p in 0..pairs {
                // No factor s_cos^k with k ≥ 2 anywhere.
                let cos = format!("s{}^", 2 * p);
                assert!(
                    names.iter().all(|n| !n.contains(&cos)),
                    "{names:?} for {config:?}"
                );
            }
        }
        let names = PolynomialLibrary::new(LibraryConfig::pendulum(), 3, 1)
            .unwrap()
            .term_names();
        assert_eq!(
            names,
            [
                "1", "s0", "s1", "s2", "a0", "s0*s1", "s0*s2", "s0*a0", "s1^2", "s1*s2", "s1*a0",
                "s2^2", "s2*a0", "a0^2"
            ]
        );
        // Pairs are ignored by an action-only library and checked otherwise.
        let mut actions = LibraryConfig::pendulum();
        actions.variables = Variables::Action;
        actions.unit_circle.push(UnitCircle { cos: 7, sin: 7 });
        assert_eq!(PolynomialLibrary::new(actions, 3, 1).unwrap().len(), 3);
        for bad in [
            vec![UnitCircle { cos: 1, sin: 1 }],
            vec![UnitCircle { cos: 0, sin: 3 }],
            vec![UnitCircle { cos: 0, sin: 1 }, UnitCircle { cos: 2, sin: 1 }],
        ] {
            let config = LibraryConfig {
                unit_circle: bad,
                ..LibraryConfig::pendulum()
            };
            assert!(
                matches!(
                    PolynomialLibrary::new(config, 3, 1),
                    Err(LibraryError::UnitCircle { state_dim: 3, .. })
                ),
                "refused"
            );
        }
    }

    #[test]
    fn weights_for_terms_place_each_coefficient_by_name() {
        let lib = PolynomialLibrary::new(LibraryConfig::pendulum(), 3, 1).unwrap();
        let w = lib
            .weights_for_terms(&[("s1*s2".into(), 0.25), ("a0^2".into(), 0.015)])
            .unwrap();
        let names = lib.term_names();
        for (name, wt) in names.iter().zip(&w) {
            let want = match name.as_str() {
                "s1*s2" => 0.25,
                "a0^2" => 0.015,
                _ => 0.0,
            };
            assert_eq!(*wt, want, "{name}");
        }
        assert_eq!(
            lib.weights_for_terms(&[("s0^2".into(), 1.0)]),
            Err(LibraryError::MissingTerm {
                name: "s0^2".into()
            })
        );
    }

    #[test]
    fn oversized_and_invalid_libraries_are_refused() {
        let err = PolynomialLibrary::new(cfg(Variables::Both, 2, true), 197, 197).unwrap_err();
        // 394 variables: C(396, 2) = 396·395/2.
        let expected = 396 * 395 / 2;
        assert_eq!(
            err,
            LibraryError::TooManyTerms {
                variables: 394,
                degree: 2,
                cross_terms: true,
                terms: expected,
                budget: DEFAULT_MAX_TERMS
            }
        );
        assert!(err.to_string().contains(&expected.to_string()));
        // Actions only at 197 with cross terms: 198·199/2 = 19 701, also over.
        assert!(matches!(
            PolynomialLibrary::new(cfg(Variables::Action, 2, true), 197, 197),
            Err(LibraryError::TooManyTerms { terms: 19_701, .. })
        ));
        // A huge degree-4 request is refused without being enumerated (C(200 004, 4) terms).
        assert!(matches!(
            PolynomialLibrary::new(cfg(Variables::Both, 4, true), 100_000, 100_000),
            Err(LibraryError::TooManyTerms { terms, .. }) if terms > 1u128 << 60
        ));
        assert!(matches!(
            PolynomialLibrary::new(cfg(Variables::Action, 0, false), 1, 1),
            Err(LibraryError::InvalidDegree { degree: 0 })
        ));
        assert!(matches!(
            PolynomialLibrary::new(cfg(Variables::Action, 5, false), 1, 1),
            Err(LibraryError::InvalidDegree { degree: 5 })
        ));
        assert!(matches!(
            PolynomialLibrary::new(cfg(Variables::State, 2, false), 0, 4),
            Err(LibraryError::NoVariables { .. })
        ));
    }

    #[test]
    fn config_reads_from_serde_with_defaults_and_refuses_unknown_fields() {
        let c: LibraryConfig =
            serde_json::from_str(r#"{"variables": "both", "degree": 3}"#).unwrap();
        assert_eq!(c.variables, Variables::Both);
        assert_eq!(c.degree, 3);
        assert_eq!(c.cross_terms, LibraryConfig::default().cross_terms);
        assert_eq!(c.max_terms, DEFAULT_MAX_TERMS);
        assert!(c.unit_circle.is_empty());
        assert!(serde_json::from_str::<LibraryConfig>(r#"{"degre": 3}"#).is_err());
        assert!(serde_json::from_str::<LibraryConfig>(r#"{"variables": "all"}"#).is_err());
        let back: LibraryConfig =
            serde_json::from_str(&serde_json::to_string(&LibraryConfig::pendulum()).unwrap())
                .unwrap();
        assert_eq!(back, LibraryConfig::pendulum());
    }

    #[test]
    fn intercept_starts_at_the_target_mean() {
        let lib = PolynomialLibrary::new(LibraryConfig::cebaf(), 2, 2).unwrap();
        let w = lib.intercept_initialised_weights(&[19.0, 21.0, 20.5, 19.5]);
        assert_eq!(w.len(), 5);
        assert_eq!(w[0], 20.0);
        assert!(w[1..].iter().all(|&x| x == 0.0));
        assert!(
            lib.intercept_initialised_weights(&[])
                .iter()
                .all(|&x| x == 0.0)
        );
    }

    #[test]
    fn term_names_follow_the_documented_order() {
        let lib = PolynomialLibrary::new(cfg(Variables::Action, 2, true), 0, 3).unwrap();
        let expected = [
            "1", "a0", "a1", "a2", "a0^2", "a0*a1", "a0*a2", "a1^2", "a1*a2", "a2^2",
        ];
        assert_eq!(lib.term_names(), expected);
        let lib = PolynomialLibrary::new(cfg(Variables::Both, 2, false), 2, 1).unwrap();
        assert_eq!(
            lib.term_names(),
            ["1", "s0", "s1", "a0", "s0^2", "s1^2", "a0^2"]
        );
        let lib = PolynomialLibrary::new(cfg(Variables::Both, 3, true), 1, 1).unwrap();
        assert_eq!(
            lib.term_names(),
            [
                "1", "s0", "a0", "s0^2", "s0*a0", "a0^2", "s0^3", "s0^2*a0", "s0*a0^2", "a0^3"
            ]
        );
        assert_eq!(lib.linear_action_term(0), Some(2));
        assert_eq!(lib.linear_action_term(1), None);
    }

    #[test]
    fn evaluate_matches_hand_written_terms() {
        // Two actions, degree 3, cross terms.
        let lib = PolynomialLibrary::new(cfg(Variables::Action, 3, true), 0, 2).unwrap();
        let action = [0.5f32, -2.0, 3.0, 0.25, -1.5, 1.0];
        let mut out = vec![0.0; 3 * lib.len()];
        lib.evaluate(&[], &action, 3, &mut out).unwrap();
        for b in 0..3 {
            let (x, y) = (action[2 * b], action[2 * b + 1]);
            let expected = [
                1.0,
                x,
                y,
                x * x,
                x * y,
                y * y,
                x * x * x,
                x * x * y,
                x * y * y,
                y * y * y,
            ];
            assert_eq!(&out[b * 10..(b + 1) * 10], &expected);
        }
        // One state, one action, degree 2, cross terms; the state is read from its own batch.
        let lib = PolynomialLibrary::new(cfg(Variables::Both, 2, true), 1, 1).unwrap();
        let state = [2.0f32, -0.5];
        let action = [3.0f32, 4.0];
        let mut out = vec![0.0; 2 * lib.len()];
        lib.evaluate(&state, &action, 2, &mut out).unwrap();
        assert_eq!(
            out,
            [
                1.0, 2.0, 3.0, 4.0, 6.0, 9.0, 1.0, -0.5, 4.0, 0.25, -2.0, 16.0
            ]
        );
    }

    #[test]
    fn predict_is_features_times_weights() {
        let lib = PolynomialLibrary::new(cfg(Variables::Both, 2, true), 2, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let batch = 7;
        let state: Vec<f32> = (0..batch * 2)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let action: Vec<f32> = (0..batch * 3)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let w: Vec<f32> = (0..lib.len())
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let mut feats = vec![0.0; batch * lib.len()];
        lib.evaluate(&state, &action, batch, &mut feats).unwrap();
        let mut pred = vec![0.0; batch];
        lib.predict(&w, &state, &action, batch, &mut pred).unwrap();
        for b in 0..batch {
            let dot: f32 = feats[b * lib.len()..(b + 1) * lib.len()]
                .iter()
                .zip(&w)
                .map(|(x, w)| x * w)
                .sum();
            assert!((pred[b] - dot).abs() < 1e-5, "{} vs {dot}", pred[b]);
        }
    }

    #[test]
    fn linear_weights_reproduce_the_linac_energy() {
        // The exact CEBAF model, put into the default library, predicts the simulator's
        // energy from normalised actions.
        let lengths = [0.5, 0.7, 0.5];
        let (min, max) = ([3.0, 5.0, 3.0], [8.0, 19.0, 11.5]);
        let intercept: f64 = (0..3).map(|i| lengths[i] * (max[i] + min[i]) / 2.0).sum();
        let coefs: Vec<f64> = (0..3)
            .map(|i| lengths[i] * (max[i] - min[i]) / 2.0)
            .collect();
        let lib = PolynomialLibrary::new(LibraryConfig::cebaf(), 3, 3).unwrap();
        let w = lib.linear_action_weights(intercept, &coefs).unwrap();
        let action = [0.3f32, -0.8, 1.0, -1.0, 0.0, 0.5];
        let mut pred = [0.0; 2];
        lib.predict(&w, &[], &action, 2, &mut pred).unwrap();
        for b in 0..2 {
            let energy: f64 = (0..3)
                .map(|i| {
                    let a = f64::from(action[3 * b + i]);
                    let g = (a + 1.0) / 2.0 * (max[i] - min[i]) + min[i];
                    g * lengths[i]
                })
                .sum();
            assert!(
                (f64::from(pred[b]) - energy).abs() < 1e-5,
                "{} vs {energy}",
                pred[b]
            );
        }
        assert!(lib.linear_action_weights(1.0, &[1.0; 4]).is_err());
    }

    #[test]
    fn inlined_power_has_the_bits_of_powi() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut xs: Vec<f32> = (0..2000)
            .map(|_| rng.random_range(-3.0f32..3.0) * 10f32.powi(rng.random_range(-6..6)))
            .collect();
        xs.extend([
            0.0,
            -0.0,
            1.0,
            -1.0,
            f32::MIN_POSITIVE / 3.0,
            f32::MAX,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ]);
        for p in 0..=12u32 {
            for &x in &xs {
                // black_box: `powi` with a constant exponent may be folded by the compiler.
                let expected = x.powi(std::hint::black_box(p as i32));
                assert_eq!(power(x, p).to_bits(), expected.to_bits(), "{x}^{p}");
            }
        }
    }

    #[test]
    fn rows_split_over_two_threads_have_the_bits_of_one() {
        // The north linac's library (197 actions, degree 2: 395 terms) on a batch of 256,
        // above the split threshold, on one thread and on a pool of two.
        let (sd, ad, batch) = (3, 197, 256);
        let lib = PolynomialLibrary::new(LibraryConfig::cebaf(), sd, ad).unwrap();
        assert!(batch * lib.len() >= SPLIT_MIN_TERMS);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut draw =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let (state, action, w) = (draw(batch * sd), draw(batch * ad), draw(lib.len()));
        let run = || {
            let mut features = vec![0.0; batch * lib.len()];
            let mut pred = vec![0.0; batch];
            let mut grad = vec![0.0; batch * ad];
            lib.evaluate(&state, &action, batch, &mut features).unwrap();
            lib.predict(&w, &state, &action, batch, &mut pred).unwrap();
            lib.action_gradient(&w, &state, &action, batch, &mut grad)
                .unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            (bits(&features), bits(&pred), bits(&grad))
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let one = run();
        let two = pool.install(run);
        assert!(one.0 == two.0, "features differ");
        assert!(one.1 == two.1, "predictions differ");
        assert!(one.2 == two.2, "action gradients differ");
        // Rows differ from one another, so a half written at the wrong rows would show.
        assert_ne!(one.1[0], one.1[batch - 1]);
    }

    #[test]
    fn action_gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for config in [
            cfg(Variables::Both, 3, true),
            cfg(Variables::Action, 2, false),
            cfg(Variables::Both, 2, true),
        ] {
            let (sd, ad, batch) = (2, 3, 5);
            let lib = PolynomialLibrary::new(config.clone(), sd, ad).unwrap();
            let state: Vec<f32> = (0..batch * sd)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let action: Vec<f32> = (0..batch * ad)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let w: Vec<f32> = (0..lib.len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let mut grad = vec![0.0; batch * ad];
            lib.action_gradient(&w, &state, &action, batch, &mut grad)
                .unwrap();
            let h = 1e-2f32;
            for k in 0..batch * ad {
                let mut plus = action.clone();
                plus[k] += h;
                let mut minus = action.clone();
                minus[k] -= h;
                let (mut pp, mut pm) = (vec![0.0; batch], vec![0.0; batch]);
                lib.predict(&w, &state, &plus, batch, &mut pp).unwrap();
                lib.predict(&w, &state, &minus, batch, &mut pm).unwrap();
                let b = k / ad;
                let fd = (pp[b] - pm[b]) / (2.0 * h);
                // Central differences are exact up to h²·f'''/6 for these polynomials, plus
                // f32 round-off of about 1e-7·|f|/h.
                assert!(
                    (grad[k] - fd).abs() < 2e-3,
                    "{config:?} k={k}: {} vs {fd}",
                    grad[k]
                );
                // Other rows do not depend on this action.
                for other in (0..batch).filter(|&o| o != b) {
                    assert_eq!(pp[other], pm[other]);
                }
            }
        }
    }

    #[test]
    fn shape_errors_are_returned_not_panicked() {
        let lib = PolynomialLibrary::new(cfg(Variables::Both, 2, false), 2, 2).unwrap();
        let mut out = vec![0.0; 2 * lib.len()];
        assert!(lib.evaluate(&[0.0; 3], &[0.0; 4], 2, &mut out).is_err());
        assert!(lib.evaluate(&[0.0; 4], &[0.0; 3], 2, &mut out).is_err());
        assert!(
            lib.evaluate(&[0.0; 4], &[0.0; 4], 2, &mut out[1..])
                .is_err()
        );
        let mut pred = [0.0; 2];
        assert!(
            lib.predict(&[0.0; 3], &[0.0; 4], &[0.0; 4], 2, &mut pred)
                .is_err()
        );
        let mut grad = [0.0; 3];
        let w = vec![0.0; lib.len()];
        assert!(
            lib.action_gradient(&w, &[0.0; 4], &[0.0; 4], 2, &mut grad)
                .is_err()
        );
        let mut g = vec![0.0; lib.len()];
        assert!(mse_gradient(&out, &[0.0; 3], &w, 2, lib.len(), &mut g).is_err());
    }

    #[test]
    fn mse_gradient_matches_finite_differences() {
        let lib = PolynomialLibrary::new(cfg(Variables::Action, 2, true), 0, 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let batch = 16;
        let action: Vec<f32> = (0..batch * 3)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let targets: Vec<f32> = (0..batch).map(|_| rng.random_range(-3.0..3.0)).collect();
        let w: Vec<f32> = (0..lib.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut fit = WeightFit::new();
        let mut grad = vec![0.0; lib.len()];
        let loss = fit
            .loss_and_gradient(&lib, &w, &[], &action, &targets, batch, &mut grad)
            .unwrap();
        // The loss itself, recomputed from predictions in f64.
        let mse = |w: &[f32]| -> f64 {
            let mut p = vec![0.0; batch];
            lib.predict(w, &[], &action, batch, &mut p).unwrap();
            p.iter()
                .zip(&targets)
                .map(|(p, o)| (f64::from(*p) - f64::from(*o)).powi(2))
                .sum::<f64>()
                / batch as f64
        };
        assert!((f64::from(loss) - mse(&w)).abs() < 1e-4 * mse(&w));
        let h = 1e-2f32;
        for j in 0..lib.len() {
            let mut wp = w.clone();
            wp[j] += h;
            let mut wm = w.clone();
            wm[j] -= h;
            // The MSE is quadratic in w: central differences are exact up to round-off.
            let fd = (mse(&wp) - mse(&wm)) / (2.0 * f64::from(h));
            assert!(
                (f64::from(grad[j]) - fd).abs() < 1e-3,
                "j={j}: {} vs {fd}",
                grad[j]
            );
        }
    }

    /// Plain mini-batch gradient descent with the library's MSE gradient.
    fn fit_by_gradient_descent(
        lib: &PolynomialLibrary,
        state: &[f32],
        action: &[f32],
        targets: &[f32],
        steps: usize,
        lr: f32,
        seed: u64,
    ) -> Vec<f32> {
        let rows = targets.len();
        let batch = 256;
        let (sd, ad) = (lib.state_dim(), lib.action_dim());
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut w = vec![0.0f32; lib.len()];
        let mut grad = vec![0.0; lib.len()];
        let mut fit = WeightFit::new();
        let (mut bs, mut ba, mut bo) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..steps {
            bs.clear();
            ba.clear();
            bo.clear();
            for _ in 0..batch {
                let r = rng.random_range(0..rows);
                if lib.uses_state() {
                    bs.extend_from_slice(&state[r * sd..(r + 1) * sd]);
                }
                ba.extend_from_slice(&action[r * ad..(r + 1) * ad]);
                bo.push(targets[r]);
            }
            fit.loss_and_gradient(lib, &w, &bs, &ba, &bo, batch, &mut grad)
                .unwrap();
            for (w, g) in w.iter_mut().zip(&grad) {
                *w -= lr * g;
            }
        }
        w
    }

    #[test]
    fn gradient_descent_recovers_a_linear_model() {
        // An 8d-like linear energy model in the default library [1, a_i, a_i²].
        let intercept = 20.03f32;
        let coefs = [0.69f32, 1.48, 1.55, 0.74, 0.25, 1.13, 0.90, 1.29];
        let lib = PolynomialLibrary::new(LibraryConfig::cebaf(), 8, 8).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let rows = 4096;
        let action: Vec<f32> = (0..rows * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
        let targets: Vec<f32> = (0..rows)
            .map(|r| intercept + (0..8).map(|i| coefs[i] * action[r * 8 + i]).sum::<f32>())
            .collect();
        let w = fit_by_gradient_descent(&lib, &[], &action, &targets, 4000, 0.1, 5);
        let names = lib.term_names();
        assert!(
            (w[0] - intercept).abs() < 1e-3 * intercept,
            "intercept {}",
            w[0]
        );
        for (i, &c) in coefs.iter().enumerate() {
            let t = lib.linear_action_term(i).unwrap();
            assert!(
                (w[t] - c).abs() < 0.005 * c,
                "{}: {} vs {c}",
                names[t],
                w[t]
            );
        }
        for t in 9..lib.len() {
            assert!(w[t].abs() < 0.01, "{} = {}", names[t], w[t]);
        }
    }

    #[test]
    fn gradient_descent_recovers_a_quadratic_model_with_cross_terms() {
        // o = 1.5 − 0.7 a0 + 0.4 a1 + 0.9 a0² − 0.6 a0·a1 + 0.3 s0·a1 + 0.2 s0²
        let lib = PolynomialLibrary::new(cfg(Variables::Both, 2, true), 1, 2).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let rows = 4096;
        let state: Vec<f32> = (0..rows).map(|_| rng.random_range(-1.0..1.0)).collect();
        let action: Vec<f32> = (0..rows * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let truth: &[(&str, f32)] = &[
            ("1", 1.5),
            ("a0", -0.7),
            ("a1", 0.4),
            ("a0^2", 0.9),
            ("a0*a1", -0.6),
            ("s0*a1", 0.3),
            ("s0^2", 0.2),
        ];
        let targets: Vec<f32> = (0..rows)
            .map(|r| {
                let (s, x, y) = (state[r], action[2 * r], action[2 * r + 1]);
                1.5 - 0.7 * x + 0.4 * y + 0.9 * x * x - 0.6 * x * y + 0.3 * s * y + 0.2 * s * s
            })
            .collect();
        let w = fit_by_gradient_descent(&lib, &state, &action, &targets, 6000, 0.1, 7);
        for (name, wt) in lib.term_names().iter().zip(&w) {
            let expected = truth
                .iter()
                .find(|(n, _)| n == name)
                .map_or(0.0, |&(_, c)| c);
            assert!((wt - expected).abs() < 5e-3, "{name}: {wt} vs {expected}");
        }
    }
}
