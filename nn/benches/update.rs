//! One learner update, timed on one thread: `cargo bench -p lcrl-nn`.
//!
//! What one update contains (batch B = 256, hidden 256-256, state dim n, action dim n):
//!
//! 1. Write the batch's [s, a] rows into the critics' shared workspace; for each twin
//!    critic Q1, Q2 (input width 2n, output 1): forward, dL/dQ = 2(Q − y)/B, backward (parameter
//!    gradients), Adam step. The target y = r: CEBAF episodes are one step (d = 1), so the
//!    target networks' forward passes are skipped, as the learner does for all-terminal
//!    batches.
//! 2. `lc-td3` only: the same for the surrogate O(s, a) → E (input 2n, output 1).
//! 3. Actor step (every update here, the worst case of TD3's policy delay): π(s) forward,
//!    [s, π(s)] into Q1's workspace, Q1 forward, dL/da from Q1's action columns (no
//!    critic parameter gradients); `lc-td3` adds O(s, π(s)) forward and β·dC/dO back to
//!    its action columns; actor backward, Adam step.
//! 4. Polyak averaging of the targets Q1', Q2', π' (τ = 0.005).
//!
//! FLOPs counted are those of the matrix products (2·m·k·n each), from the layouts:
//! a layer of `i → o` costs F = 2·B·i·o per product; a training pass is forward F,
//! weight gradient F, and input gradient F for every layer but the first; the actor
//! loss's pass through a critic is forward F for every layer, input gradient F for layers
//! after the first and 2·B·o·n for the first (action columns only). Elementwise work
//! (bias, activations, Adam, Polyak, copies) is not counted but is in the time.
//!
//! The floor is those FLOPs at this machine's single-thread sgemm rate, measured here:
//! (a) at the rate of the dominant 256×256×256 product; (b) each product at the rate
//! measured for its own shape and stride pattern (products with a dimension of 1, which
//! lcrl-nn computes without sgemm, at the 256³ rate). Times are the fastest of 20 chunks,
//! for the updates and the sgemm rates alike, all taken round-robin (see `Timer`).

use std::hint::black_box;
use std::time::{Duration, Instant};

use lcrl_nn::{Activation, Adam, Layout, Mlp, Workspace, polyak};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const BATCH: usize = 256;
const HIDDEN: [usize; 2] = [256, 256];
const DIMS: [usize; 4] = [8, 16, 32, 197];
const TAU: f32 = 0.005;

/// How the operands of one product are laid out, as `lcrl-nn` calls sgemm.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Pattern {
    /// x Wᵀ: A row-major, B = W [o, i] read transposed.
    Forward,
    /// δᵀ x: A = δ [B, o] read transposed, B row-major, C accumulated.
    WeightGrad,
    /// δ W: both row-major (W possibly a column block with row stride `ld`).
    InputGrad { ld: usize },
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
struct Product {
    m: usize,
    k: usize,
    n: usize,
    pattern: Pattern,
}

impl Product {
    fn flops(&self) -> f64 {
        2.0 * (self.m * self.k * self.n) as f64
    }
}

/// The products of a forward pass and, optionally, a backward pass.
fn products(layout: &Layout, weight_grads: bool, input_cols: Option<usize>) -> Vec<Product> {
    let mut out = Vec::new();
    for s in layout.layers() {
        out.push(Product {
            m: BATCH,
            k: s.inputs,
            n: s.outputs,
            pattern: Pattern::Forward,
        });
    }
    for (l, s) in layout.layers().enumerate() {
        if weight_grads {
            out.push(Product {
                m: s.outputs,
                k: BATCH,
                n: s.inputs,
                pattern: Pattern::WeightGrad,
            });
        }
        let cols = if l > 0 { Some(s.inputs) } else { input_cols };
        if let Some(c) = cols {
            out.push(Product {
                m: BATCH,
                k: s.outputs,
                n: c,
                pattern: Pattern::InputGrad { ld: s.inputs },
            });
        }
    }
    out
}

fn update_products(n: usize, with_surrogate: bool) -> Vec<Product> {
    let critic = Layout::mlp(2 * n, &HIDDEN, 1, Activation::Identity).expect("layout");
    let actor = Layout::mlp(n, &HIDDEN, n, Activation::Tanh).expect("layout");
    let trained = if with_surrogate { 3 } else { 2 };
    let through = if with_surrogate { 2 } else { 1 };
    let mut all = Vec::new();
    for _ in 0..trained {
        all.extend(products(&critic, true, None));
    }
    for _ in 0..through {
        all.extend(products(&critic, false, Some(n)));
    }
    all.extend(products(&actor, true, None));
    all
}

