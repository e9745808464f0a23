//! The MLP: parameters and gradients as flat vectors, batched forward and backward passes
//! through a preallocated [`Workspace`], and a single-sample [`Mlp::act`] for the actor.

use std::cell::RefCell;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::gemm::{View, dot, gemm, gemm_rows};
use crate::{Activation, Layout, NnError, TensorInfo, check_len};

/// How the weights are drawn (biases start at zero unless stated).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Init {
    /// Uniform He for layers followed by ReLU, `U(±√(6/fan_in))`; uniform Glorot for the
    /// others (the Tanh or Identity output), `U(±√(6/(fan_in + fan_out)))`; biases 0.
    #[default]
    HeGlorot,
    /// PyTorch's `nn.Linear` default: weights and biases `U(±1/√fan_in)`.
    PyTorch,
}

/// Distinguishes networks so that a workspace filled by one is not used to backpropagate
/// through another.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn fresh_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// A multilayer perceptron with its parameters and their gradients.
///
/// `params` and `grads` are flat vectors in [`Layout`]'s order (per layer: weight
/// `[outputs, inputs]` row-major, then bias). Cloning gives an independent network (a
/// target network), with its own identity.
pub struct Mlp {
    layout: Layout,
    params: Vec<f32>,
    grads: Vec<f32>,
    id: u64,
    /// Bumped whenever parameters may change, so a backward pass can tell that the
    /// activations in its workspace are stale.
    generation: u64,
    /// First-layer input columns whose weights stay zero ([`Mlp::pin_inputs`]), or `0..0`.
    pinned: Range<usize>,
}

impl Clone for Mlp {
    fn clone(&self) -> Self {
        Mlp {
            layout: self.layout.clone(),
            params: self.params.clone(),
            grads: self.grads.clone(),
            id: fresh_id(),
            generation: 0,
            pinned: self.pinned.clone(),
        }
    }
}

impl std::fmt::Debug for Mlp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mlp")
            .field("layout", &self.layout.to_string())
            .field("params", &self.params.len())
            .finish()
    }
}

/// Buffers for one batched forward and backward pass, sized for at most `max_batch` rows.
///
/// Networks of the same layout may take turns with one workspace, but a backward pass must
/// follow a forward pass of the *same* network with unchanged parameters; otherwise it
/// returns [`NnError::StaleWorkspace`]. (The twin critics keep one each, so that both
/// forward passes stay available for their backward passes.)
#[derive(Clone, Debug)]
pub struct Workspace {
    sizes: Vec<usize>,
    max_batch: usize,
    /// `acts[0]` is the input, `acts[l + 1]` the output of layer `l` (after activation).
    acts: Vec<Vec<f32>>,
    /// dL/d(pre-activation) of the current layer, and the next one being formed.
    delta: Vec<f32>,
    scratch: Vec<f32>,
    d_input: Vec<f32>,
    /// Batch staged by `input_mut`, waiting for `forward_in_place`.
    staged: usize,
    /// Which network (id, generation) filled `acts`, for how many rows.
    filled: Option<(u64, u64, usize)>,
}

impl Workspace {
    pub fn new(layout: &Layout, max_batch: usize) -> Self {
        let sizes = layout.sizes().to_vec();
        let wide = max_batch * layout.max_width();
        Workspace {
            acts: sizes.iter().map(|&s| vec![0.0; max_batch * s]).collect(),
            delta: vec![0.0; wide],
            scratch: vec![0.0; wide],
            d_input: vec![0.0; max_batch * sizes[0]],
            sizes,
            max_batch,
            staged: 0,
            filled: None,
        }
    }

    pub fn max_batch(&self) -> usize {
        self.max_batch
    }

    /// The input rows (`batch × input_dim`, row-major) to fill before
    /// [`Mlp::forward_in_place`]; lets a caller assemble a critic's `[s, a]` rows directly
    /// here instead of in a buffer of its own.
    pub fn input_mut(&mut self, batch: usize) -> Result<&mut [f32], NnError> {
        self.check_batch(batch)?;
        self.staged = batch;
        self.filled = None;
        Ok(&mut self.acts[0][..batch * self.sizes[0]])
    }

