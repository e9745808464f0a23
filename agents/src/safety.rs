//! The safety filter **(ours)**: on a machine behind an energy interlock, each target an
//! actor is about to send is first projected onto the band that the agent's own model of
//! the constrained observable predicts, so that a move the model expects to leave the band
//! is never tried.
//!
//! The model is the LC agents' surrogate: Sparse-LC-TD3's `Ô = L(s, a) w`, LC-TD3's network
//! `O_ξ(s, a)`. The learner sends it to its actors with each policy ([`SafetyModel`],
//! bincode); TD3 has no model and its actors no filter.
//!
//! The projection moves the target `a` the least distance (Euclidean, in the policy's
//! action units, within the action box `[−1, 1]`) that brings `Ô(s, a)` into the band.
//! Each iteration linearises `Ô` at `a` and projects onto the slab of the linearisation,
//! `a ← a − (Ô(a) − clamp(Ô(a))) ∇Ô / |∇Ô|²`, over the components not held at a bound of
//! the box. On CEBAF Sparse-LC-TD3 learns a linear equation, so the first iteration is the
//! exact closed-form projection onto the slab; LC-TD3's network takes a few such gradient
//! steps.

use lcrl_nn::{Activation, Layout, Mlp, Workspace};
use serde::{Deserialize, Serialize};

use crate::library::{LibraryConfig, PolynomialLibrary};

/// Iterations of the projection: one suffices for a linear model whose projection stays
/// inside the box; each component the box stops takes one more, and a curved model a few.
pub const MAX_ITERATIONS: usize = 32;

/// Largest model message an actor decodes (bytes). A network surrogate of two hidden
/// layers of 256 on the north linac's 394 inputs is 1.4 MB; this leaves room for wider
/// ones and refuses a message that would make the actor allocate without bound.
pub const MAX_MODEL_BYTES: usize = 64 << 20;

/// The agent's model of the constrained observable and the band its training constraint
/// keeps (the problem's band narrowed by `constraint.margin`): what an actor's filter needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyModel {
    pub lower: f64,
    pub upper: f64,
    pub model: ObservableModel,
}

/// A surrogate of the constrained observable, as data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ObservableModel {
    /// Sparse-LC-TD3: `Ô = L(s, a) w`.
    Library {
        config: LibraryConfig,
        state_dim: usize,
        action_dim: usize,
        weights: Vec<f32>,
    },
    /// LC-TD3: `Ô = mean + std · O_ξ([s, a])`.
    Network {
        state_dim: usize,
        action_dim: usize,
        sizes: Vec<usize>,
        activations: Vec<Activation>,
        params: Vec<f32>,
        mean: f32,
        std: f32,
    },
}

#[derive(Debug, thiserror::Error)]
pub enum SafetyError {
    #[error("safety model message: {0}")]
    Decode(String),
    #[error("safety model: {0}")]
    Invalid(String),
    #[error("safety filter: {0}")]
    Shape(String),
}

fn invalid(what: impl Into<String>) -> SafetyError {
    SafetyError::Invalid(what.into())
}

impl SafetyModel {
    pub fn to_bytes(&self) -> Result<Vec<u8>, SafetyError> {
        bincode::serde::encode_to_vec(self, bincode::config::standard())
            .map_err(|e| SafetyError::Decode(e.to_string()))
    }

    /// Decodes another process's message, refusing one over [`MAX_MODEL_BYTES`] or with
    /// bytes left over; [`SafetyFilter::new`] checks what it says.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, SafetyError> {
        if bytes.len() > MAX_MODEL_BYTES {
            return Err(SafetyError::Decode(format!(
                "{} bytes, more than the {MAX_MODEL_BYTES} accepted",
                bytes.len()
            )));
        }
        let config = bincode::config::standard().with_limit::<MAX_MODEL_BYTES>();
        let (model, read) = bincode::serde::decode_from_slice(bytes, config)
            .map_err(|e| SafetyError::Decode(e.to_string()))?;
        if read != bytes.len() {
            return Err(SafetyError::Decode(format!(
                "{} bytes after the model",
                bytes.len() - read
            )));
        }
        Ok(model)
    }
}