/// A timer for one sgemm product of the given shape and stride pattern.
fn sgemm_timer(p: Product) -> Timer {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let Product { m, k, n, pattern } = p;
    let ld_b = match pattern {
        Pattern::InputGrad { ld } => ld,
        _ => n,
    };
    let a: Vec<f32> = (0..m * k).map(|_| rng.random::<f32>() - 0.5).collect();
    let b: Vec<f32> = (0..k * ld_b.max(n))
        .map(|_| rng.random::<f32>() - 0.5)
        .collect();
    let mut c = vec![0.0f32; m * n];
    let (rsa, csa, rsb, csb, beta) = match pattern {
        Pattern::Forward => (k, 1, 1, k, 0.0),
        Pattern::WeightGrad => (1, m, n, 1, 1.0),
        Pattern::InputGrad { ld } => (k, 1, ld, 1, 0.0),
    };
    Timer::new(
        move || {
            // SAFETY: A is m×k with strides (rsa, csa) inside `a` (m·k elements, either
            // row-major or its transpose); B is k×n with strides (rsb, csb) inside `b`
            // (k·max(ld, n) elements); C is a dense m×n row-major buffer.
            unsafe {
                matrixmultiply::sgemm(
                    m,
                    k,
                    n,
                    1.0,
                    a.as_ptr(),
                    rsa as isize,
                    csa as isize,
                    b.as_ptr(),
                    rsb as isize,
                    csb as isize,
                    beta,
                    c.as_mut_ptr(),
                    n as isize,
                    1,
                );
            }
            black_box(&mut c);
        },
        Duration::from_millis(10),
    )
}

/// A piece of work timed in chunks of `reps` calls; `best` is the fastest chunk's time per
/// call. The minimum, not the median, because the machine is shared: other processes only
/// ever add time. All timers run round-robin, one chunk each per round, so that a burst of
/// load elsewhere slows one round of everything rather than every chunk of one row.
struct Timer {
    work: Box<dyn FnMut()>,
    reps: usize,
    best: f64,
}

impl Timer {
    fn new(mut work: impl FnMut() + 'static, chunk: Duration) -> Self {
        // Warm up (page faults, caches, clock) and size a chunk.
        let start = Instant::now();
        let mut calls = 0usize;
        while start.elapsed() < chunk / 2 || calls < 3 {
            work();
            calls += 1;
        }
        let per_call = start.elapsed().as_secs_f64() / calls as f64;
        Timer {
            work: Box::new(work),
            reps: ((chunk.as_secs_f64() / per_call) as usize).max(1),
            best: f64::INFINITY,
        }
    }

    fn run_chunk(&mut self) {
        let t = Instant::now();
        for _ in 0..self.reps {
            (self.work)();
        }
        self.best = self.best.min(t.elapsed().as_secs_f64() / self.reps as f64);
    }
}

const ROUNDS: usize = 20;

fn run_rounds(timers: &mut [&mut Timer]) {
    for _ in 0..ROUNDS {
        for t in timers.iter_mut() {
            t.run_chunk();
        }
    }
}

/// Networks, optimisers, workspaces and a fixed batch for one agent at one dim.
struct Bench {
    n: usize,
    critics: [Mlp; 2],
    critic_targets: [Mlp; 2],
    critic_opts: [Adam; 2],
    surrogate: Option<(Mlp, Adam, Workspace)>,
    actor: Mlp,
    actor_target: Mlp,
    actor_opt: Adam,
    critic_ws: Workspace,
    actor_ws: Workspace,
    states: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    energies: Vec<f32>,
    d_out: Vec<f32>,
    d_actions: Vec<f32>,
}

