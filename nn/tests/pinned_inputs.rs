//! `Mlp::pin_inputs`: a network whose first-layer weights on some inputs are pinned at zero
//! does not depend on those inputs, before or after Adam steps, while it still learns from
//! the others; the gradients it skips and the product it skips change no other bit.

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
fn adam_step(net: &mut Mlp, adam: &mut Adam, x: &[f32], target: &[f32]) -> f32 {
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
    let (p, g) = net.params_and_grads_mut();
    adam.step(p, g).unwrap();
    loss
}

#[test]
fn pinned_inputs_do_not_move_the_output_before_or_after_training() {
    let layout = Layout::mlp(INPUTS, &[16, 16], 2, Activation::Tanh).unwrap();
    let mut net = Mlp::new(layout, 7);
    net.pin_inputs(PINNED).unwrap();
    let mut adam = Adam::new(net.params().len(), 1e-2);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let batch = 32;
    let x = rows(&mut rng, batch);
    // A target that depends on the free inputs only.
    let target: Vec<f32> = x
        .chunks_exact(INPUTS)
        .flat_map(|r| [0.5 * (r[3] - r[4]), 0.3 * r[5]])
        .collect();
    let first = adam_step(&mut net, &mut adam, &x, &target);
    let mut last = first;
    for _ in 0..200 {
        last = adam_step(&mut net, &mut adam, &x, &target);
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

/// The first layer's weight gradient, `outputs × inputs`.
fn first_layer_weight_grads(net: &Mlp) -> Vec<f32> {
    let first = net.layout().layer(0);
    net.grads()[..first.outputs * first.inputs].to_vec()
}

#[test]
fn the_gradient_of_a_pinned_column_is_not_written_and_no_other_bit_changes() {
    // A copy with the same (zeroed) weights but no pin computes every gradient; the pinned
    // net's must be zero on the pinned columns, where the copy's are not (the guard that the
    // pin, not the data, keeps them zero), and the same bits everywhere else.
    let layout = Layout::mlp(INPUTS, &[16, 16], 2, Activation::Tanh).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x = rows(&mut rng, 8);
    let d: Vec<f32> = (0..8 * 2).map(|i| (i as f32 * 0.7).sin()).collect();
    for pinned in [PINNED, 2..4, 4..INPUTS] {
        let mut net = Mlp::new(layout.clone(), 3);
        net.pin_inputs(pinned.clone()).unwrap();
        let mut free = Mlp::from_params(layout.clone(), net.params()).unwrap();
        for n in [&mut net, &mut free] {
            let mut ws = n.workspace(8);
            n.forward(&mut ws, &x, 8).unwrap();
            n.zero_grad();
            n.backward(&mut ws, &d).unwrap();
        }
        let (g, g_free) = (
            first_layer_weight_grads(&net),
            first_layer_weight_grads(&free),
        );
        for (row, row_free) in g.chunks_exact(INPUTS).zip(g_free.chunks_exact(INPUTS)) {
            for c in 0..INPUTS {
                if pinned.contains(&c) {
                    assert_eq!(row[c].to_bits(), 0, "pinned column {c} of {pinned:?}");
                    assert_ne!(row_free[c], 0.0, "column {c}: the guard needs a gradient");
                } else {
                    assert_eq!(row[c].to_bits(), row_free[c].to_bits(), "column {c}");
                }
            }
        }
        let rest = layout.layer(0).outputs * INPUTS;
        let same_rest = net.grads()[rest..]
            .iter()
            .zip(&free.grads()[rest..])
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(
            same_rest,
            "the other layers' gradients differ for {pinned:?}"
        );
    }
}

#[test]
fn a_first_layer_with_every_input_pinned_skips_its_product_with_the_same_bits() {
    let layout = Layout::mlp(INPUTS, &[16], 3, Activation::Tanh).unwrap();
    let mut net = Mlp::new(layout.clone(), 4);
    net.pin_inputs(0..INPUTS).unwrap();
    // Bias terms, so the outputs are not all tanh(0).
    let first_bias = 16 * INPUTS;
    let mut params = net.params().to_vec();
    for (i, b) in params[first_bias..first_bias + 16].iter_mut().enumerate() {
        *b = (i as f32 * 0.3).cos();
    }
    net.load_params(&params).unwrap();
    let free = Mlp::from_params(layout, net.params()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let x = rows(&mut rng, 5);
    let (mut ws, mut ws_free) = (net.workspace(5), free.workspace(5));
    let out = net.forward(&mut ws, &x, 5).unwrap().to_vec();
    let out_free = free.forward(&mut ws_free, &x, 5).unwrap().to_vec();
    assert!(
        out.iter()
            .zip(&out_free)
            .all(|(a, b)| a.to_bits() == b.to_bits())
    );
    let other = with_other_pinned_values(&x, &mut rng);
    assert_eq!(out, net.forward(&mut ws, &other, 5).unwrap().to_vec());
    // Skipped, not computed: an infinite input times a zero weight is NaN, which the
    // hidden ReLU turns into 0 (not the bias) in the network that computes the product.
    let infinite = vec![f32::INFINITY; x.len()];
    assert_eq!(out, net.forward(&mut ws, &infinite, 5).unwrap().to_vec());
    assert_ne!(
        out,
        free.forward(&mut ws_free, &infinite, 5).unwrap().to_vec()
    );
}

#[test]
fn loaded_parameters_are_pinned_again() {
    let layout = Layout::mlp(INPUTS, &[4], 1, Activation::Identity).unwrap();
    let mut net = Mlp::new(layout, 2);
    net.pin_inputs(PINNED).unwrap();
    net.load_params(&vec![0.5; net.params().len()]).unwrap();
    for row in net.params()[..4 * INPUTS].chunks_exact(INPUTS) {
        assert_eq!(&row[PINNED], &[0.0; 3]);
        assert_eq!(&row[3..], &[0.5; 3]);
    }
    assert_eq!(net.pinned_inputs(), PINNED);
}

#[test]
fn columns_past_the_first_layer_are_refused() {
    let layout = Layout::mlp(INPUTS, &[4], 1, Activation::Identity).unwrap();
    let mut net = Mlp::new(layout, 1);
    assert!(matches!(
        net.pin_inputs(2..INPUTS + 1),
        Err(NnError::Length {
            what: "input columns",
            ..
        })
    ));
}
