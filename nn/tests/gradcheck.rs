//! Numerical gradient checks against an independent f64 reference forward pass written
//! here from the documented parameter layout (per layer: weight [out, in] row-major, then
//! bias). Central differences of that reference, in f64, are compared with the crate's f32
//! analytic gradients.

use lcrl_nn::{Activation, Init, Layout, Mlp, NnError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// y = net(x) for `batch` rows, in f64, from the flat parameters.
fn reference_forward(layout: &Layout, params: &[f64], x: &[f64], batch: usize) -> Vec<f64> {
    let mut cur = x.to_vec();
    let mut offset = 0;
    for s in layout.layers() {
        let w = &params[offset..offset + s.outputs * s.inputs];
        let b = &params[offset + s.outputs * s.inputs..offset + s.param_count()];
        offset += s.param_count();
        let mut next = vec![0.0; batch * s.outputs];
        for r in 0..batch {
            for j in 0..s.outputs {
                let mut z = b[j];
                for i in 0..s.inputs {
                    z += w[j * s.inputs + i] * cur[r * s.inputs + i];
                }
                next[r * s.outputs + j] = match s.activation {
                    Activation::Identity => z,
                    Activation::Relu => z.max(0.0),
                    Activation::Tanh => z.tanh(),
                };
            }
        }
        cur = next;
    }
    cur
}

fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn random_vec(rng: &mut ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| (2.0 * rng.random::<f32>() - 1.0) * scale)
        .collect()
}

/// Central difference of `f` along coordinate `i` of `p`.
fn central_diff(p: &mut [f64], i: usize, h: f64, f: &dyn Fn(&[f64]) -> f64) -> f64 {
    let keep = p[i];
    p[i] = keep + h;
    let up = f(p);
    p[i] = keep - h;
    let down = f(p);
    p[i] = keep;
    (up - down) / (2.0 * h)
}

/// |a − n| ≤ rel·max(|a|, |n|) + abs, with `abs` scaled to the gradient's size so that
/// entries that are tiny compared with the rest are judged against float noise.
fn assert_close(what: &str, analytic: &[f32], numeric: &[f64], rel: f64) {
    assert_eq!(analytic.len(), numeric.len());
    let scale = numeric.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    assert!(scale > 0.0, "{what}: all-zero gradient checks nothing");
    for (k, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
        let a = f64::from(a);
        let tol = rel * a.abs().max(n.abs()) + 1e-5 * scale;
        assert!(
            (a - n).abs() <= tol,
            "{what}[{k}]: analytic {a}, numeric {n}"
        );
    }
}

/// Checks parameter and input gradients of L = Σ c ⊙ net(x) for one layout.
fn check_layout(layout: Layout, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let batch = 5;
    // PyTorch init gives non-zero biases, so bias gradients are tested away from zero.
    let mut net = Mlp::with_init(layout.clone(), Init::PyTorch, seed);
    let x = random_vec(&mut rng, batch * layout.input_dim(), 1.5);
    let c = random_vec(&mut rng, batch * layout.output_dim(), 1.0);
    let mut ws = net.workspace(8);

    // The crate's forward agrees with the reference.
    let y = net.forward(&mut ws, &x, batch).unwrap().to_vec();
    let y_ref = reference_forward(&layout, &to_f64(net.params()), &to_f64(&x), batch);
    for (a, b) in y.iter().zip(&y_ref) {
        assert!((f64::from(*a) - b).abs() < 1e-5 * (1.0 + b.abs()));
    }

    net.zero_grad();
    let n_in = layout.input_dim();
    let d_x = net
        .backward_with_input(&mut ws, &c, 0..n_in)
        .unwrap()
        .to_vec();
    let grads = net.grads().to_vec();

    let (c64, x64) = (to_f64(&c), to_f64(&x));
    let loss = |p: &[f64], xs: &[f64]| -> f64 {
        reference_forward(&layout, p, xs, batch)
            .iter()
            .zip(&c64)
            .map(|(y, c)| y * c)
            .sum()
    };
    let mut p64 = to_f64(net.params());
    let numeric_p: Vec<f64> = (0..p64.len())
        .map(|i| central_diff(&mut p64, i, 1e-6, &|p| loss(p, &x64)))
        .collect();
    assert_close(&format!("{layout} params"), &grads, &numeric_p, 1e-3);

    let p64 = to_f64(net.params());
    let mut xs = x64.clone();
    let numeric_x: Vec<f64> = (0..xs.len())
        .map(|i| central_diff(&mut xs, i, 1e-6, &|xs| loss(&p64, xs)))
        .collect();
    assert_close(&format!("{layout} input"), &d_x, &numeric_x, 1e-3);

    // A column range is exactly the matching columns of the full input gradient.
    let cols = 1..n_in;
    let part = net.input_grad(&mut ws, &c, cols.clone()).unwrap().to_vec();
    for r in 0..batch {
        let full_row = &d_x[r * n_in + cols.start..r * n_in + cols.end];
        let part_row = &part[r * cols.len()..(r + 1) * cols.len()];
        for (a, b) in full_row.iter().zip(part_row) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + a.abs()));
        }
    }
    // input_grad left the parameter gradients alone; backward accumulates.
    assert_eq!(net.grads(), &grads[..]);
    net.backward(&mut ws, &c).unwrap();
    for (g2, g) in net.grads().iter().zip(&grads) {
        assert!((g2 - 2.0 * g).abs() <= 1e-6 * (1.0 + g.abs()));
    }
}