impl Bench {
    fn new(n: usize, with_surrogate: bool) -> Self {
        let critic_layout = Layout::mlp(2 * n, &HIDDEN, 1, Activation::Identity).expect("layout");
        let actor_layout = Layout::mlp(n, &HIDDEN, n, Activation::Tanh).expect("layout");
        let critics = [
            Mlp::new(critic_layout.clone(), 1),
            Mlp::new(critic_layout.clone(), 2),
        ];
        let actor = Mlp::new(actor_layout, 3);
        let p = critics[0].params().len();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut uniform = |len: usize| -> Vec<f32> {
            (0..len).map(|_| 2.0 * rng.random::<f32>() - 1.0).collect()
        };
        Bench {
            n,
            critic_targets: critics.clone(),
            critic_opts: [Adam::new(p, 3e-4), Adam::new(p, 3e-4)],
            surrogate: with_surrogate.then(|| {
                let s = Mlp::new(critic_layout.clone(), 5);
                let opt = Adam::new(s.params().len(), 3e-4);
                let ws = s.workspace(BATCH);
                (s, opt, ws)
            }),
            critic_ws: critics[0].workspace(BATCH),
            critics,
            actor_target: actor.clone(),
            actor_opt: Adam::new(actor.params().len(), 3e-4),
            actor_ws: actor.workspace(BATCH),
            actor,
            states: uniform(BATCH * n),
            actions: uniform(BATCH * n),
            rewards: uniform(BATCH),
            energies: uniform(BATCH),
            d_out: vec![0.0; BATCH],
            d_actions: vec![0.0; BATCH * n],
        }
    }

    /// Writes the rows [s, a] into a critic-shaped workspace.
    fn stage(ws: &mut Workspace, n: usize, states: &[f32], actions: &[f32]) {
        let input = ws.input_mut(BATCH).expect("batch fits");
        for ((row, s), a) in input
            .chunks_exact_mut(2 * n)
            .zip(states.chunks_exact(n))
            .zip(actions.chunks_exact(n))
        {
            row[..n].copy_from_slice(s);
            row[n..].copy_from_slice(a);
        }
    }

    /// One regression step of `net` towards `targets` by MSE, inputs already staged.
    fn regress(net: &mut Mlp, opt: &mut Adam, ws: &mut Workspace, targets: &[f32], d: &mut [f32]) {
        let out = net.forward_in_place(ws).expect("forward");
        for ((d, q), y) in d.iter_mut().zip(out).zip(targets) {
            *d = 2.0 * (q - y) / BATCH as f32;
        }
        net.zero_grad();
        net.backward(ws, d).expect("backward");
        let (p, g) = net.params_and_grads_mut();
        opt.step(p, g).expect("adam");
    }

    fn update(&mut self) {
        let n = self.n;
        // Both critics read the same staged [s, a] rows (a backward pass leaves them).
        Self::stage(&mut self.critic_ws, n, &self.states, &self.actions);
        for (q, opt) in self.critics.iter_mut().zip(&mut self.critic_opts) {
            Self::regress(q, opt, &mut self.critic_ws, &self.rewards, &mut self.d_out);
        }
        if let Some((sur, opt, ws)) = &mut self.surrogate {
            Self::stage(ws, n, &self.states, &self.actions);
            Self::regress(sur, opt, ws, &self.energies, &mut self.d_out);
        }

        // Actor: maximise mean Q1(s, π(s)) (+ β C(O(s, π(s))) for lc-td3).
        let pi = self
            .actor
            .forward(&mut self.actor_ws, &self.states, BATCH)
            .expect("forward");
        Self::stage(&mut self.critic_ws, n, &self.states, pi);
        self.critics[0]
            .forward_in_place(&mut self.critic_ws)
            .expect("forward");
        self.d_out.fill(-1.0 / BATCH as f32);
        let d_a = self.critics[0]
            .input_grad(&mut self.critic_ws, &self.d_out, n..2 * n)
            .expect("input grad");
        self.d_actions.copy_from_slice(d_a);
        if let Some((sur, _, ws)) = &mut self.surrogate {
            Self::stage(ws, n, &self.states, self.actor_ws.output());
            let o = sur.forward_in_place(ws).expect("forward");
            // A quadratic penalty C(o) = −o², β = 1: dL/do = 2o/B.
            for (d, o) in self.d_out.iter_mut().zip(o) {
                *d = 2.0 * o / BATCH as f32;
            }
            let d_a = sur
                .input_grad(ws, &self.d_out, n..2 * n)
                .expect("input grad");
            for (acc, d) in self.d_actions.iter_mut().zip(d_a) {
                *acc += d;
            }
        }
        self.actor.zero_grad();
        self.actor
            .backward(&mut self.actor_ws, &self.d_actions)
            .expect("backward");
        let (p, g) = self.actor.params_and_grads_mut();
        self.actor_opt.step(p, g).expect("adam");

        for (t, q) in self.critic_targets.iter_mut().zip(&self.critics) {
            polyak(t.params_mut(), q.params(), TAU).expect("polyak");
        }
        polyak(self.actor_target.params_mut(), self.actor.params(), TAU).expect("polyak");
    }
}

