//! Small MLPs with explicit forward and backward passes, Adam and Polyak averaging: the one
//! place the networks' forward pass lives, shared by the actor process (forward only,
//! [`Mlp::act`]) and the learner (forward and backward through a [`Workspace`]).
//!
//! It depends on no other lcrl crate.
//!
//! - f32 throughout; batches are row-major `batch × features`.
//! - Matrix products go through `matrixmultiply::sgemm`; transposes are strides, never
//!   copies. Called on a rayon pool of two (the learner's `td3.threads = 2`), the large
//!   products, Adam steps and Polyak averages are split between its threads with the same
//!   bits as on one; called anywhere else they run on the calling thread alone.
//! - Each network's parameters are one flat `Vec<f32>`: per layer the weight
//!   `[outputs, inputs]` row-major (PyTorch's `nn.Linear.weight`, no transpose), then the
//!   bias. [`Layout::tensors`] names the pieces (`layers.0.weight`, …) for checkpoints.
//! - A [`Workspace`] is allocated once per batch size; forward and backward passes then
//!   allocate nothing (`matrixmultiply` itself allocates its packing buffers per call).
//! - Gradients accumulate (`+=`) until [`Mlp::zero_grad`], as in PyTorch.
//!
//! # Example: one TD3-style actor step through a critic
//!
//! The actor loss is `−mean_b Q(s_b, π(s_b))`; its gradient reaches the actor through the
//! action columns of the critic's input `[s, a]`.
//!
//! ```
//! use lcrl_nn::{Activation, Adam, Layout, Mlp};
//!
//! # fn main() -> Result<(), lcrl_nn::NnError> {
//! let (state_dim, action_dim, batch) = (3, 2, 4);
//! let mut actor = Mlp::new(Layout::mlp(state_dim, &[16, 16], action_dim, Activation::Tanh)?, 1);
//! let critic = Mlp::new(
//!     Layout::mlp(state_dim + action_dim, &[16, 16], 1, Activation::Identity)?,
//!     2,
//! );
//! let mut actor_ws = actor.workspace(batch);
//! let mut critic_ws = critic.workspace(batch);
//! let mut adam = Adam::new(actor.params().len(), 3e-4);
//!
//! let states: Vec<f32> = (0..batch * state_dim).map(|i| (i as f32 * 0.1).sin()).collect();
//!
//! // π(s), then the critic's input rows [s, π(s)] written straight into its workspace.
//! let actions = actor.forward(&mut actor_ws, &states, batch)?;
//! let input = critic_ws.input_mut(batch)?;
//! for b in 0..batch {
//!     let row = &mut input[b * (state_dim + action_dim)..(b + 1) * (state_dim + action_dim)];
//!     row[..state_dim].copy_from_slice(&states[b * state_dim..(b + 1) * state_dim]);
//!     row[state_dim..].copy_from_slice(&actions[b * action_dim..(b + 1) * action_dim]);
//! }
//! let q = critic.forward_in_place(&mut critic_ws)?;
//! assert_eq!(q.len(), batch);
//!
//! // dL/dQ = −1/B for every row; dL/da from the critic's action columns only.
//! let d_q = vec![-1.0 / batch as f32; batch];
//! let d_actions = critic.input_grad(&mut critic_ws, &d_q, state_dim..state_dim + action_dim)?;
//!
//! actor.zero_grad();
//! actor.backward(&mut actor_ws, d_actions)?;
//! let (params, grads) = actor.params_and_grads_mut();
//! adam.step(params, grads)?;
//!
//! // The actor process: one observation, no workspace.
//! let mut a = [0.0f32; 2];
//! actor.act(&states[..state_dim], &mut a)?;
//! assert!(a.iter().all(|x| x.abs() <= 1.0));
//! # Ok(())
//! # }
//! ```

mod adam;
mod fit;
mod gemm;
mod layout;
mod mlp;
pub mod policy_file;

pub use adam::{Adam, AdamConfig, polyak};
pub use fit::{LengthMismatch, check_len, mse_step};
pub use gemm::{on_pool_of_two_or_more, split_products};
pub use layout::{Activation, DEFAULT_HIDDEN, LayerShape, Layout, TensorInfo, fnv1a64};
pub use mlp::{Init, Mlp, Workspace};
pub use policy_file::{PolicyCard, PolicyFile, PolicyFileError, TensorFile};

/// Errors from misuse that a caller (or another process's data) can cause.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NnError {
    #[error("{what}: expected {expected} values, got {got}")]
    Length {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("batch of {batch} rows outside 1..={max} for this workspace")]
    Batch { batch: usize, max: usize },
    #[error("invalid layout: {0}")]
    Layout(String),
    #[error("workspace was made for a network of another layout")]
    WorkspaceMismatch,
    #[error("no input staged: call Workspace::input_mut before forward_in_place")]
    NoInput,
    #[error(
        "backward needs a forward pass of this network, with its current parameters, in this workspace"
    )]
    StaleWorkspace,
    #[error("input columns {start}..{end} outside 0..{dim}")]
    Columns {
        start: usize,
        end: usize,
        dim: usize,
    },
}
