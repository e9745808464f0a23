//! The regression step every fitted network takes (the critics on their targets `y`, LC-TD3's
//! surrogate on the observable), and the length check of this workspace's numerical code.

use crate::{Adam, Mlp, NnError, Workspace};

/// A slice whose length is not the one its shape calls for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{what}: expected {expected} values, got {got}")]
pub struct LengthMismatch {
    pub what: &'static str,
    pub expected: usize,
    pub got: usize,
}

/// `Ok` when `got == expected`; arguments in the order of the message.
pub fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), LengthMismatch> {
    if expected == got {
        Ok(())
    } else {
        Err(LengthMismatch {
            what,
            expected,
            got,
        })
    }
}

impl From<LengthMismatch> for NnError {
    fn from(e: LengthMismatch) -> Self {
        NnError::Length {
            what: e.what,
            expected: e.expected,
            got: e.got,
        }
    }
}

/// One Adam step of `net` on `L = mean (net(x) − target)²`, the mean over every output of
/// every row, `x` the rows staged in `ws` ([`Workspace::input_mut`]); `d_output` is the
/// buffer for `dL/d(output)`. Returns `L` before the step; the outputs it was computed from
/// stay in `ws` ([`Workspace::output`]).
pub fn mse_step(
    net: &mut Mlp,
    adam: &mut Adam,
    ws: &mut Workspace,
    targets: &[f32],
    d_output: &mut Vec<f32>,
) -> Result<f32, NnError> {
    let output = net.forward_in_place(ws)?;
    check_len("regression targets", output.len(), targets.len())?;
    let n = targets.len() as f32;
    d_output.clear();
    let mut sse = 0.0f64;
    for (&q, &y) in output.iter().zip(targets) {
        let r = q - y;
        sse += f64::from(r) * f64::from(r);
        d_output.push(2.0 * r / n);
    }
    net.zero_grad();
    net.backward(ws, d_output)?;
    let (params, grads) = net.params_and_grads_mut();
    adam.step(params, grads)?;
    Ok((sse / f64::from(n)) as f32)
}