fn main() {
    // `cargo bench -p lcrl-nn -- 197` runs only the dims given (cargo adds `--bench`).
    let mut dims: Vec<usize> = std::env::args().filter_map(|a| a.parse().ok()).collect();
    if dims.is_empty() {
        dims = DIMS.to_vec();
    }
    let square = Product {
        m: BATCH,
        k: 256,
        n: 256,
        pattern: Pattern::Forward,
    };

    // Every distinct sgemm product of the updates (those with a dimension of 1 do not go
    // through sgemm: lcrl-nn computes them as matrix-vector or outer products, and the
    // floor counts them at the 256³ rate).
    let mut shapes = vec![square];
    let mut rows = Vec::new();
    for &n in &dims {
        for with_surrogate in [false, true] {
            let prods = update_products(n, with_surrogate);
            for p in &prods {
                if p.m > 1 && p.k > 1 && p.n > 1 && !shapes.contains(p) {
                    shapes.push(*p);
                }
            }
            let mut bench = Bench::new(n, with_surrogate);
            let timer = Timer::new(move || bench.update(), Duration::from_millis(50));
            rows.push((n, with_surrogate, prods, timer));
        }
    }
    let mut sgemm: Vec<(Product, Timer)> = shapes.iter().map(|&p| (p, sgemm_timer(p))).collect();
    let mut acts: Vec<(usize, Timer)> = dims
        .iter()
        .map(|&n| {
            let layout = Layout::mlp(n, &HIDDEN, n, Activation::Tanh).expect("layout");
            let actor = Mlp::new(layout, 3);
            let obs = vec![0.25f32; n];
            let mut out = vec![0.0f32; n];
            let timer = Timer::new(
                move || {
                    actor.act(black_box(&obs), &mut out).expect("act");
                    black_box(&mut out);
                },
                Duration::from_millis(5),
            );
            (n, timer)
        })
        .collect();

    let mut all: Vec<&mut Timer> = sgemm.iter_mut().map(|(_, t)| t).collect();
    all.extend(rows.iter_mut().map(|(_, _, _, t)| t));
    all.extend(acts.iter_mut().map(|(_, t)| t));
    run_rounds(&mut all);

    let rate = |p: &Product| -> f64 {
        let shape = if p.m == 1 || p.k == 1 || p.n == 1 {
            &square
        } else {
            p
        };
        let (_, t) = sgemm.iter().find(|(q, _)| q == shape).expect("timed shape");
        shape.flops() / t.best
    };
    let peak = rate(&square);
    println!("lcrl-nn update benchmark: batch {BATCH}, hidden 256-256, one thread");
    println!(
        "sgemm 256x256x256 (x Wt pattern): {:.1} GFLOP/s",
        peak / 1e9
    );
    println!();
    println!(
        "| dim | agent  | MFLOP/update | ms/update | GFLOP/s | floor ms (a) | ratio (a) | floor ms (b) | ratio (b) |"
    );
    println!(
        "|-----|--------|--------------|-----------|---------|--------------|-----------|--------------|-----------|"
    );
    for (n, with_surrogate, prods, timer) in &rows {
        let flops: f64 = prods.iter().map(Product::flops).sum();
        let floor_a = flops / peak;
        let floor_b: f64 = prods.iter().map(|p| p.flops() / rate(p)).sum();
        let secs = timer.best;
        println!(
            "| {n:>3} | {:<6} | {:>12.1} | {:>9.3} | {:>7.1} | {:>12.3} | {:>9.2} | {:>12.3} | {:>9.2} |",
            if *with_surrogate { "lc-td3" } else { "td3" },
            flops / 1e6,
            secs * 1e3,
            flops / secs / 1e9,
            floor_a * 1e3,
            secs / floor_a,
            floor_b * 1e3,
            secs / floor_b,
        );
    }

    println!();
    println!("Mlp::act, one observation (actor n -> 256 -> 256 -> n, tanh):");
    for (n, t) in &acts {
        println!("  n = {n:>3}: {:.1} us", t.best * 1e6);
    }

    println!();
    println!("sgemm rate per product (m x k x n, pattern): GFLOP/s");
    for (p, t) in &sgemm {
        println!(
            "  {:>3} x {:>3} x {:>3} {:?}: {:.1}",
            p.m,
            p.k,
            p.n,
            p.pattern,
            p.flops() / t.best / 1e9
        );
    }
}
