//! Surrogates `Ô(s, a)` of the constrained observable (the beam energy E for CEBAF, the
//! kinetic energy for Pendulum), fitted on the stored observables:
//!
//! - [`NeuralSurrogate`]: LC-TD3's network `O_ξ(s, a)` (Algorithm 1), one Adam step on the
//!   batch MSE per update;
//! - [`LibrarySurrogate`]: Sparse-LC-TD3's `L(s, a) w` (Algorithm 2), `w` fitted by one Adam
//!   step on the batch MSE (the paper's gradient descent) or by STLSQ on the replay buffer.
//!
//! Both give the actor's constraint term what it needs through [`Surrogate`]: the prediction
//! on `(s, π(s))` and the product of an upstream gradient with `∂Ô/∂a`.

use lcrl_nn::{Activation, Adam, Layout, Mlp, Workspace, check_len, mse_step};

use crate::equation::{
    DEFAULT_TAU, EquationError, EquationReport, ExactModel, compare_with_model, format_equation_for,
};
use crate::library::{LibraryConfig, PolynomialLibrary, WeightFit};
use crate::replay::ReplayBuffer;
use crate::stlsq::{NormalEquations, StlsqConfig};
use crate::{AgentError, AgentState};

/// What the actor's constraint term `β · C(Ô(s, π(s)))` needs of a surrogate. `Send`: the
/// term may be evaluated on a second thread beside the critic's pass (`td3.threads = 2`).
pub trait Surrogate: Send {
    /// `Ô(s, a)` for `rows` rows (`states`: `rows × state_dim`, `actions`: `rows ×
    /// action_dim`, row-major).
    fn predict(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<&[f32], AgentError>;

    /// After [`Surrogate::predict`] on the same rows: `d_o[b] · ∂Ô_b/∂a` in row `b`
    /// (`rows × action_dim`), the chain rule from the prediction to the action. The caller
    /// adds it to the critic's action gradient; returning it rather than adding it in place
    /// lets the two be computed at once on two threads with the same bits.
    fn action_vjp(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
        d_o: &[f32],
    ) -> Result<&[f32], AgentError>;
}

/// The constrained observable's column of row-major `observables` (`rows × observable_dim`).
pub fn observable_column(
    observables: &[f32],
    observable_dim: usize,
    index: usize,
    out: &mut Vec<f32>,
) -> Result<(), AgentError> {
    if index >= observable_dim || !observables.len().is_multiple_of(observable_dim) {
        return Err(AgentError::Config(format!(
            "observable {index} of {} values in rows of {observable_dim}",
            observables.len()
        )));
    }
    out.clear();
    out.extend(
        observables
            .chunks_exact(observable_dim)
            .map(|row| row[index]),
    );
    Ok(())
}

/// The fixed affine map between the observable and the network's output,
/// `o = mean + std · z` **(ours)**. The energy is ~20 MeV on 8D and ~1050 MeV on the north
/// linac with a spread of a few MeV: regressed raw, the output layer would spend thousands
/// of steps walking its bias up to the mean, and the MSE's scale (hence Adam's effective step
/// and the meaning of `surrogate_lr`) would differ by problem. The map is chosen once, from
/// the first batch's mean and standard deviation, and never moved afterwards, so the network
/// always regresses the same target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetScale {
    pub mean: f32,
    pub std: f32,
}

impl TargetScale {
    /// From the first batch. A batch with (almost) no spread falls back to `std = 1`, so
    /// that `z` stays finite.
    pub fn from_targets(targets: &[f32]) -> Self {
        let n = targets.len().max(1) as f64;
        let mean = targets.iter().map(|&o| f64::from(o)).sum::<f64>() / n;
        let var = targets
            .iter()
            .map(|&o| (f64::from(o) - mean).powi(2))
            .sum::<f64>()
            / n;
        let std = var.sqrt();
        let std = if std.is_finite() && std > 1e-6 * (1.0 + mean.abs()) {
            std
        } else {
            1.0
        };
        Self {
            mean: mean as f32,
            std: std as f32,
        }
    }
}

/// LC-TD3's surrogate network `O_ξ(s, a) → o`: an MLP on `[s, a]` with an identity output,
/// regressing the normalised observable `z = (o − mean)/std` ([`TargetScale`]).
pub struct NeuralSurrogate {
    state_dim: usize,
    action_dim: usize,
    net: Mlp,
    adam: Adam,
    ws: Workspace,
    scale: Option<TargetScale>,
    /// Ô of the last prediction, in observable units.
    prediction: Vec<f32>,
    /// The fit's targets `(o − mean)/std`.
    z_target: Vec<f32>,
    /// dL/dz scratch.
    d_z: Vec<f32>,
}