/// The model built for evaluation: `Ô(s, a)` and `∂Ô/∂a` at one `(s, a)`.
enum Evaluator {
    Library {
        library: PolynomialLibrary,
        weights: Vec<f32>,
    },
    Network {
        net: Mlp,
        ws: Workspace,
        state_dim: usize,
        action_dim: usize,
        mean: f32,
        std: f32,
    },
}

impl Evaluator {
    fn build(model: ObservableModel) -> Result<Self, SafetyError> {
        match model {
            ObservableModel::Library {
                config,
                state_dim,
                action_dim,
                weights,
            } => {
                let library = PolynomialLibrary::new(config, state_dim, action_dim)
                    .map_err(|e| invalid(e.to_string()))?;
                if weights.len() != library.len() {
                    return Err(invalid(format!(
                        "{} weights for a library of {} terms",
                        weights.len(),
                        library.len()
                    )));
                }
                if weights.iter().any(|w| !w.is_finite()) {
                    return Err(invalid("a library weight is not finite"));
                }
                Ok(Self::Library { library, weights })
            }
            ObservableModel::Network {
                state_dim,
                action_dim,
                sizes,
                activations,
                params,
                mean,
                std,
            } => {
                let layout = Layout::new(sizes, activations).map_err(|e| invalid(e.to_string()))?;
                if layout.input_dim() != state_dim + action_dim || layout.output_dim() != 1 {
                    return Err(invalid(format!(
                        "a network of {layout} for {state_dim} state and {action_dim} action \
                         inputs and one output"
                    )));
                }
                if params.iter().any(|p| !p.is_finite()) || !mean.is_finite() {
                    return Err(invalid("a network parameter is not finite"));
                }
                if !(std.is_finite() && std > 0.0) {
                    return Err(invalid(format!("target scale std {std}")));
                }
                let net = Mlp::from_params(layout, &params).map_err(|e| invalid(e.to_string()))?;
                Ok(Self::Network {
                    ws: net.workspace(1),
                    net,
                    state_dim,
                    action_dim,
                    mean,
                    std,
                })
            }
        }
    }

    fn dims(&self) -> (usize, usize) {
        match self {
            Self::Library { library, .. } => (library.state_dim(), library.action_dim()),
            Self::Network {
                state_dim,
                action_dim,
                ..
            } => (*state_dim, *action_dim),
        }
    }

    /// `Ô(s, a)`, with `∂Ô/∂a` written to `grad`.
    fn value_and_gradient(
        &mut self,
        state: &[f32],
        action: &[f32],
        grad: &mut [f32],
    ) -> Result<f64, SafetyError> {
        let shape = |e: &dyn std::fmt::Display| SafetyError::Shape(e.to_string());
        match self {
            Self::Library { library, weights } => {
                let s = if library.uses_state() { state } else { &[] };
                let mut o = [0.0f32];
                library
                    .predict(weights, s, action, 1, &mut o)
                    .map_err(|e| shape(&e))?;
                library
                    .action_gradient(weights, s, action, 1, grad)
                    .map_err(|e| shape(&e))?;
                Ok(f64::from(o[0]))
            }
            Self::Network {
                net,
                ws,
                state_dim,
                action_dim,
                mean,
                std,
            } => {
                let input = ws.input_mut(1).map_err(|e| shape(&e))?;
                input[..*state_dim].copy_from_slice(state);
                input[*state_dim..].copy_from_slice(action);
                let z = net.forward_in_place(ws).map_err(|e| shape(&e))?[0];
                let cols = *state_dim..*state_dim + *action_dim;
                let dz = net.input_grad(ws, &[*std], cols).map_err(|e| shape(&e))?;
                grad.copy_from_slice(dz);
                Ok(f64::from(*mean + *std * z))
            }
        }
    }
}

