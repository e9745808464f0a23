//! `Mlp::zero_input_weights`: a network whose first-layer weights on some inputs are zeroed
//! (and zeroed again in the gradients after every backward pass) does not depend on those
//! inputs, before or after Adam steps, while it still learns from the others.

use lcrl_nn::{Activation, Adam, Layout, Mlp, NnError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const INPUTS: usize = 6;
const PINNED: std::ops::Range<usize> = 0..3;

fn rows(rng: &mut ChaCha8Rng, batch: usize) -> Vec<f32> {
    (0..batch * INPUTS)
        .map(|_| 2.0 * rng.random::<f32>() - 1.0)
        .collect()
}

/// The same rows with other values in the pinned columns.
fn with_other_pinned_values(x: &[f32], rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut y = x.to_vec();
    for row in y.chunks_exact_mut(INPUTS) {
        for v in &mut row[PINNED] {
            *v = 3.0 * rng.random::<f32>() - 1.5;
        }
    }
    y
}

/// Mean squared error to `target` of a net's outputs, and one Adam step on it.
fn adam_step(net: &mut Mlp, adam: &mut Adam, x: &[f32], target: &[f32], pin: bool) -> f32 {
    let batch = x.len() / INPUTS;
    let mut ws = net.workspace(batch);
    let out = net.forward(&mut ws, x, batch).unwrap().to_vec();
    let d: Vec<f32> = out
        .iter()
        .zip(target)
        .map(|(o, t)| 2.0 * (o - t) / target.len() as f32)
        .collect();
    let loss = out
        .iter()
        .zip(target)
        .map(|(o, t)| (o - t) * (o - t))
        .sum::<f32>()
        / batch as f32;
    net.zero_grad();
    net.backward(&mut ws, &d).unwrap();
    if pin {
        net.zero_input_weights(PINNED).unwrap();
    }
    let (p, g) = net.params_and_grads_mut();
    adam.step(p, g).unwrap();
    loss
}

#[test]
fn pinned_inputs_do_not_move_the_output_before_or_after_training() {
    let layout = Layout::mlp(INPUTS, &[16, 16], 2, Activation::Tanh).unwrap();
    let mut net = Mlp::new(layout, 7);
    net.zero_input_weights(PINNED).unwrap();
    let mut adam = Adam::new(net.params().len(), 1e-2);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let batch = 32;
    let x = rows(&mut rng, batch);
    // A target that depends on the free inputs only.
    let target: Vec<f32> = x
        .chunks_exact(INPUTS)
        .flat_map(|r| [0.5 * (r[3] - r[4]), 0.3 * r[5]])
        .collect();
    let first = adam_step(&mut net, &mut adam, &x, &target, true);
    let mut last = first;
    for _ in 0..200 {
        last = adam_step(&mut net, &mut adam, &x, &target, true);
    }
    assert!(
        last < 0.2 * first,
        "it still learns from the free inputs: {first} → {last}"
    );
    let mut ws = net.workspace(batch);
    let out = net.forward(&mut ws, &x, batch).unwrap().to_vec();
    let other = with_other_pinned_values(&x, &mut rng);
    let out_other = net.forward(&mut ws, &other, batch).unwrap().to_vec();
    assert_eq!(out, out_other, "the pinned inputs changed the output");
}

#[test]
fn without_the_second_zeroing_the_pinned_weights_move() {
    // The guard for the step above: a gradient on the pinned columns is not zero by itself.
    let layout = Layout::mlp(INPUTS, &[16], 1, Activation::Identity).unwrap();
    let mut net = Mlp::new(layout, 3);
    net.zero_input_weights(PINNED).unwrap();
    let mut adam = Adam::new(net.params().len(), 1e-2);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x = rows(&mut rng, 8);
    let target: Vec<f32> = x.chunks_exact(INPUTS).map(|r| r[0] + r[3]).collect();
    adam_step(&mut net, &mut adam, &x, &target, false);
    let mut ws = net.workspace(8);
    let out = net.forward(&mut ws, &x, 8).unwrap().to_vec();
    let other = with_other_pinned_values(&x, &mut rng);
    assert_ne!(out, net.forward(&mut ws, &other, 8).unwrap().to_vec());
}

#[test]
fn columns_past_the_first_layer_are_refused() {
    let layout = Layout::mlp(INPUTS, &[4], 1, Activation::Identity).unwrap();
    let mut net = Mlp::new(layout, 1);
    assert!(matches!(
        net.zero_input_weights(2..INPUTS + 1),
        Err(NnError::Length {
            what: "input columns",
            ..
        })
    ));
}