impl NeuralSurrogate {
    pub fn new(
        state_dim: usize,
        action_dim: usize,
        hidden: &[usize],
        lr: f64,
        max_batch: usize,
        seed: u64,
        pinned_state: std::ops::Range<usize>,
    ) -> Result<Self, AgentError> {
        let mut net = Mlp::new(
            Layout::mlp(state_dim + action_dim, hidden, 1, Activation::Identity)?,
            seed,
        );
        // `td3.state_input = false` (`Td3Config::pinned_state`): they stay zero for good.
        net.pin_inputs(pinned_state)?;
        Ok(Self {
            state_dim,
            action_dim,
            adam: Adam::new(net.params().len(), lr),
            ws: net.workspace(max_batch),
            net,
            scale: None,
            prediction: Vec::with_capacity(max_batch),
            z_target: Vec::with_capacity(max_batch),
            d_z: Vec::with_capacity(max_batch),
        })
    }

    /// `(state_dim, action_dim)` of its input `[s, a]`.
    pub fn dims(&self) -> (usize, usize) {
        (self.state_dim, self.action_dim)
    }

    pub fn net(&self) -> &Mlp {
        &self.net
    }

    /// The learning rate of its optimiser (constant).
    pub fn lr(&self) -> f64 {
        self.adam.lr()
    }

    /// The target normalisation, once the first batch has fixed it.
    pub fn scale(&self) -> Option<TargetScale> {
        self.scale
    }

    fn scale_or_identity(&self) -> TargetScale {
        self.scale.unwrap_or(TargetScale {
            mean: 0.0,
            std: 1.0,
        })
    }

    /// One Adam step on `mean_b (O_ξ(s_b, a_b) − o_b)²` in normalised units; returns the MSE
    /// in observable units (before the step).
    pub fn fit(
        &mut self,
        states: &[f32],
        actions: &[f32],
        observed: &[f32],
        rows: usize,
    ) -> Result<f32, AgentError> {
        check_len("surrogate targets", rows, observed.len())?;
        let scale = *self
            .scale
            .get_or_insert(TargetScale::from_targets(observed));
        stage_pairs(
            &mut self.ws,
            states,
            actions,
            rows,
            self.state_dim,
            self.action_dim,
        )?;
        self.z_target.clear();
        self.z_target
            .extend(observed.iter().map(|&o| (o - scale.mean) / scale.std));
        let mse = mse_step(
            &mut self.net,
            &mut self.adam,
            &mut self.ws,
            &self.z_target,
            &mut self.d_z,
        )?;
        Ok(mse * scale.std * scale.std)
    }
}

impl Surrogate for NeuralSurrogate {
    fn predict(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<&[f32], AgentError> {
        let scale = self.scale_or_identity();
        stage_pairs(
            &mut self.ws,
            states,
            actions,
            rows,
            self.state_dim,
            self.action_dim,
        )?;
        let z = self.net.forward_in_place(&mut self.ws)?;
        self.prediction.clear();
        self.prediction
            .extend(z.iter().map(|&z| scale.mean + scale.std * z));
        Ok(&self.prediction)
    }

    fn action_vjp(
        &mut self,
        _states: &[f32],
        _actions: &[f32],
        rows: usize,
        d_o: &[f32],
    ) -> Result<&[f32], AgentError> {
        check_len("surrogate upstream gradient", rows, d_o.len())?;
        // Ô = mean + std · z, so dL/dz = std · dL/dÔ.
        let std = self.scale_or_identity().std;
        self.d_z.clear();
        self.d_z.extend(d_o.iter().map(|&d| std * d));
        let cols = self.state_dim..self.state_dim + self.action_dim;
        Ok(self.net.input_grad(&mut self.ws, &self.d_z, cols)?)
    }
}

impl NeuralSurrogate {
    /// Network, optimiser and target scale into a checkpoint, under `prefix.`.
    pub fn save_state(&self, prefix: &str, state: &mut AgentState) {
        state.put_tensor(&format!("{prefix}.net"), self.net.params());
        state.put_adam(&format!("{prefix}.adam"), &self.adam);
        if let Some(s) = self.scale {
            state.put_f64s(
                &format!("{prefix}.target_scale"),
                &[f64::from(s.mean), f64::from(s.std)],
            );
        }
    }