    /// The output of the last forward pass (`batch × output_dim`), empty if none.
    pub fn output(&self) -> &[f32] {
        match self.filled {
            Some((_, _, batch)) => &self.acts[self.sizes.len() - 1][..batch * self.out_dim()],
            None => &[],
        }
    }

    fn out_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    fn check_batch(&self, batch: usize) -> Result<(), NnError> {
        if batch == 0 || batch > self.max_batch {
            return Err(NnError::Batch {
                batch,
                max: self.max_batch,
            });
        }
        Ok(())
    }
}

thread_local! {
    /// Two rows of the widest layer for `act`, grown on first use per thread.
    static ACT_ROWS: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

impl Mlp {
    /// A network with [`Init::HeGlorot`] weights drawn from `ChaCha8Rng::seed_from_u64(seed)`.
    pub fn new(layout: Layout, seed: u64) -> Self {
        Self::with_init(layout, Init::default(), seed)
    }

    /// Draws are made layer by layer, weights row-major then (for `PyTorch`) biases, so a
    /// seed fixes the network on every platform.
    pub fn with_init(layout: Layout, init: Init, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = Vec::with_capacity(layout.param_count());
        for s in layout.layers() {
            let (fan_in, fan_out) = (s.inputs as f32, s.outputs as f32);
            let (w_bound, b_bound) = match (init, s.activation) {
                (Init::HeGlorot, Activation::Relu) => ((6.0 / fan_in).sqrt(), 0.0),
                (Init::HeGlorot, _) => ((6.0 / (fan_in + fan_out)).sqrt(), 0.0),
                (Init::PyTorch, _) => (1.0 / fan_in.sqrt(), 1.0 / fan_in.sqrt()),
            };
            let mut uniform = |bound: f32| (2.0 * rng.random::<f32>() - 1.0) * bound;
            params.extend((0..s.outputs * s.inputs).map(|_| uniform(w_bound)));
            if b_bound > 0.0 {
                params.extend((0..s.outputs).map(|_| uniform(b_bound)));
            } else {
                params.extend(std::iter::repeat_n(0.0, s.outputs));
            }
        }
        let grads = vec![0.0; params.len()];
        Mlp {
            layout,
            params,
            grads,
            id: fresh_id(),
            generation: 0,
            pinned: 0..0,
        }
    }

    /// A network holding `params` (e.g. weights received from the learner).
    pub fn from_params(layout: Layout, params: &[f32]) -> Result<Self, NnError> {
        check_len("parameters", layout.param_count(), params.len())?;
        Ok(Mlp {
            params: params.to_vec(),
            grads: vec![0.0; params.len()],
            layout,
            id: fresh_id(),
            generation: 0,
            pinned: 0..0,
        })
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// [`Layout::hash`]: compare before loading weights from elsewhere.
    pub fn layout_hash(&self) -> u64 {
        self.layout.hash()
    }

    /// [`Layout::tensors`]: names, shapes and offsets for a checkpoint.
    pub fn tensors(&self) -> Vec<TensorInfo> {
        self.layout.tensors()
    }

    /// A workspace for batches of up to `max_batch` rows.
    pub fn workspace(&self, max_batch: usize) -> Workspace {
        Workspace::new(&self.layout, max_batch)
    }

    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Mutable parameters (Polyak averaging into a target, tests). Invalidates activations
    /// held in workspaces.
    pub fn params_mut(&mut self) -> &mut [f32] {
        self.generation += 1;
        &mut self.params
    }

    pub fn grads(&self) -> &[f32] {
        &self.grads
    }

    /// Both at once, for an optimiser step: `adam.step(p, g)`.
    pub fn params_and_grads_mut(&mut self) -> (&mut [f32], &[f32]) {
        self.generation += 1;
        (&mut self.params, &self.grads)
    }

    pub fn zero_grad(&mut self) {
        self.grads.fill(0.0);
    }

    /// Pins the first layer's weights on the input columns `inputs` at zero, for good, so
    /// that the output does not depend on those inputs: they are zeroed now (parameters and
    /// gradients), again by every [`Mlp::load_params`], and no backward pass writes their
    /// gradient, so an optimiser step (Adam on a zero gradient with zero moments) leaves them
    /// at zero. Their gradient is not computed at all, and where every input is pinned the
    /// first layer's product is skipped (its output is then its bias): the same bits as
    /// computing them, in less time. Replaces an earlier pin; `0..0` pins nothing.
    /// Invalidates activations held in workspaces.
    pub fn pin_inputs(&mut self, inputs: Range<usize>) -> Result<(), NnError> {
        let first = self.layout.layer(0);
        if inputs.end > first.inputs {
            return Err(NnError::Length {
                what: "input columns",
                expected: first.inputs,
                got: inputs.end,
            });
        }
        self.pinned = if inputs.is_empty() { 0..0 } else { inputs };
        self.generation += 1;
        self.zero_pinned_weights();
        Ok(())
    }

    /// The input columns [`Mlp::pin_inputs`] pinned (`0..0` if none).
    pub fn pinned_inputs(&self) -> Range<usize> {
        self.pinned.clone()
    }

    fn zero_pinned_weights(&mut self) {
        if self.pinned.is_empty() {
            return;
        }
        let first = self.layout.layer(0);
        let weights = first.outputs * first.inputs;
        for flat in [&mut self.params, &mut self.grads] {
            for row in flat[..weights].chunks_exact_mut(first.inputs) {
                row[self.pinned.clone()].fill(0.0);
            }
        }
    }

    /// Replaces all parameters; `params` must have exactly [`Layout::param_count`] values.
    pub fn load_params(&mut self, params: &[f32]) -> Result<(), NnError> {
        check_len("parameters", self.params.len(), params.len())?;
        self.generation += 1;
        self.params.copy_from_slice(params);
        self.zero_pinned_weights();
        Ok(())
    }

    /// Forward pass of `batch` rows of `input` (`batch × input_dim`, row-major); returns
    /// the outputs (`batch × output_dim`), which stay in `ws` for a backward pass.
    pub fn forward<'w>(
        &self,
        ws: &'w mut Workspace,
        input: &[f32],
        batch: usize,
    ) -> Result<&'w [f32], NnError> {
        self.check_workspace(ws)?;
        ws.check_batch(batch)?;
        check_len("input", batch * self.layout.input_dim(), input.len())?;
        ws.acts[0][..input.len()].copy_from_slice(input);
        ws.staged = batch;
        self.forward_in_place(ws)
    }

    /// Forward pass of the rows written through [`Workspace::input_mut`] (or copied by the
    /// last [`Mlp::forward`]). The input rows stay in the workspace across forward and
    /// backward passes until the next `input_mut` or `forward`, so twin critics sharing a
    /// workspace can each run `forward_in_place` on one staged batch.
    pub fn forward_in_place<'w>(&self, ws: &'w mut Workspace) -> Result<&'w [f32], NnError> {
        self.check_workspace(ws)?;
        let batch = ws.staged;
        if batch == 0 {
            return Err(NnError::NoInput);
        }
        let sizes = self.layout.sizes();
        for (l, shape) in self.layout.layers().enumerate() {
            let (w, b) = self.layer_params(l);
            let (before, after) = ws.acts.split_at_mut(l + 1);
            let x = View::row_major(&before[l][..batch * shape.inputs], batch, shape.inputs);
            let y = &mut after[0][..batch * shape.outputs];
            if l == 0 && self.pinned.len() == shape.inputs {
                // Every weight is a pinned +0, so x Wᵀ is +0 for finite x: skip it.
                y.fill(0.0);
            } else {
                // y = x Wᵀ: W is [outputs, inputs] row-major, read transposed through strides.
                gemm(
                    1.0,
                    x,
                    View::row_major(w, shape.outputs, shape.inputs).t(),
                    0.0,
                    y,
                );
            }
            add_bias_and_activate(y, b, shape.activation);
        }
        ws.filled = Some((self.id, self.generation, batch));
        Ok(&ws.acts[sizes.len() - 1][..batch * self.layout.output_dim()])
    }

    /// Backward pass from `d_output` = dL/d(output) (`batch × output_dim`) of the last
    /// forward pass in `ws`: **adds** dL/d(params) into [`Mlp::grads`].
    pub fn backward(&mut self, ws: &mut Workspace, d_output: &[f32]) -> Result<(), NnError> {
        self.backward_with_preactivation_penalty(ws, d_output, 0.0)
    }

    /// As [`Mlp::backward`], for the loss `L + weight · Σ z²`, where z are the output layer's
    /// pre-activations of the last forward pass (summed over rows and outputs). For a tanh
    /// output this keeps saturated units from losing their gradient: `L`'s gradient vanishes
    /// as `1 − tanh²(z)` there, the penalty's grows with `|z|` and pulls them back. z is
    /// recomputed from the last hidden layer (the workspace keeps activations only).
    pub fn backward_with_preactivation_penalty(
        &mut self,
        ws: &mut Workspace,
        d_output: &[f32],
        weight: f32,
    ) -> Result<(), NnError> {
        self.backprop_into_grads(
            ws,
            OutputGrad {
                d_output,
                preactivation_penalty: weight,
            },
            None,
        )
    }

    /// As [`Mlp::backward`], and also returns dL/d(input) restricted to the input columns
    /// `cols` (`batch × cols.len()`, row-major).
    pub fn backward_with_input<'w>(
        &mut self,
        ws: &'w mut Workspace,
        d_output: &[f32],
        cols: Range<usize>,
    ) -> Result<&'w [f32], NnError> {
        let n = cols.len();
        self.backprop_into_grads(ws, OutputGrad::plain(d_output), Some(cols))?;
        Ok(&ws.d_input[..ws_batch(ws) * n])
    }

    /// dL/d(input) for the input columns `cols` only (`batch × cols.len()`), leaving the
    /// parameter gradients alone. For the actor loss through a critic: with critic input
    /// `[s, a]`, `cols = state_dim..state_dim + action_dim` gives dL/da, and skips the
    /// weight-gradient products and the state columns of the first layer's product.
    pub fn input_grad<'w>(
        &self,
        ws: &'w mut Workspace,
        d_output: &[f32],
        cols: Range<usize>,
    ) -> Result<&'w [f32], NnError> {
        let n = cols.len();
        backprop(self, None, ws, OutputGrad::plain(d_output), Some(cols))?;
        Ok(&ws.d_input[..ws_batch(ws) * n])
    }

    /// One sample, no workspace: `out = net(obs)`. For the actor process. Uses two
    /// thread-local rows that are allocated once per thread, then reused.
    pub fn act(&self, obs: &[f32], out: &mut [f32]) -> Result<(), NnError> {
        check_len("observation", self.layout.input_dim(), obs.len())?;
        check_len("output", self.layout.output_dim(), out.len())?;
        let width = self.layout.max_width();
        ACT_ROWS.with(|rows| {
            let mut rows = rows.borrow_mut();
            let (ping, pong) = &mut *rows;
            if ping.len() < width {
                ping.resize(width, 0.0);
                pong.resize(width, 0.0);
            }
            let (mut src, mut dst) = (ping, pong);
            let last = self.layout.num_layers() - 1;
            for (l, shape) in self.layout.layers().enumerate() {
                let (w, b) = self.layer_params(l);
                let x: &[f32] = if l == 0 { obs } else { &src[..shape.inputs] };
                let y: &mut [f32] = if l == last {
                    &mut *out
                } else {
                    &mut dst[..shape.outputs]
                };
                for ((yj, wj), bj) in y.iter_mut().zip(w.chunks_exact(shape.inputs)).zip(b) {
                    *yj = dot(wj, x) + bj;
                }
                activate(y, shape.activation);
                std::mem::swap(&mut src, &mut dst);
            }
        });
        Ok(())
    }

    fn layer_params(&self, l: usize) -> (&[f32], &[f32]) {
        layer_params(&self.layout, &self.params, l)
    }

    /// [`backprop`] adding into this network's own gradients, which are moved out for the
    /// call (no allocation) so that the pass can read the network beside them.
    fn backprop_into_grads(
        &mut self,
        ws: &mut Workspace,
        upstream: OutputGrad<'_>,
        cols: Option<Range<usize>>,
    ) -> Result<(), NnError> {
        let mut grads = std::mem::take(&mut self.grads);
        let result = backprop(self, Some(&mut grads), ws, upstream, cols);
        self.grads = grads;
        result
    }

    fn check_workspace(&self, ws: &Workspace) -> Result<(), NnError> {
        if ws.sizes != self.layout.sizes() {
            return Err(NnError::WorkspaceMismatch);
        }
        Ok(())
    }
}