#[test]
fn relu_hidden_tanh_output() {
    check_layout(Layout::mlp(4, &[7, 6], 3, Activation::Tanh).unwrap(), 11);
}

#[test]
fn relu_hidden_identity_output() {
    check_layout(
        Layout::mlp(5, &[8, 6], 1, Activation::Identity).unwrap(),
        12,
    );
}

#[test]
fn tanh_hidden_and_single_layer() {
    // Tanh and Identity in hidden positions, where backprop multiplies by their derivative.
    let mixed = Layout::new(
        vec![3, 6, 5, 4, 2],
        vec![
            Activation::Tanh,
            Activation::Identity,
            Activation::Relu,
            Activation::Tanh,
        ],
    )
    .unwrap();
    check_layout(mixed, 13);
    check_layout(Layout::mlp(4, &[], 3, Activation::Identity).unwrap(), 14);
}

/// J = mean_b Q(s_b, π(s_b)); dJ/d(actor params) through the critic's action columns.
#[test]
fn actor_through_critic_chain() {
    let (sd, ad, batch) = (3, 2, 6);
    let actor_layout = Layout::mlp(sd, &[8, 7], ad, Activation::Tanh).unwrap();
    let critic_layout = Layout::mlp(sd + ad, &[9, 8], 1, Activation::Identity).unwrap();
    let mut actor = Mlp::with_init(actor_layout.clone(), Init::PyTorch, 21);
    let mut critic = Mlp::with_init(critic_layout.clone(), Init::PyTorch, 22);
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let s = random_vec(&mut rng, batch * sd, 1.0);

    let mut aws = actor.workspace(batch);
    let mut cws = critic.workspace(batch);
    let a = actor.forward(&mut aws, &s, batch).unwrap().to_vec();
    let input = cws.input_mut(batch).unwrap();
    for b in 0..batch {
        input[b * (sd + ad)..b * (sd + ad) + sd].copy_from_slice(&s[b * sd..(b + 1) * sd]);
        input[b * (sd + ad) + sd..(b + 1) * (sd + ad)].copy_from_slice(&a[b * ad..(b + 1) * ad]);
    }
    critic.forward_in_place(&mut cws).unwrap();
    let d_q = vec![1.0 / batch as f32; batch];
    critic.zero_grad();
    let d_a = critic
        .input_grad(&mut cws, &d_q, sd..sd + ad)
        .unwrap()
        .to_vec();
    assert!(
        critic.grads().iter().all(|&g| g == 0.0),
        "critic grads untouched"
    );
    actor.zero_grad();
    actor.backward(&mut aws, &d_a).unwrap();

    let (s64, c64) = (to_f64(&s), to_f64(critic.params()));
    let objective = |ap: &[f64]| -> f64 {
        let a = reference_forward(&actor_layout, ap, &s64, batch);
        let mut x = Vec::with_capacity(batch * (sd + ad));
        for b in 0..batch {
            x.extend_from_slice(&s64[b * sd..(b + 1) * sd]);
            x.extend_from_slice(&a[b * ad..(b + 1) * ad]);
        }
        reference_forward(&critic_layout, &c64, &x, batch)
            .iter()
            .sum::<f64>()
            / batch as f64
    };
    let mut ap = to_f64(actor.params());
    let numeric: Vec<f64> = (0..ap.len())
        .map(|i| central_diff(&mut ap, i, 1e-6, &objective))
        .collect();
    assert_close("actor through critic", actor.grads(), &numeric, 1e-3);
}