    /// Restores [`NeuralSurrogate::save_state`]'s entries.
    pub fn load_state(&mut self, prefix: &str, state: &AgentState) -> Result<(), AgentError> {
        let net = state.tensor(&format!("{prefix}.net"), self.net.params().len())?;
        self.net.load_params(net)?;
        state.restore_adam(&format!("{prefix}.adam"), &mut self.adam)?;
        self.scale = match state.f64s(&format!("{prefix}.target_scale")) {
            None => None,
            // Stored from f32s, so the round trip is exact.
            Some(&[mean, std]) => Some(TargetScale {
                mean: mean as f32,
                std: std as f32,
            }),
            Some(other) => {
                return Err(AgentError::Config(format!(
                    "checkpoint: {prefix}.target_scale has {} values, not 2",
                    other.len()
                )));
            }
        };
        Ok(())
    }
}

/// Writes the rows `[s_b, a_b]` into a network's input staging area.
pub(crate) fn stage_pairs(
    ws: &mut Workspace,
    states: &[f32],
    actions: &[f32],
    rows: usize,
    state_dim: usize,
    action_dim: usize,
) -> Result<(), AgentError> {
    check_len("state rows", rows * state_dim, states.len())?;
    check_len("action rows", rows * action_dim, actions.len())?;
    let input = ws.input_mut(rows)?;
    for ((row, s), a) in input
        .chunks_exact_mut(state_dim + action_dim)
        .zip(states.chunks_exact(state_dim))
        .zip(actions.chunks_exact(action_dim))
    {
        row[..state_dim].copy_from_slice(s);
        row[state_dim..].copy_from_slice(a);
    }
    Ok(())
}

/// Rows of the replay buffer turned into library features per chunk when folding the normal
/// equations (bounds the scratch to `chunk × terms` values).
const FOLD_ROWS: usize = 4096;

/// Sparse-LC-TD3's surrogate `Ô = L(s, a) w`.
pub struct LibrarySurrogate {
    library: PolynomialLibrary,
    w: Vec<f32>,
    /// Set from the first batch (see [`LibrarySurrogate::fit_gradient_step`]).
    initialised: bool,
    adam: Adam,
    fit: WeightFit,
    grad: Vec<f32>,
    prediction: Vec<f32>,
    d_o_da: Vec<f32>,
    /// STLSQ: the buffer's normal equations, and how many of its rows they hold.
    normal: Option<NormalEquations>,
    folded: usize,
    features: Vec<f32>,
    column: Vec<f32>,
}

impl LibrarySurrogate {
    pub fn new(
        config: LibraryConfig,
        state_dim: usize,
        action_dim: usize,
        lr: f64,
    ) -> Result<Self, AgentError> {
        let library = PolynomialLibrary::new(config, state_dim, action_dim)?;
        let terms = library.len();
        Ok(Self {
            library,
            w: vec![0.0; terms],
            initialised: false,
            adam: Adam::new(terms, lr),
            fit: WeightFit::new(),
            grad: vec![0.0; terms],
            prediction: Vec::new(),
            d_o_da: Vec::new(),
            normal: None,
            folded: 0,
            features: Vec::new(),
            column: Vec::new(),
        })
    }

    pub fn library(&self) -> &PolynomialLibrary {
        &self.library
    }

    /// Whether `w` has been fitted (its first gradient step or STLSQ refit).
    pub fn is_fitted(&self) -> bool {
        self.initialised
    }

    /// The learning rate of its gradient fit (constant).
    pub fn lr(&self) -> f64 {
        self.adam.lr()
    }

    /// The weight vector `w`, one per library term.
    pub fn weights(&self) -> &[f32] {
        &self.w
    }

    /// The library's term names, in the order of `w`.
    pub fn term_names(&self) -> Vec<String> {
        self.library.term_names()
    }

    /// The learned equation against the exact model's coefficients (terms with
    /// `|w| > DEFAULT_TAU`).
    pub fn equation(&self, exact: &ExactModel) -> Result<EquationReport, EquationError> {
        compare_with_model(&self.term_names(), &self.w, exact, DEFAULT_TAU)
    }

    /// The learned equation alone, `lhs = …` with the terms of `|w| > tau`, for problems
    /// without a known exact model (Pendulum).
    pub fn learned_equation(&self, lhs: &str, tau: f64) -> String {
        format_equation_for(lhs, &self.term_names(), &self.w, tau)
    }

    /// The paper's fit: one Adam step on `mean_b (L(s_b, a_b) w − o_b)²`; returns the MSE
    /// before the step. On the first call `w` starts from
    /// [`PolynomialLibrary::intercept_initialised_weights`] of this batch **(ours)**: from
    /// `w = 0` Adam raises the intercept by about `lr` per step, so the 20 MeV (8D) or
    /// 1050 MeV (north linac) constant would take thousands of updates, during which every
    /// other coefficient chases the missing constant.
    pub fn fit_gradient_step(
        &mut self,
        states: &[f32],
        actions: &[f32],
        observed: &[f32],
        rows: usize,
    ) -> Result<f32, AgentError> {
        if !self.initialised {
            self.w = self.library.intercept_initialised_weights(observed);
            self.initialised = true;
        }
        let mse = self.fit.loss_and_gradient(
            &self.library,
            &self.w,
            states,
            actions,
            observed,
            rows,
            &mut self.grad,
        )?;
        self.adam.step(&mut self.w, &self.grad)?;
        Ok(mse)
    }