fn ws_batch(ws: &Workspace) -> usize {
    ws.filled.map_or(0, |(_, _, b)| b)
}

fn layer_params<'p>(layout: &Layout, params: &'p [f32], l: usize) -> (&'p [f32], &'p [f32]) {
    let s = layout.layer(l);
    let w0 = layout.layer_offset(l);
    let b0 = w0 + s.outputs * s.inputs;
    (&params[w0..b0], &params[b0..b0 + s.outputs])
}

/// The shared backward pass; `grads: None` computes only the input gradient.
/// What a backward pass starts from: dL/d(output), and the weight of an optional
/// `Σ z²` penalty on the output layer's pre-activations (0: none).
struct OutputGrad<'a> {
    d_output: &'a [f32],
    preactivation_penalty: f32,
}

impl<'a> OutputGrad<'a> {
    fn plain(d_output: &'a [f32]) -> Self {
        Self {
            d_output,
            preactivation_penalty: 0.0,
        }
    }
}

fn backprop(
    net: &Mlp,
    mut grads: Option<&mut Vec<f32>>,
    ws: &mut Workspace,
    upstream: OutputGrad<'_>,
    cols: Option<Range<usize>>,
) -> Result<(), NnError> {
    let (layout, params) = (&net.layout, net.params.as_slice());
    let who = (net.id, net.generation);
    let OutputGrad {
        d_output,
        preactivation_penalty,
    } = upstream;
    if ws.sizes != layout.sizes() {
        return Err(NnError::WorkspaceMismatch);
    }
    let batch = match ws.filled {
        Some((id, generation, batch)) if (id, generation) == who => batch,
        _ => return Err(NnError::StaleWorkspace),
    };
    check_len(
        "output gradient",
        batch * layout.output_dim(),
        d_output.len(),
    )?;
    let in_dim = layout.input_dim();
    if let Some(c) = &cols
        && (c.start > c.end || c.end > in_dim)
    {
        return Err(NnError::Columns {
            start: c.start,
            end: c.end,
            dim: in_dim,
        });
    }

    let last = layout.num_layers() - 1;
    let out_shape = layout.layer(last);
    // delta = dL/dz for the output layer: d_output ⊙ act'(output).
    let delta = &mut ws.delta[..d_output.len()];
    delta.copy_from_slice(d_output);
    mul_activation_grad(
        delta,
        &ws.acts[last + 1][..d_output.len()],
        out_shape.activation,
    );
    if preactivation_penalty != 0.0 {
        // delta += 2 · weight · z, z = h Wᵀ + b from the last hidden layer's output h.
        let (w, b) = layer_params(layout, params, last);
        let z = &mut ws.scratch[..d_output.len()];
        gemm(
            1.0,
            View::row_major(
                &ws.acts[last][..batch * out_shape.inputs],
                batch,
                out_shape.inputs,
            ),
            View::row_major(w, out_shape.outputs, out_shape.inputs).t(),
            0.0,
            z,
        );
        let two_w = 2.0 * preactivation_penalty;
        for (row_d, row_z) in ws.delta[..d_output.len()]
            .chunks_exact_mut(out_shape.outputs)
            .zip(z.chunks_exact(out_shape.outputs))
        {
            for ((d, &zv), &bv) in row_d.iter_mut().zip(row_z).zip(b) {
                *d += two_w * (zv + bv);
            }
        }
    }

    for l in (0..=last).rev() {
        let s = layout.layer(l);
        let (w, _) = layer_params(layout, params, l);
        let delta = View::row_major(&ws.delta[..batch * s.outputs], batch, s.outputs);
        if let Some(g) = grads.as_deref_mut() {
            let w0 = layout.layer_offset(l);
            let (gw, gb) = g[w0..w0 + s.param_count()].split_at_mut(s.outputs * s.inputs);
            // dW += deltaᵀ x  ([outputs, batch] · [batch, inputs]); on the first layer only
            // for the columns not pinned, a block of columns each side of them.
            let x = &ws.acts[l][..batch * s.inputs];
            let skip = if l == 0 { net.pinned.clone() } else { 0..0 };
            for cols in [0..skip.start, skip.end..s.inputs] {
                if cols.is_empty() {
                    continue;
                }
                let x_cols = View::new(&x[cols.start..], batch, cols.len(), s.inputs, 1);
                gemm_rows(1.0, delta.t(), x_cols, 1.0, &mut gw[cols.start..], s.inputs);
            }
            // db += column sums of delta
            for row in ws.delta[..batch * s.outputs].chunks_exact(s.outputs) {
                for (gbj, dj) in gb.iter_mut().zip(row) {
                    *gbj += dj;
                }
            }
        }
        if l > 0 {
            // dL/dx = delta W, then through the previous layer's activation.
            let next = &mut ws.scratch[..batch * s.inputs];
            gemm(
                1.0,
                delta,
                View::row_major(w, s.outputs, s.inputs),
                0.0,
                next,
            );
            mul_activation_grad(
                next,
                &ws.acts[l][..batch * s.inputs],
                layout.layer(l - 1).activation,
            );
            std::mem::swap(&mut ws.delta, &mut ws.scratch);
        } else if let Some(c) = &cols {
            // Only the requested columns of W: a [outputs, cols] block with row stride `inputs`.
            let block = View::new(&w[c.start.min(w.len())..], s.outputs, c.len(), s.inputs, 1);
            gemm(1.0, delta, block, 0.0, &mut ws.d_input[..batch * c.len()]);
        }
    }
    Ok(())
}

