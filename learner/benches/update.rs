//! The agents' own update, timed at `td3.threads = 1` and `2`:
//! `cargo bench -p lcrl-learner --bench update`.
//!
//! Each row builds the agent `learner train` would build for the problem (its shipped
//! defaults, `TrainConfig::defaults`), with `td3.policy_delay = 1` so that the actor steps on
//! every update (TD3's worst case, and the shape the floor below counts), fills a replay
//! buffer with 4,096 transitions of random actions on the problem's simulator, samples one
//! batch and times `Agent::update` on it. What one update contains (batch B = 256, hidden
//! 256-256, state and action dim n), as the agents compute it:
//!
//! 1. Twin critics Q1, Q2 (input 2n, output 1): forward, MSE gradient, backward, Adam. The
//!    target y = r: CEBAF episodes are one step, so the target networks are not evaluated
//!    for an all-terminal batch.
//! 2. LC-TD3: the same for the neural surrogate O(s, a) → E. Sparse-LC-TD3: one
//!    gradient step of the polynomial library's weights (elementwise, no matrix product).
//! 3. Actor step: π(s) forward, Q1 forward on [s, π(s)] and its action-column input
//!    gradient; LC-TD3 adds the surrogate's forward and input gradient, Sparse-LC-TD3 the
//!    library's gradient (elementwise); actor backward, Adam.
//! 4. Polyak averaging of Q1', Q2', π'.
//!
//! FLOPs counted are those of the matrix products (2·m·k·n each), from the layouts:
//! a layer of `i → o` costs F = 2·B·i·o per product; a training pass is forward F,
//! weight gradient F, and input gradient F for every layer but the first; the actor
//! loss's pass through a critic is forward F for every layer, input gradient F for layers
//! after the first and 2·B·o·n for the first (action columns only). Where the problem's
//! defaults pin the state inputs (`td3.state_input = false`: every north-linac agent and
//! 32d TD3), the first layers' weight gradients count their free columns only, and the
//! actor's first layer, all of whose inputs are pinned, no product (`Mlp::pin_inputs` skips
//! them). Elementwise work (bias, activations, Adam, Polyak, copies, the library) is not
//! counted but is in the time.
//!
//! The floor is those FLOPs at this machine's single-thread sgemm rate, measured here:
//! (a) at the rate of the dominant 256×256×256 product; (b) each product at the rate
//! measured for its own shape and stride pattern (products with a dimension of 1, which
//! lcrl-nn computes without sgemm, at the 256³ rate). Times are the fastest of 20 chunks,
//! for the updates and the sgemm rates alike, all taken round-robin (see `Timer`).
//!
//! The same update is timed again with `td3.threads = 2` (on a pool of two threads: the
//! critics' steps, the LC agents' surrogate fit and the two parts of the actor gradient at
//! once, every other product of at least 2^20 multiply-adds split by rows; same results)
//! beside the one-thread time, with the speedup. The two-thread column needs two idle cores
//! to mean anything: run it pinned, e.g. `taskset -c 0,1 cargo bench ...`. The last lines
//! time entering a pool of two and one `join` on it, what an update and each of its
//! parallel sections pay, and count the products the two-thread updates split.
//!
//! For a profiler, `LCRL_BENCH_PROFILE=north-linac:td3:1` runs one row's update alone (see
//! `profile`), e.g. `LCRL_BENCH_PROFILE=... perf record target/release/deps/update-<hash>`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use lcrl_agents::Agent;
use lcrl_agents::config::AgentKind;
use lcrl_agents::replay::{Batch, ReplayBuffer, TransitionShape};
use lcrl_nn::{Activation, Layout, Mlp};
use lcrl_physics::registry::{EnvOptions, build_env};
use lcrl_proto::runtime::TransitionView;
use lcrl_training::config::TrainConfig;
use lcrl_training::config::agent_shape;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const BATCH: usize = 256;
const HIDDEN: [usize; 2] = [256, 256];
const PROBLEMS: [&str; 4] = ["8d", "16d", "32d", "north-linac"];
const AGENTS: [AgentKind; 3] = [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3];
const TRANSITIONS: usize = 4096;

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