    /// Ours: `w` ← STLSQ on every `(s, a, o)` row of the replay buffer. Rows are folded into
    /// the normal equations as they arrive, so a refit costs `terms³` plus the new rows;
    /// once the ring buffer has overwritten rows (which cannot be un-folded: their values
    /// are gone) the equations are rebuilt from the rows it holds.
    pub fn refit_stlsq(
        &mut self,
        replay: &ReplayBuffer,
        observable: usize,
        config: &StlsqConfig,
    ) -> Result<(), AgentError> {
        let terms = self.library.len();
        let normal = match &mut self.normal {
            Some(n) => n,
            None => self.normal.insert(NormalEquations::new(terms)?),
        };
        let len = replay.len();
        // Before the first overwrite the storage order is the insertion order, and rows
        // `folded..len` are the new ones.
        let appended_only = replay.inserted() as usize == len && len >= self.folded;
        if !appended_only {
            normal.clear();
            self.folded = 0;
        }
        let shape = replay.shape();
        let (states, actions, observables) = replay.stored();
        observable_column(observables, shape.observables, observable, &mut self.column)?;
        let (sd, ad) = (shape.obs, shape.action);
        let mut start = self.folded;
        while start < len {
            let n = FOLD_ROWS.min(len - start);
            self.features.resize(n * terms, 0.0);
            let s = if self.library.uses_state() {
                &states[start * sd..(start + n) * sd]
            } else {
                &[]
            };
            self.library.evaluate(
                s,
                &actions[start * ad..(start + n) * ad],
                n,
                &mut self.features,
            )?;
            normal.add_rows(&self.features, &self.column[start..start + n], n)?;
            start += n;
        }
        self.folded = len;
        self.w = normal.stlsq(config)?.weights;
        self.initialised = true;
        Ok(())
    }

    /// `w`, its optimiser and the STLSQ normal equations into a checkpoint, under `prefix.`.
    pub fn save_state(&self, prefix: &str, state: &mut AgentState) {
        state.put_tensor(&format!("{prefix}.weights"), &self.w);
        state.put_adam(&format!("{prefix}.adam"), &self.adam);
        state.put_counter(
            &format!("{prefix}.initialised"),
            u64::from(self.initialised),
        );
        state.put_counter(&format!("{prefix}.folded"), self.folded as u64);
        if let Some(normal) = &self.normal {
            state.put_f64s(&format!("{prefix}.normal_equations"), &normal.to_flat());
        }
    }

    /// Restores [`LibrarySurrogate::save_state`]'s entries.
    pub fn load_state(&mut self, prefix: &str, state: &AgentState) -> Result<(), AgentError> {
        let w = state.tensor(&format!("{prefix}.weights"), self.w.len())?;
        self.w.copy_from_slice(w);
        state.restore_adam(&format!("{prefix}.adam"), &mut self.adam)?;
        self.initialised = state.counter(&format!("{prefix}.initialised"))? != 0;
        let folded = state.counter(&format!("{prefix}.folded"))?;
        self.folded = usize::try_from(folded)
            .map_err(|_| AgentError::Config(format!("checkpoint: {prefix}.folded = {folded}")))?;
        self.normal = match state.f64s(&format!("{prefix}.normal_equations")) {
            Some(flat) => Some(NormalEquations::from_flat(self.library.len(), flat)?),
            None => None,
        };
        Ok(())
    }

    /// Batch MSE of the current `w` (reported by the STLSQ variant, which takes no step).
    pub fn mse(
        &mut self,
        states: &[f32],
        actions: &[f32],
        observed: &[f32],
        rows: usize,
    ) -> Result<f32, AgentError> {
        let pred = self.predict(states, actions, rows)?;
        let sse: f64 = pred
            .iter()
            .zip(observed)
            .map(|(&p, &o)| f64::from(p - o).powi(2))
            .sum();
        Ok((sse / rows.max(1) as f64) as f32)
    }
}

impl Surrogate for LibrarySurrogate {
    fn predict(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<&[f32], AgentError> {
        self.prediction.resize(rows, 0.0);
        self.library
            .predict(&self.w, states, actions, rows, &mut self.prediction)?;
        Ok(&self.prediction)
    }

    fn action_vjp(
        &mut self,
        states: &[f32],
        actions: &[f32],
        rows: usize,
        d_o: &[f32],
    ) -> Result<&[f32], AgentError> {
        let ad = self.library.action_dim();
        check_len("surrogate upstream gradient", rows, d_o.len())?;
        self.d_o_da.resize(rows * ad, 0.0);
        self.library
            .action_gradient(&self.w, states, actions, rows, &mut self.d_o_da)?;
        for (g, &d) in self.d_o_da.chunks_exact_mut(ad).zip(d_o) {
            for gj in g {
                *gj *= d;
            }
        }
        Ok(&self.d_o_da)
    }
}