/// What one projection did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// The model's prediction at the target as asked for.
    pub predicted_before: f64,
    /// The prediction at the target as projected.
    pub predicted_after: f64,
    /// Whether the target was moved.
    pub moved: bool,
    /// Whether the prediction at the projected target lies in the band (false when the
    /// box or a flat model would not let it get there: the target is then the nearest
    /// the iterations reached).
    pub in_band: bool,
}

/// Projects targets onto the band an agent's model predicts.
pub struct SafetyFilter {
    evaluator: Evaluator,
    lower: f64,
    upper: f64,
    grad: Vec<f32>,
}

impl SafetyFilter {
    /// Builds the filter from another process's model, checking it: a library or network
    /// of the sizes given, finite weights, a band `lower ≤ upper` with at least one finite
    /// side.
    pub fn new(model: SafetyModel) -> Result<Self, SafetyError> {
        let SafetyModel {
            lower,
            upper,
            model,
        } = model;
        if lower.is_nan()
            || upper.is_nan()
            || lower > upper
            || !(lower.is_finite() || upper.is_finite())
        {
            return Err(invalid(format!("band [{lower}, {upper}]")));
        }
        let evaluator = Evaluator::build(model)?;
        let (_, action_dim) = evaluator.dims();
        Ok(Self {
            evaluator,
            lower,
            upper,
            grad: vec![0.0; action_dim],
        })
    }

    /// `(state_dim, action_dim)` of the model.
    pub fn dims(&self) -> (usize, usize) {
        self.evaluator.dims()
    }

    /// The band the filter projects onto.
    pub fn band(&self) -> (f64, f64) {
        (self.lower, self.upper)
    }