/// The products of a forward pass and, optionally, a backward pass, for a network whose
/// first `pinned` inputs are pinned (`Mlp::pin_inputs`): their weight gradient is not
/// computed, nor the first layer's product when every input is pinned.
fn products(
    layout: &Layout,
    weight_grads: bool,
    input_cols: Option<usize>,
    pinned: usize,
) -> Vec<Product> {
    let mut out = Vec::new();
    for (l, s) in layout.layers().enumerate() {
        if l == 0 && pinned == s.inputs {
            continue;
        }
        out.push(Product {
            m: BATCH,
            k: s.inputs,
            n: s.outputs,
            pattern: Pattern::Forward,
        });
    }
    for (l, s) in layout.layers().enumerate() {
        let free = if l == 0 { s.inputs - pinned } else { s.inputs };
        if weight_grads && free > 0 {
            out.push(Product {
                m: s.outputs,
                k: BATCH,
                n: free,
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

/// `pinned`: the state inputs are pinned (`td3.state_input = false`) in every network.
fn update_products(n: usize, agent: AgentKind, pinned: bool) -> Vec<Product> {
    let critic = Layout::mlp(2 * n, &HIDDEN, 1, Activation::Identity).expect("layout");
    let actor = Layout::mlp(n, &HIDDEN, n, Activation::Tanh).expect("layout");
    let pinned = if pinned { n } else { 0 };
    // Only LC-TD3's surrogate is a network; the library's products are elementwise.
    let with_surrogate = agent == AgentKind::LcTd3;
    let trained = if with_surrogate { 3 } else { 2 };
    let through = if with_surrogate { 2 } else { 1 };
    let mut all = Vec::new();
    for _ in 0..trained {
        all.extend(products(&critic, true, None, pinned));
    }
    for _ in 0..through {
        all.extend(products(&critic, false, Some(n), pinned));
    }
    all.extend(products(&actor, true, None, pinned));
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
/// One agent, its replay buffer and one sampled batch.
struct Bench {
    agent: Box<dyn Agent>,
    replay: ReplayBuffer,
    batch: Batch,
}

impl Bench {
    fn new(problem: &str, kind: AgentKind, threads: usize) -> (Self, usize) {
        let mut cfg = TrainConfig::defaults(problem, kind);
        cfg.td3.policy_delay = 1;
        cfg.td3.threads = threads;
        assert_eq!(
            (cfg.td3.batch_size, cfg.td3.hidden.as_slice()),
            (BATCH, &HIDDEN[..])
        );
        let (mut env, _) = build_env(&EnvOptions {
            problem,
            objective: Some(cfg.objective),
            seed: 1,
            ..EnvOptions::default()
        })
        .expect("shipped problem");
        let spec = env.spec().clone();
        let shape = agent_shape(&spec, &cfg);
        let agent = cfg.build_agent(&shape).expect("agent");
        let mut replay = ReplayBuffer::new(
            TransitionShape {
                obs: spec.obs_dim,
                action: spec.action_dim,
                reward: spec.objective_names.len(),
                observables: spec.observable_names.len(),
                alpha: 0,
            },
            TRANSITIONS,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        for _ in 0..TRANSITIONS {
            let obs = f32s(&env.reset(None).expect("reset"));
            let action: Vec<f64> = (0..spec.action_dim)
                .map(|_| rng.random_range(-1.0..=1.0))
                .collect();
            let step = env.step(&action).expect("step");
            replay
                .push(&TransitionView {
                    obs: &obs,
                    action: &f32s(&action),
                    reward: &f32s(&step.reward),
                    next_obs: &f32s(&step.next_obs),
                    done: 1.0,
                    observables: &f32s(&step.observables),
                    alpha: &[],
                })
                .expect("transition fits");
        }
        let mut batch = Batch::default();
        let mut rows = Vec::new();
        replay
            .sample_into(BATCH, &mut rng, &mut rows, &mut batch)
            .expect("batch");
        (
            Self {
                agent,
                replay,
                batch,
            },
            spec.action_dim,
        )
    }

    fn update(&mut self) {
        black_box(
            self.agent
                .update(&self.batch, &self.replay)
                .expect("update"),
        );
    }
}

/// `LCRL_BENCH_PROFILE=PROBLEM:AGENT:THREADS` (e.g. `north-linac:td3:1`): only that update,
/// back to back for 8 s, then the distribution of its times; for a profiler
/// (`perf record`), which the round-robin timing below would mix with every other row.
fn profile(spec: &str) {
    let parts: Vec<&str> = spec.split(':').collect();
    let [problem, agent, threads] = parts[..] else {
        panic!("LCRL_BENCH_PROFILE={spec}: expected PROBLEM:AGENT:THREADS");
    };
    let kind = AGENTS
        .into_iter()
        .find(|k| k.name() == agent)
        .unwrap_or_else(|| panic!("LCRL_BENCH_PROFILE: no agent {agent}"));
    let threads = threads
        .parse()
        .unwrap_or_else(|_| panic!("LCRL_BENCH_PROFILE: threads {threads}"));
    let (mut bench, _) = Bench::new(problem, kind, threads);
    let start = Instant::now();
    let mut ms = Vec::new();
    while start.elapsed() < Duration::from_secs(8) {
        let t = Instant::now();
        bench.update();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    let q = |f: f64| ms[((ms.len() - 1) as f64 * f) as usize];
    println!(
        "{problem} {agent}, {threads} thread(s): {} updates, ms min {:.3}, p10 {:.3}, median {:.3}, p90 {:.3}, max {:.3}",
        ms.len(),
        q(0.0),
        q(0.1),
        q(0.5),
        q(0.9),
        q(1.0)
    );
}

fn main() {
    if let Ok(spec) = std::env::var("LCRL_BENCH_PROFILE") {
        profile(&spec);
        return;
    }
    // `cargo bench -p lcrl-learner --bench update -- 32d north-linac` runs only the problems
    // given (cargo adds `--bench`).
    let mut problems: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| PROBLEMS.contains(&a.as_str()))
        .collect();
    if problems.is_empty() {
        problems = PROBLEMS.iter().map(|p| p.to_string()).collect();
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
    let mut dims = Vec::new();
    for problem in &problems {
        for kind in AGENTS {
            let (mut bench, n) = Bench::new(problem, kind, 1);
            let (mut bench2, _) = Bench::new(problem, kind, 2);
            let pinned = !TrainConfig::defaults(problem, kind).td3.state_input;
            let prods = update_products(n, kind, pinned);
            for p in &prods {
                if p.m > 1 && p.k > 1 && p.n > 1 && !shapes.contains(p) {
                    shapes.push(*p);
                }
            }
            let timer = Timer::new(move || bench.update(), Duration::from_millis(40));
            let timer2 = Timer::new(move || bench2.update(), Duration::from_millis(40));
            rows.push((problem.as_str(), n, kind, prods, timer, timer2));
        }
        dims.push(rows.last().map_or(0, |r| r.1));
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

    // What an update and a parallel section pay on top of their work: enter a pool of two
    // (`UpdatePool::run`) and join two empty halves on it.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("a pool of two threads");
    let mut spawn = Timer::new(
        move || {
            pool.install(|| rayon::join(|| black_box(1u32), || black_box(2u32)));
        },
        Duration::from_millis(5),
    );

    let mut all: Vec<&mut Timer> = sgemm.iter_mut().map(|(_, t)| t).collect();
    for (_, _, _, _, t1, t2) in rows.iter_mut() {
        all.push(t1);
        all.push(t2);
    }
    all.extend(acts.iter_mut().map(|(_, t)| t));
    all.push(&mut spawn);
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
    println!(
        "lcrl agents' update (Agent::update, policy_delay 1): batch {BATCH}, hidden 256-256; \
         GFLOP/s and floors at td3.threads = 1"
    );
    println!(
        "sgemm 256x256x256 (x Wt pattern): {:.1} GFLOP/s",
        peak / 1e9
    );
    println!();
    println!(
        "| problem | dim | agent | MFLOP/update | ms/update 1 thread | ms/update 2 threads | speedup | GFLOP/s | floor ms (a) | ratio (a) | floor ms (b) | ratio (b) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (problem, n, kind, prods, timer, timer2) in &rows {
        let flops: f64 = prods.iter().map(Product::flops).sum();
        let floor_a = flops / peak;
        let floor_b: f64 = prods.iter().map(|p| p.flops() / rate(p)).sum();
        let (secs, secs2) = (timer.best, timer2.best);
        println!(
            "| {problem} | {n} | {} | {:.1} | {:.3} | {:.3} | {:.2} | {:.1} | {:.3} | {:.2} | {:.3} | {:.2} |",
            kind.name(),
            flops / 1e6,
            secs * 1e3,
            secs2 * 1e3,
            secs / secs2,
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
    println!(
        "a pool of two entered and one join on it: {:.1} us; products split over two threads: {}",
        spawn.best * 1e6,
        lcrl_nn::split_products()
    );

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