fn add_bias_and_activate(y: &mut [f32], bias: &[f32], activation: Activation) {
    let n = bias.len();
    match activation {
        Activation::Identity => {
            for row in y.chunks_exact_mut(n) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v += b;
                }
            }
        }
        Activation::Relu => {
            for row in y.chunks_exact_mut(n) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v = (*v + b).max(0.0);
                }
            }
        }
        Activation::Tanh => {
            for row in y.chunks_exact_mut(n) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v = (*v + b).tanh();
                }
            }
        }
    }
}

fn activate(y: &mut [f32], activation: Activation) {
    match activation {
        Activation::Identity => {}
        Activation::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Tanh => y.iter_mut().for_each(|v| *v = v.tanh()),
    }
}

/// `d ⊙= act'(z)`, written in terms of the activation's output `h = act(z)`.
fn mul_activation_grad(d: &mut [f32], h: &[f32], activation: Activation) {
    match activation {
        Activation::Identity => {}
        // ReLU'(z) = 1 where h > 0, else 0 (0 at the kink, as PyTorch).
        Activation::Relu => {
            // A select, not a conditional store, so that it vectorises without branches.
            for (dv, &hv) in d.iter_mut().zip(h) {
                *dv = if hv > 0.0 { *dv } else { 0.0 };
            }
        }
        Activation::Tanh => {
            for (dv, &hv) in d.iter_mut().zip(h) {
                *dv *= 1.0 - hv * hv;
            }
        }
    }
}