    /// Moves `action` (the policy's units, in `[−1, 1]`) onto the predicted band for
    /// `state`; a target the model already predicts in band is left as it is.
    pub fn project(
        &mut self,
        state: &[f32],
        action: &mut [f32],
    ) -> Result<Projection, SafetyError> {
        let (state_dim, action_dim) = self.evaluator.dims();
        if state.len() != state_dim || action.len() != action_dim {
            return Err(SafetyError::Shape(format!(
                "a model of {state_dim} state and {action_dim} action components given {} and {}",
                state.len(),
                action.len()
            )));
        }
        let mut o = self
            .evaluator
            .value_and_gradient(state, action, &mut self.grad)?;
        let predicted_before = o;
        let mut moved = false;
        for _ in 0..MAX_ITERATIONS {
            let goal = o.clamp(self.lower, self.upper);
            if !o.is_finite() || o == goal {
                break;
            }
            // Moving along −sign(o − goal)·∇Ô lowers the excess; a component at a bound of
            // the box that this direction would push further out is held.
            let excess = o - goal;
            let free = |a: f32, g: f32| {
                let step = -excess * f64::from(g);
                !((a >= 1.0 && step > 0.0) || (a <= -1.0 && step < 0.0))
            };
            let norm2: f64 = action
                .iter()
                .zip(&self.grad)
                .filter(|&(&a, &g)| free(a, g))
                .map(|(_, &g)| f64::from(g) * f64::from(g))
                .sum();
            if !(norm2 > 0.0 && norm2.is_finite()) {
                break;
            }
            let t = excess / norm2;
            for (a, &g) in action.iter_mut().zip(&self.grad) {
                if free(*a, g) {
                    *a = ((f64::from(*a) - t * f64::from(g)) as f32).clamp(-1.0, 1.0);
                }
            }
            moved = true;
            o = self
                .evaluator
                .value_and_gradient(state, action, &mut self.grad)?;
        }
        Ok(Projection {
            predicted_before,
            predicted_after: o,
            moved,
            in_band: o >= self.lower && o <= self.upper,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::library::Variables;

    fn linear_library(coefs: &[f32], intercept: f32) -> SafetyModel {
        let config = LibraryConfig {
            variables: Variables::Action,
            degree: 2,
            ..LibraryConfig::cebaf()
        };
        let library = PolynomialLibrary::new(config.clone(), coefs.len(), coefs.len()).unwrap();
        let mut weights = vec![0.0; library.len()];
        weights[0] = intercept;
        for (i, &c) in coefs.iter().enumerate() {
            weights[library.linear_action_term(i).unwrap()] = c;
        }
        SafetyModel {
            lower: 19.9,
            upper: 20.1,
            model: ObservableModel::Library {
                config,
                state_dim: coefs.len(),
                action_dim: coefs.len(),
                weights,
            },
        }
    }

    /// The exact Euclidean projection of `a` onto `{lower ≤ b + c·a ≤ upper}` (no box).
    fn exact_slab_projection(a: &[f32], c: &[f32], b: f32, lower: f64, upper: f64) -> Vec<f64> {
        let e: f64 = f64::from(b)
            + a.iter()
                .zip(c)
                .map(|(&x, &y)| f64::from(x) * f64::from(y))
                .sum::<f64>();
        let goal = e.clamp(lower, upper);
        let cc: f64 = c.iter().map(|&y| f64::from(y) * f64::from(y)).sum();
        a.iter()
            .zip(c)
            .map(|(&x, &y)| f64::from(x) - (e - goal) / cc * f64::from(y))
            .collect()
    }

    #[test]
    fn a_linear_equation_is_projected_exactly_onto_its_slab() {
        let c = [0.69f32, 1.48, 0.35, 0.9, 1.1, 0.2, 0.75, 1.3];
        let mut filter = SafetyFilter::new(linear_library(&c, 20.0)).unwrap();
        let state = [0.0f32; 8];
        for (i, a0) in [
            [0.3f32, 0.2, -0.1, 0.25, 0.1, 0.0, 0.05, 0.1],
            [-0.2, -0.1, 0.0, -0.15, -0.2, 0.3, -0.1, -0.05],
        ]
        .iter()
        .enumerate()
        {
            let exact = exact_slab_projection(a0, &c, 20.0, 19.9, 20.1);
            let mut a = *a0;
            let p = filter.project(&state, &mut a).unwrap();
            assert!(p.moved && p.in_band, "case {i}: {p:?}");
            for (k, (&got, want)) in a.iter().zip(&exact).enumerate() {
                assert!(
                    (f64::from(got) - want).abs() < 1e-5,
                    "case {i} a{k}: {got} vs {want}"
                );
            }
            let bound = if p.predicted_before > 20.1 {
                20.1
            } else {
                19.9
            };
            assert!((p.predicted_after - bound).abs() < 1e-4, "{p:?}");
        }
    }

    #[test]
    fn a_target_predicted_in_band_is_left_alone() {
        let c = [1.0f32, 2.0, 0.5];
        let mut filter = SafetyFilter::new(linear_library(&c, 20.0)).unwrap();
        let mut a = [0.02f32, -0.01, 0.03];
        let before = a;
        let p = filter.project(&[0.0; 3], &mut a).unwrap();
        assert!(!p.moved && p.in_band);
        assert_eq!(a, before);
    }

    #[test]
    fn the_box_holds_and_the_rest_of_the_move_goes_to_the_free_components() {
        // E = 19 + a0 + a1 at (1, −0.5) is 19.5, below the band [19.9, 20.1]. The slab's
        // projection (1.2, −0.3) leaves the box; the projection within it holds a0 at 1 and
        // raises a1 alone by 0.4, to (1, −0.1).
        let mut filter = SafetyFilter::new(linear_library(&[1.0, 1.0], 19.0)).unwrap();
        let mut a = [1.0f32, -0.5];
        let p = filter.project(&[0.0; 2], &mut a).unwrap();
        assert!(p.in_band, "{p:?}");
        assert_eq!(a[0], 1.0);
        assert!((a[1] + 0.1).abs() < 1e-5, "{a:?}");
    }

    #[test]
    fn a_linear_network_takes_the_same_projection() {
        // A network with no hidden layer is the affine map `mean + std (W [s, a] + b)`.
        let (sd, ad) = (2, 3);
        let params = vec![0.0f32, 0.0, 0.5, 1.0, -0.25, 0.1];
        let model = SafetyModel {
            lower: 19.9,
            upper: 20.1,
            model: ObservableModel::Network {
                state_dim: sd,
                action_dim: ad,
                sizes: vec![sd + ad, 1],
                activations: vec![Activation::Identity],
                params: params.clone(),
                mean: 20.0,
                std: 2.0,
            },
        };
        let mut filter = SafetyFilter::new(model).unwrap();
        let c: Vec<f32> = params[2..5].iter().map(|w| 2.0 * w).collect();
        let b = 20.0 + 2.0 * params[5];
        let a0 = [0.3f32, 0.2, -0.4];
        let exact = exact_slab_projection(&a0, &c, b, 19.9, 20.1);
        let mut a = a0;
        let p = filter.project(&[0.7, -0.3], &mut a).unwrap();
        assert!(p.moved && p.in_band, "{p:?}");
        for (got, want) in a.iter().zip(&exact) {
            assert!((f64::from(*got) - want).abs() < 1e-5, "{got} vs {want}");
        }
    }

    #[test]
    fn a_curved_model_takes_a_few_steps_to_its_exact_projection() {
        // Ô = 19 + Σ a_i²: the band's upper side is the sphere |a| = √1.1, and the nearest
        // point of it to an `a` outside is `a` scaled onto it.
        let n = 4;
        let mut model = linear_library(&[0.0; 4], 19.0);
        model.lower = f64::NEG_INFINITY;
        model.upper = 20.1;
        if let ObservableModel::Library {
            config, weights, ..
        } = &mut model.model
        {
            let library = PolynomialLibrary::new(config.clone(), n, n).unwrap();
            for (t, name) in library.term_names().iter().enumerate() {
                if name.ends_with("^2") {
                    weights[t] = 1.0;
                }
            }
        }
        let mut filter = SafetyFilter::new(model).unwrap();
        let a0 = [0.9f32, -0.6, 0.4, 0.3];
        let norm = a0.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        let scale = 1.1f64.sqrt() / norm;
        let mut a = a0;
        let p = filter.project(&[0.0; 4], &mut a).unwrap();
        assert!(p.moved && p.in_band, "{p:?}");
        for (got, x) in a.iter().zip(a0) {
            assert!(
                (f64::from(*got) - f64::from(x) * scale).abs() < 1e-4,
                "{a:?}"
            );
        }
    }

    #[test]
    fn a_model_message_round_trips_and_hostile_ones_are_refused() {
        let model = linear_library(&[1.0, 2.0], 20.0);
        let bytes = model.to_bytes().unwrap();
        assert_eq!(SafetyModel::from_bytes(&bytes).unwrap(), model);
        // Truncated, padded, garbage.
        assert!(SafetyModel::from_bytes(&bytes[..bytes.len() - 1]).is_err());
        let mut padded = bytes.clone();
        padded.push(0);
        assert!(SafetyModel::from_bytes(&padded).is_err());
        assert!(SafetyModel::from_bytes(&[0xff; 64]).is_err());
        // Decodes but does not describe a usable model.
        let mut wrong = model.clone();
        if let ObservableModel::Library { weights, .. } = &mut wrong.model {
            weights.pop();
        }
        assert!(SafetyFilter::new(wrong).is_err());
        let mut nan = model.clone();
        if let ObservableModel::Library { weights, .. } = &mut nan.model {
            weights[1] = f32::NAN;
        }
        assert!(SafetyFilter::new(nan).is_err());
        let mut inverted = model;
        inverted.lower = 21.0;
        assert!(SafetyFilter::new(inverted).is_err());
    }
}