#[test]
fn act_equals_forward_row() {
    let layout = Layout::mlp(6, &[33, 17], 4, Activation::Tanh).unwrap();
    let net = Mlp::new(layout, 5);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let x = random_vec(&mut rng, 3 * 6, 2.0);
    let mut ws = net.workspace(3);
    let y = net.forward(&mut ws, &x, 3).unwrap().to_vec();
    for r in 0..3 {
        let mut out = [0.0f32; 4];
        net.act(&x[r * 6..(r + 1) * 6], &mut out).unwrap();
        for (a, b) in out.iter().zip(&y[r * 4..(r + 1) * 4]) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
    let mut out = [0.0f32; 3];
    assert!(matches!(
        net.act(&x[..6], &mut out),
        Err(NnError::Length { .. })
    ));
}

#[test]
fn seeds_fix_the_network() {
    let layout = Layout::mlp(8, &[256, 256], 8, Activation::Tanh).unwrap();
    let a = Mlp::new(layout.clone(), 42);
    let b = Mlp::new(layout.clone(), 42);
    let c = Mlp::new(layout.clone(), 43);
    assert_eq!(a.params(), b.params());
    assert_ne!(a.params(), c.params());

    // Uniform bounds and spread: He √(6/fan_in) for ReLU layers, Glorot √(6/(in+out)) for
    // the Tanh output, biases zero; a uniform on ±L has mean square L²/3.
    for (t, bound) in a
        .tensors()
        .iter()
        .filter(|t| t.name.ends_with("weight"))
        .zip([
            (6.0f32 / 8.0).sqrt(),
            (6.0f32 / 256.0).sqrt(),
            (6.0f32 / 264.0).sqrt(),
        ])
    {
        let w = &a.params()[t.range()];
        assert!(w.iter().all(|x| x.abs() <= bound));
        let mean_sq = w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32;
        assert!(
            (mean_sq / (bound * bound / 3.0) - 1.0).abs() < 0.1,
            "{}",
            t.name
        );
    }
    for t in a.tensors().iter().filter(|t| t.name.ends_with("bias")) {
        assert!(a.params()[t.range()].iter().all(|&x| x == 0.0));
    }
}

#[test]
fn misuse_is_reported() {
    let layout = Layout::mlp(3, &[4], 2, Activation::Tanh).unwrap();
    let mut net = Mlp::new(layout.clone(), 1);
    let other = Mlp::new(layout, 2);
    let mut ws = net.workspace(2);

    assert_eq!(
        net.load_params(&[0.0; 5]),
        Err(NnError::Length {
            what: "parameters",
            expected: 26,
            got: 5
        })
    );
    assert!(matches!(
        net.backward(&mut ws, &[0.0; 4]),
        Err(NnError::StaleWorkspace)
    ));
    assert!(matches!(
        net.forward(&mut ws, &[0.0; 9], 3),
        Err(NnError::Batch { batch: 3, max: 2 })
    ));
    assert!(matches!(
        net.forward(&mut ws, &[0.0; 5], 2),
        Err(NnError::Length { .. })
    ));
    net.forward(&mut ws, &[0.1; 6], 2).unwrap();
    // Another network's backward, a wrong gradient length, a bad column range.
    let mut other = other;
    assert!(matches!(
        other.backward(&mut ws, &[0.0; 4]),
        Err(NnError::StaleWorkspace)
    ));
    assert!(matches!(
        net.backward(&mut ws, &[0.0; 3]),
        Err(NnError::Length { .. })
    ));
    assert!(matches!(
        net.input_grad(&mut ws, &[0.0; 4], 2..4),
        Err(NnError::Columns { .. })
    ));
    // Parameters changed after the forward pass: the activations are stale.
    let p = net.params().to_vec();
    net.load_params(&p).unwrap();
    assert!(matches!(
        net.backward(&mut ws, &[0.0; 4]),
        Err(NnError::StaleWorkspace)
    ));
    // A workspace of another layout.
    let wide = Mlp::new(Layout::mlp(3, &[5], 2, Activation::Tanh).unwrap(), 3);
    let mut wide_ws = wide.workspace(2);
    assert!(matches!(
        net.forward(&mut wide_ws, &[0.1; 6], 2),
        Err(NnError::WorkspaceMismatch)
    ));
    // Weights shipped elsewhere rebuild the same network; a wrong count is refused.
    let copy = Mlp::from_params(Layout::mlp(3, &[4], 2, Activation::Tanh).unwrap(), &p).unwrap();
    let (mut y1, mut y2) = ([0.0f32; 2], [0.0f32; 2]);
    net.act(&[0.3, -0.2, 0.9], &mut y1).unwrap();
    copy.act(&[0.3, -0.2, 0.9], &mut y2).unwrap();
    assert_eq!(y1, y2);
    assert_eq!(copy.layout_hash(), net.layout_hash());
    assert!(Mlp::from_params(Layout::mlp(3, &[4], 2, Activation::Tanh).unwrap(), &p[1..]).is_err());
}

/// `L = Σ c ⊙ net(x) + w Σ z²` over the output layer's pre-activations z: the penalty's
/// gradient against central differences of an f64 reference, including rows whose tanh
/// outputs are saturated (where only the penalty's part is left).
#[test]
fn preactivation_penalty_gradient() {
    let layout = Layout::mlp(4, &[7, 6], 3, Activation::Tanh).unwrap();
    let batch = 5;
    let mut net = Mlp::with_init(layout.clone(), Init::PyTorch, 31);
    // Scale the output layer up so that some rows saturate (|z| of several units).
    let last = layout.num_layers() - 1;
    let off = layout.layer_offset(last);
    let n_last = layout.layer(last).param_count();
    let mut p = net.params().to_vec();
    p[off..off + n_last].iter_mut().for_each(|v| *v *= 12.0);
    net.load_params(&p).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    let x = random_vec(&mut rng, batch * layout.input_dim(), 1.5);
    let c = random_vec(&mut rng, batch * layout.output_dim(), 1.0);
    let w = 0.05;
    let mut ws = net.workspace(batch);
    let y = net.forward(&mut ws, &x, batch).unwrap().to_vec();
    assert!(
        y.iter().any(|v| v.abs() > 0.99),
        "no saturated output: {y:?}"
    );
    net.zero_grad();
    net.backward_with_preactivation_penalty(&mut ws, &c, w)
        .unwrap();
    let grads = net.grads().to_vec();

    // The reference pre-activations: the network with an identity output layer.
    let mut acts = layout.activations().to_vec();
    *acts.last_mut().unwrap() = Activation::Identity;
    let linear = Layout::new(layout.sizes().to_vec(), acts).unwrap();
    let (c64, x64) = (to_f64(&c), to_f64(&x));
    let loss = |p: &[f64]| -> f64 {
        reference_forward(&linear, p, &x64, batch)
            .iter()
            .zip(&c64)
            .map(|(z, c)| c * z.tanh() + f64::from(w) * z * z)
            .sum()
    };
    let mut p64 = to_f64(net.params());
    let numeric: Vec<f64> = (0..p64.len())
        .map(|i| central_diff(&mut p64, i, 1e-6, &loss))
        .collect();
    assert_close("penalised params", &grads, &numeric, 1e-3);

    // Weight 0 is the plain backward pass, bit for bit.
    net.zero_grad();
    net.backward_with_preactivation_penalty(&mut ws, &c, 0.0)
        .unwrap();
    let plain_penalty = net.grads().to_vec();
    net.zero_grad();
    net.backward(&mut ws, &c).unwrap();
    assert_eq!(net.grads(), &plain_penalty[..]);
}
