//! Agent tests on small synthetic problems (fast in release mode).

use lcrl_physics::BandConstraint;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::config::{ConstraintConfig, LibraryFit, Td3Config};
use crate::equation::ExactModel;
use crate::library::{LibraryConfig, Variables};
use crate::replay::{TransitionShape, TransitionView};
use crate::stlsq::{StlsqConfig, stlsq};
use crate::surrogate::{LibrarySurrogate, NeuralSurrogate, Surrogate};
use crate::*;

/// The synthetic one-step problem: the state is ignored, the reward `−Σ a²` wants `a = 0`,
/// the constrained observable `o = 0.3 + a0 + 0.5 a1` (observable 1 of three) must lie in
/// [0.9, 1.2], which `a = 0` (o = 0.3) misses.
const STATE_DIM: usize = 2;
const ACTION_DIM: usize = 2;
const INTERCEPT: f64 = 0.3;
const COEFS: [f64; 2] = [1.0, 0.5];
const BAND: (f64, f64) = (0.9, 1.2);
const MARGIN: f64 = 0.05;

fn observable(a: &[f32]) -> f32 {
    (INTERCEPT + COEFS[0] * f64::from(a[0]) + COEFS[1] * f64::from(a[1])) as f32
}

fn true_band() -> BandConstraint {
    BandConstraint {
        observable: 1,
        lower: BAND.0,
        upper: BAND.1,
        weight: 5.0,
    }
}

fn shape() -> AgentShape {
    AgentShape {
        state_dim: STATE_DIM,
        action_dim: ACTION_DIM,
        reward_dim: 1,
        observable_dim: 3,
        constraint: true_band().tightened(MARGIN),
    }
}

fn transition_shape() -> TransitionShape {
    TransitionShape {
        obs: STATE_DIM,
        action: ACTION_DIM,
        reward: 1,
        observables: 3,
        alpha: 0,
    }
}

/// What an agent is built from: the agent, its hyper-parameters and its seed.
#[derive(Debug, Clone)]
struct Config {
    agent: AgentKind,
    seed: u64,
    td3: Td3Config,
    constraint: ConstraintConfig,
}

impl Config {
    /// The paper's hyper-parameters (the learner's for 8d), seed 0.
    fn defaults(agent: AgentKind) -> Self {
        Self {
            agent,
            seed: 0,
            td3: Td3Config::default(),
            constraint: ConstraintConfig::default(),
        }
    }
}

fn build(cfg: &Config, shape: &AgentShape) -> Result<Box<dyn Agent>, AgentError> {
    crate::build(cfg.agent, &cfg.td3, &cfg.constraint, shape, cfg.seed)
}

/// Small networks so that a few thousand updates take about a second.
fn config(agent: AgentKind, seed: u64) -> Config {
    let mut cfg = Config::defaults(agent);
    cfg.seed = seed;
    cfg.td3.hidden = vec![64, 64];
    cfg.td3.batch_size = 64;
    cfg.td3.actor_lr = 1e-3;
    cfg.td3.critic_lr = 1e-3;
    cfg.td3.lr_decay = 1.0;
    cfg.constraint.surrogate_hidden = vec![32, 32];
    cfg.constraint.beta = 20.0;
    cfg
}

fn push_step(replay: &mut ReplayBuffer, state: &[f32], action: &[f32], done: f32) {
    let r = -action.iter().map(|a| a * a).sum::<f32>();
    let o = observable(action);
    let next: Vec<f32> = state.iter().map(|s| -s).collect();
    replay
        .push(&TransitionView {
            obs: state,
            action,
            reward: &[r],
            next_obs: &next,
            done,
            observables: &[r, o, 7.0],
            alpha: &[],
        })
        .expect("shapes match");
}

/// The serial loop on the synthetic problem: uniform random actions during the warm-up,
/// then `π(s) + N(0, 0.2)` clipped, one update per step.
fn train(agent: &mut dyn Agent, steps: usize, seed: u64) -> ReplayBuffer {
    let mut replay = ReplayBuffer::new(transition_shape(), steps);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut rows, mut batch) = (Vec::new(), Batch::default());
    let warmup = 300;
    let mut a = [0.0f32; ACTION_DIM];
    for step in 0..steps {
        let s: Vec<f32> = (0..STATE_DIM)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        if step < warmup {
            a.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
        } else {
            agent.policy().act(&s, &mut a).expect("shapes match");
            for x in &mut a {
                let noise: f32 = rng.sample(StandardNormal);
                *x = (*x + 0.2 * noise).clamp(-1.0, 1.0);
            }
        }
        push_step(&mut replay, &s, &a, 1.0);
        if step + 1 >= warmup {
            replay
                .sample_into(64, &mut rng, &mut rows, &mut batch)
                .expect("non-empty");
            agent.update(&batch, &replay).expect("update");
        }
    }
    replay
}

/// Observables and `Σ a²` of the deterministic policy on 32 fresh states.
fn evaluate(agent: &dyn Agent) -> Vec<(f32, f32)> {
    let mut rng = ChaCha8Rng::seed_from_u64(999);
    let mut a = [0.0f32; ACTION_DIM];
    (0..32)
        .map(|_| {
            let s: Vec<f32> = (0..STATE_DIM)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            agent.policy().act(&s, &mut a).expect("shapes match");
            (observable(&a), a.iter().map(|x| x * x).sum())
        })
        .collect()
}

/// The cheapest in-band action: `o` on the lower training edge 0.95, `a ∝ k`, so
/// `Σ a² = (0.95 − 0.3)² / |k|²`.
fn optimal_cost() -> f32 {
    let k2 = COEFS[0] * COEFS[0] + COEFS[1] * COEFS[1];
    ((BAND.0 + MARGIN - INTERCEPT).powi(2) / k2) as f32
}

fn assert_learns_the_band(kind: AgentKind) -> Box<dyn Agent> {
    let mut agent = build(&config(kind, 11), &shape()).expect("agent");
    train(agent.as_mut(), 4000, 5);
    let results = evaluate(agent.as_ref());
    let band = true_band();
    for &(o, _) in &results {
        assert!(
            band.contains(f64::from(o)),
            "{kind:?}: o = {o} outside {BAND:?}"
        );
    }
    // In band, and not needlessly deep inside it: the mean cost is within 40 % of the
    // cheapest in-band action's (0.338 at o = 0.95; o = 1.1, deep inside, costs 0.512; the
    // reward's own optimum a = 0 costs 0 but is out of band).
    let cost = results.iter().map(|r| r.1).sum::<f32>() / results.len() as f32;
    assert!(
        cost < 1.4 * optimal_cost(),
        "{kind:?}: mean Σa² = {cost}, optimum {}",
        optimal_cost()
    );
    agent
}

#[test]
fn td3_with_the_penalty_in_its_reward_learns_the_band() {
    assert_learns_the_band(AgentKind::Td3);
}

#[test]
fn lc_td3_learns_the_band() {
    let mut agent = assert_learns_the_band(AgentKind::LcTd3);
    // Its surrogate learned the observable where the policy acts.
    let s = [0.1f32, -0.4, 0.7, 0.2];
    let a = [0.5f32, 0.3, 0.6, 0.2];
    let pred = agent.predict_observable(&s, &a, 2).expect("a surrogate");
    for (b, p) in pred.iter().enumerate() {
        let exact = observable(&a[2 * b..2 * b + 2]);
        assert!((p - exact).abs() < 0.05, "Ô = {p}, o = {exact}");
    }
}

#[test]
fn sparse_lc_td3_learns_the_band_and_the_equation() {
    let agent = assert_learns_the_band(AgentKind::SparseLcTd3);
    let library = agent
        .library_surrogate()
        .expect("sparse agents have a library");
    let report = library
        .equation(&ExactModel::linear(INTERCEPT, &COEFS))
        .expect("an equation report");
    assert!(report.max_coef_rel_error < 0.05, "{report}");
    assert!(report.intercept_rel_error < 0.05, "{report}");
    assert!(report.spurious.is_empty(), "{report}");
    let text = library.learned_equation("E", 0.05);
    assert!(text.starts_with("E = 0.3"), "{text}");
}

#[test]
fn stlsq_fit_is_least_squares_on_the_whole_buffer() {
    let mut cfg = config(AgentKind::SparseLcTd3, 3);
    cfg.constraint.library_fit = LibraryFit::Stlsq;
    cfg.constraint.stlsq_every = 50;
    cfg.constraint.library = LibraryConfig {
        variables: Variables::Both,
        cross_terms: true,
        ..LibraryConfig::cebaf()
    };
    let mut agent = SparseLcTd3::new(&cfg.td3, &cfg.constraint, &shape(), cfg.seed).unwrap();
    // 420 steps: 121 updates, refits at updates 0, 50 and 100 (incremental folds), the last
    // on the 400 rows stored then.
    let replay = train(&mut agent, 420, 8);
    let lib = agent.surrogate().library().clone();
    let (s, a, o) = replay.stored();
    let rows = 400;
    let mut features = vec![0.0; rows * lib.len()];
    lib.evaluate(
        &s[..rows * STATE_DIM],
        &a[..rows * ACTION_DIM],
        rows,
        &mut features,
    )
    .unwrap();
    let targets: Vec<f32> = o.chunks_exact(3).take(rows).map(|r| r[1]).collect();
    let config = StlsqConfig {
        threshold: 0.05,
        ..StlsqConfig::default()
    };
    let expected = stlsq(&features, &targets, rows, lib.len(), &config).unwrap();
    let w = agent.surrogate().weights();
    for (got, want) in w.iter().zip(&expected) {
        assert!((got - want).abs() < 1e-4, "{w:?} vs {expected:?}");
    }
    // Noise-free linear data: exactly the three true terms survive, at their values.
    let report = agent
        .surrogate()
        .equation(&ExactModel::linear(INTERCEPT, &COEFS))
        .unwrap();
    assert_eq!(w.iter().filter(|x| **x != 0.0).count(), 3, "{report}");
    assert!(report.max_rel_error < 1e-3, "{report}");
}

/// Batches with random states, actions and rewards; `terminal` sets d = 1 for every row,
/// otherwise about half the rows continue.
fn random_batch(rng: &mut ChaCha8Rng, size: usize, terminal: bool) -> Batch {
    let mut v = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let obs = v(size * STATE_DIM);
    let action = v(size * ACTION_DIM);
    let reward = v(size);
    let next_obs = v(size * STATE_DIM);
    let observables: Vec<f32> = action
        .chunks_exact(ACTION_DIM)
        .flat_map(|a| [0.0, observable(a), 0.0])
        .collect();
    let done = (0..size)
        .map(|_| {
            if terminal || rng.random_bool(0.5) {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    Batch {
        size,
        obs,
        action,
        reward,
        next_obs,
        done,
        observables,
        alpha: Vec::new(),
    }
}

/// Runs the same batches through two agents, the second forced through the target
/// networks on every batch, and checks that they end bit-identical and that only the
/// second ran the target networks on the terminal batches.
fn skip_and_full_agree<A: Agent>(
    mut skipping: A,
    mut full: A,
    core: impl Fn(&mut A) -> &mut Td3Core,
    label: &str,
) {
    core(&mut full).set_skip_terminal_targets(false);
    let replay = ReplayBuffer::new(transition_shape(), 1);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    // Terminal batches, then mixed ones (the target networks and their noise enter), then
    // terminal again, then mixed: skipped draws must not shift the later noise.
    let schedule: Vec<bool> = [[true; 8].as_slice(), &[false; 6], &[true; 5], &[false; 3]].concat();
    for &terminal in &schedule {
        let batch = random_batch(&mut rng, 64, terminal);
        skipping.update(&batch, &replay).unwrap();
        full.update(&batch, &replay).unwrap();
    }
    let (a, b) = (skipping.tensors(), full.tensors());
    assert_eq!(a.len(), b.len());
    for ((name, _, x), (_, _, y)) in a.iter().zip(&b) {
        let same = x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(same, "{label}: {name} differs");
    }
    let mixed = schedule.iter().filter(|t| !**t).count() as u64;
    assert_eq!(core(&mut skipping).target_passes(), mixed, "{label}");
    assert_eq!(
        core(&mut full).target_passes(),
        schedule.len() as u64,
        "{label}"
    );
}

#[test]
fn skipping_target_networks_on_terminal_batches_changes_nothing() {
    let cfg = config(AgentKind::Td3, 21);
    let td3 = || Td3::new(&cfg.td3, &shape(), 1.0, cfg.seed).unwrap();
    skip_and_full_agree(td3(), td3(), |a| a.core_mut(), "td3");
    let lc = || LcTd3::new(&cfg.td3, &cfg.constraint, &shape(), cfg.seed).unwrap();
    skip_and_full_agree(lc(), lc(), |a| a.core_mut(), "lc-td3");
}

/// `J(a) = mean_b [Q1(s_b, a_b) + β C(Ô(s_b, a_b))]`, evaluated from its parts in f64; with
/// preference rows `alpha`, `α_b · Q1(s_b, a_b, α_b)` in place of `Q1(s_b, a_b)`.
fn objective(
    core: &mut Td3Core,
    surrogate: Option<(&mut dyn Surrogate, &BandConstraint, f32)>,
    states: &[f32],
    alpha: &[f32],
    actions: &[f32],
    rows: usize,
) -> f64 {
    let k = alpha.len() / rows;
    let mut j: f64 = if k == 0 {
        let q = core.critic_value(states, actions, rows).unwrap();
        q.iter().map(|&q| f64::from(q)).sum()
    } else {
        let input = conditioned(states, alpha, rows);
        let q = core.critic_value(&input, actions, rows).unwrap();
        q.iter()
            .zip(alpha)
            .map(|(&q, &w)| f64::from(w) * f64::from(q))
            .sum()
    };
    if let Some((surrogate, constraint, beta)) = surrogate {
        let o = surrogate.predict(states, actions, rows).unwrap();
        j += f64::from(beta)
            * o.iter()
                .map(|&o| constraint.value(f64::from(o)))
                .sum::<f64>();
    }
    j / rows as f64
}

/// `actor_objective_gradient` at `actions` against central differences of [`objective`]
/// (β = 3, step 1e-4); returns the analytic gradient.
fn check_gradient(
    core: &mut Td3Core,
    mut term: Option<(&mut dyn Surrogate, BandConstraint)>,
    states: &[f32],
    alpha: &[f32],
    actions: &[f32],
    rows: usize,
) -> Vec<f32> {
    let beta = 3.0;
    // Small enough not to cross the ReLU kinks near these inputs (1e-3 crosses one), large
    // enough for f32 round-off in J (~1e-6 at |J| ~ 10) to stay below 1e-2 of the gradient.
    let eps = 1e-4f32;
    let constraint_term = term.as_mut().map(|(s, c)| ConstraintTerm {
        beta,
        constraint: c,
        surrogate: &mut **s,
    });
    let (j, grad) = core
        .actor_objective_gradient(states, actions, alpha, rows, constraint_term)
        .unwrap();
    let grad = grad.to_vec();
    let mut j_at = |a: &[f32]| {
        let parts = term
            .as_mut()
            .map(|(s, c)| (&mut **s as &mut dyn Surrogate, &*c, beta));
        objective(core, parts, states, alpha, a, rows)
    };
    let j_direct = j_at(actions);
    assert!((f64::from(j) - j_direct).abs() < 1e-4 * (1.0 + j_direct.abs()));
    let scale = grad.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    for k in 0..actions.len() {
        let mut a = actions.to_vec();
        a[k] += eps;
        let plus = j_at(&a);
        a[k] -= 2.0 * eps;
        let minus = j_at(&a);
        let fd = -(plus - minus) / (2.0 * f64::from(eps));
        assert!(
            (f64::from(grad[k]) - fd).abs() < 1e-2 * f64::from(scale),
            "component {k}: analytic {}, finite differences {fd}",
            grad[k]
        );
    }
    grad
}

/// The loss gradient `−∂J/∂a` of `actor_objective_gradient` against central differences of
/// `J`, with and without the constraint term, for both surrogates and for bands above and
/// below the predictions (C' = −w and +w).
#[test]
fn actor_objective_gradient_matches_finite_differences() {
    let cfg = config(AgentKind::LcTd3, 2);
    let mut core = Td3Core::new(&cfg.td3, &shape(), 2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let rows = 5;
    let batch = random_batch(&mut rng, rows, true);
    let (states, actions) = (batch.obs.clone(), batch.action.clone());

    // A neural surrogate after a few fitting steps, and a library one with cross terms whose
    // weights are all non-zero (so ∂Ô/∂a depends on the action).
    let mut neural =
        NeuralSurrogate::new(STATE_DIM, ACTION_DIM, &[16, 16], 1e-2, 64, 9, 0..0).unwrap();
    let library = LibraryConfig {
        variables: Variables::Both,
        cross_terms: true,
        ..LibraryConfig::cebaf()
    };
    let mut poly = LibrarySurrogate::new(library, STATE_DIM, ACTION_DIM, 0.1).unwrap();
    for _ in 0..5 {
        let b = random_batch(&mut rng, 64, true);
        let o: Vec<f32> = b.observables.chunks_exact(3).map(|r| r[1] * r[1]).collect();
        neural.fit(&b.obs, &b.action, &o, 64).unwrap();
        poly.fit_gradient_step(&b.obs, &b.action, &o, 64).unwrap();
    }
    let surrogates: [&mut dyn Surrogate; 2] = [&mut neural, &mut poly];

    let without = check_gradient(&mut core, None, &states, &[], &actions, rows);
    for surrogate in surrogates {
        let o: Vec<f32> = surrogate.predict(&states, &actions, rows).unwrap().to_vec();
        let (lo, hi) = o.iter().fold((f64::MAX, f64::MIN), |(l, h), &x| {
            (l.min(f64::from(x)), h.max(f64::from(x)))
        });
        // Bands clear of every prediction by far more than the step moves it.
        for (lower, upper) in [(hi + 0.5, hi + 1.0), (lo - 1.0, lo - 0.5)] {
            let band = BandConstraint {
                observable: 1,
                lower,
                upper,
                weight: 5.0,
            };
            let with = check_gradient(
                &mut core,
                Some((&mut *surrogate, band)),
                &states,
                &[],
                &actions,
                rows,
            );
            // The constraint term is not negligible next to Q1's part.
            let diff = with
                .iter()
                .zip(&without)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(diff > 0.1, "constraint term too small to test: {diff}");
        }
    }
}

#[test]
fn same_seed_gives_identical_agents_and_another_seed_does_not() {
    for kind in [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let run = |seed: u64| {
            let mut agent = build(&config(kind, seed), &shape()).unwrap();
            let replay = ReplayBuffer::new(transition_shape(), 1);
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            for i in 0..12 {
                let batch = random_batch(&mut rng, 64, i % 3 == 0);
                agent.update(&batch, &replay).unwrap();
            }
            agent.tensors()
        };
        let (a, b, c) = (run(7), run(7), run(8));
        assert_eq!(a, b, "{kind:?}");
        let actor = |t: &[(String, Vec<usize>, Vec<f32>)]| t[0].2.clone();
        assert_eq!(a[0].0, "actor.layers.0.weight");
        assert_ne!(actor(&a), actor(&c), "{kind:?}: the seed must matter");
    }
}

#[test]
fn learning_rates_decay_after_every_lr_decay_every_updates() {
    let mut cfg = config(AgentKind::Td3, 1);
    cfg.td3.lr_decay = 0.5;
    cfg.td3.lr_decay_every = 3;
    let mut agent = Td3::new(&cfg.td3, &shape(), 1.0, 1).unwrap();
    let replay = ReplayBuffer::new(transition_shape(), 1);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for k in 0..8u32 {
        agent
            .update(&random_batch(&mut rng, 64, true), &replay)
            .unwrap();
        // Update k (0-based) ran at lr₀ · 0.5^⌊k/3⌋.
        let factor = 0.5f64.powi((k / 3) as i32);
        let (actor, critic) = agent.core().learning_rates();
        assert!(
            (actor - f64::from(cfg.td3.actor_lr) * factor).abs() < 1e-12,
            "update {k}"
        );
        assert!(
            (critic - f64::from(cfg.td3.critic_lr) * factor).abs() < 1e-12,
            "update {k}"
        );
    }

    // Behaviour, not bookkeeping: with decay 0 every 2 updates, updates 0 and 1 learn and
    // every later one leaves actor and critics exactly where they are, while the targets
    // still move towards them.
    cfg.td3.lr_decay = 0.0;
    cfg.td3.lr_decay_every = 2;
    let mut agent = Td3::new(&cfg.td3, &shape(), 1.0, 1).unwrap();
    let learned = |t: &[(String, Vec<usize>, Vec<f32>)], prefix: &str| -> Vec<f32> {
        t.iter()
            .filter(|(n, _, _)| n.split('.').next() == Some(prefix))
            .flat_map(|(_, _, v)| v.clone())
            .collect()
    };
    let mut snapshots = vec![agent.tensors()];
    for _ in 0..6 {
        agent
            .update(&random_batch(&mut rng, 64, true), &replay)
            .unwrap();
        snapshots.push(agent.tensors());
    }
    assert_ne!(
        learned(&snapshots[0], "critic1"),
        learned(&snapshots[1], "critic1")
    );
    assert_ne!(
        learned(&snapshots[1], "critic1"),
        learned(&snapshots[2], "critic1")
    );
    // The actor steps on updates 1, 3, 5 (policy delay 2); only the first had lr > 0.
    assert_ne!(
        learned(&snapshots[1], "actor"),
        learned(&snapshots[2], "actor")
    );
    for net in ["actor", "critic1", "critic2"] {
        assert_eq!(
            learned(&snapshots[2], net),
            learned(&snapshots[6], net),
            "{net}"
        );
    }
    assert_ne!(
        learned(&snapshots[2], "actor_target"),
        learned(&snapshots[6], "actor_target")
    );
}

#[test]
fn build_checks_shapes_and_names_every_tensor() {
    let mut bad = shape();
    bad.reward_dim = 0;
    assert!(build(&config(AgentKind::Td3, 0), &bad).is_err());
    let mut bad = shape();
    bad.constraint.observable = 3;
    assert!(build(&config(AgentKind::LcTd3, 0), &bad).is_err());

    for (kind, extra) in [
        (AgentKind::Td3, None),
        (AgentKind::LcTd3, Some("surrogate.layers.0.weight")),
        (AgentKind::SparseLcTd3, Some("library.weights")),
    ] {
        let mut agent = build(&config(kind, 0), &shape()).unwrap();
        assert_eq!(agent.kind(), kind);
        let replay = ReplayBuffer::new(transition_shape(), 1);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        agent
            .update(&random_batch(&mut rng, 64, true), &replay)
            .unwrap();
        assert_eq!(agent.updates(), 1);
        let tensors = agent.tensors();
        let names: Vec<&str> = tensors.iter().map(|(n, _, _)| n.as_str()).collect();
        for prefix in [
            "actor",
            "actor_target",
            "critic1",
            "critic2",
            "critic1_target",
            "critic2_target",
        ] {
            for layer in ["layers.0.weight", "layers.2.bias"] {
                let name = format!("{prefix}.{layer}");
                assert!(names.contains(&name.as_str()), "{kind:?}: no {name}");
            }
        }
        if let Some(extra) = extra {
            assert!(names.contains(&extra), "{kind:?}: no {extra}");
        }
        for (name, shape, values) in &tensors {
            assert_eq!(shape.iter().product::<usize>(), values.len(), "{name}");
        }
        // The actor's tensors are exactly the policy's parameters.
        let actor: Vec<f32> = tensors
            .iter()
            .filter(|(n, _, _)| n.starts_with("actor.layers"))
            .flat_map(|(_, _, v)| v.clone())
            .collect();
        assert_eq!(actor, agent.policy().params());
        // Q1 of a pair, by the critic itself and through the agent.
        let q = agent.critic_value(&[0.2, 0.1], &[0.3, -0.4], 1).unwrap();
        assert_eq!(q.len(), 1);
        assert!(agent.critic_value(&[0.2], &[0.3, -0.4], 1).is_err());
    }
}

#[test]
fn predictions_come_in_chunks_of_any_length() {
    for kind in [AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let mut agent = build(&config(kind, 4), &shape()).unwrap();
        let replay = ReplayBuffer::new(transition_shape(), 1);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..3 {
            agent
                .update(&random_batch(&mut rng, 64, true), &replay)
                .unwrap();
        }
        // 150 rows: more than one workspace (64) of them.
        let b = random_batch(&mut rng, 150, true);
        let all = agent.predict_observable(&b.obs, &b.action, 150).unwrap();
        assert_eq!(all.len(), 150);
        for r in [0, 63, 64, 149] {
            let one = agent
                .predict_observable(
                    &b.obs[r * STATE_DIM..(r + 1) * STATE_DIM],
                    &b.action[r * ACTION_DIM..(r + 1) * ACTION_DIM],
                    1,
                )
                .unwrap();
            assert!(
                (one[0] - all[r]).abs() <= 1e-6 * (1.0 + all[r].abs()),
                "{kind:?} row {r}"
            );
        }
        assert!(
            agent
                .predict_observable(&b.obs, &b.action[..3], 150)
                .is_none()
        );
    }
    let mut td3 = build(&config(AgentKind::Td3, 4), &shape()).unwrap();
    assert!(td3.predict_observable(&[0.0; 2], &[0.0; 2], 1).is_none());
}

#[test]
fn the_safety_model_an_agent_sends_predicts_what_the_agent_predicts() {
    for kind in [AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let mut agent = build(&config(kind, 5), &shape()).unwrap();
        assert!(agent.safety_model().is_none(), "{kind:?} before any fit");
        let replay = ReplayBuffer::new(transition_shape(), 1);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..20 {
            agent
                .update(&random_batch(&mut rng, 64, true), &replay)
                .unwrap();
        }
        let model = agent.safety_model().expect("fitted");
        // Sent as the actors receive it: bytes.
        let model = crate::safety::SafetyModel::from_bytes(&model.to_bytes().unwrap()).unwrap();
        let band = shape().constraint;
        assert_eq!((model.lower, model.upper), (band.lower, band.upper));
        let mut filter = crate::safety::SafetyFilter::new(model).unwrap();
        let b = random_batch(&mut rng, 16, true);
        let expected = agent.predict_observable(&b.obs, &b.action, 16).unwrap();
        let rows = b
            .obs
            .chunks_exact(STATE_DIM)
            .zip(b.action.chunks_exact(ACTION_DIM));
        for (r, ((s, a), &want)) in rows.zip(&expected).enumerate() {
            let p = filter.project(s, &mut a.to_vec()).unwrap();
            let want = f64::from(want);
            assert!(
                (p.predicted_before - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "{kind:?} row {r}: the filter's model says {}, the agent's {want}",
                p.predicted_before
            );
        }
    }
    let td3 = build(&config(AgentKind::Td3, 5), &shape()).unwrap();
    assert!(td3.safety_model().is_none());
}

/// One update at the paper's sizes (batch 256, hidden 256-256) on 8D: run with
/// `cargo test --release -p lcrl-agents update_timing -- --ignored --nocapture`.
#[test]
#[ignore]
fn update_timing() {
    let dim = 8;
    let shape = AgentShape {
        state_dim: dim,
        action_dim: dim,
        reward_dim: 1,
        observable_dim: 1,
        constraint: BandConstraint {
            observable: 0,
            lower: 0.9,
            upper: 1.2,
            weight: 5.0,
        },
    };
    let ts = TransitionShape {
        obs: dim,
        action: dim,
        reward: 1,
        observables: 1,
        alpha: 0,
    };
    let mut replay = ReplayBuffer::new(ts, 1000);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..1000 {
        let v: Vec<f32> = (0..3 * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let o = v[dim..2 * dim].iter().sum::<f32>();
        replay
            .push(&TransitionView {
                obs: &v[..dim],
                action: &v[dim..2 * dim],
                reward: &[-o * o],
                next_obs: &v[2 * dim..],
                done: 1.0,
                observables: &[o],
                alpha: &[],
            })
            .unwrap();
    }
    for kind in [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let cfg = Config::defaults(kind);
        let mut agent = build(&cfg, &shape).unwrap();
        let (mut rows, mut batch) = (Vec::new(), Batch::default());
        let n = 200;
        let mut total = std::time::Duration::ZERO;
        for _ in 0..n {
            replay
                .sample_into(256, &mut rng, &mut rows, &mut batch)
                .unwrap();
            let t = std::time::Instant::now();
            agent.update(&batch, &replay).unwrap();
            total += t.elapsed();
        }
        println!(
            "{}: {:.3} ms per update",
            kind.name(),
            total.as_secs_f64() * 1e3 / f64::from(n)
        );
    }
}

// ---------------------------------------------------------------------------------------
// Conditional multi-objective agents (issue 6).

/// Rows `[s_b, α_b]`.
fn conditioned(states: &[f32], alpha: &[f32], rows: usize) -> Vec<f32> {
    let (sd, k) = (states.len() / rows, alpha.len() / rows);
    states
        .chunks_exact(sd)
        .zip(alpha.chunks_exact(k))
        .flat_map(|(s, w)| s.iter().chain(w).copied())
        .collect()
}

/// The synthetic problem with two objectives, heat-like `(a0 − 0.5)² + a1²` and trip-like
/// `(a0 + 0.5)² + a1²` (rewards their negatives): for `α = (u, 1 − u)` the scalarised optimum
/// is `a = (u − 0.5, 0)`. `constraint` picks the band: on the constant observable 2 (never
/// active) or the usual one on `o = 0.3 + a0 + 0.5 a1`.
fn conditional_shape(constraint: BandConstraint) -> AgentShape {
    AgentShape {
        reward_dim: 2,
        constraint,
        ..shape()
    }
}

fn inactive_band() -> BandConstraint {
    BandConstraint {
        observable: 2,
        lower: 0.0,
        upper: 10.0,
        weight: 5.0,
    }
}

fn conditional_rewards(a: &[f32]) -> [f32; 2] {
    [
        -((a[0] - 0.5).powi(2) + a[1] * a[1]),
        -((a[0] + 0.5).powi(2) + a[1] * a[1]),
    ]
}

/// π(s | α) at a state.
fn act_at(agent: &dyn Agent, s: &[f32], u: f32) -> [f32; ACTION_DIM] {
    let mut a = [0.0f32; ACTION_DIM];
    let input: Vec<f32> = s.iter().copied().chain([u, 1.0 - u]).collect();
    agent.policy().act(&input, &mut a).expect("shapes match");
    a
}

/// The serial loop with a preference `α = (u, 1 − u)`, `u ~ U[0, 1]`, per (one-step)
/// episode, stored with the transition.
fn train_conditional(agent: &mut dyn Agent, steps: usize, seed: u64) {
    let shape = TransitionShape {
        reward: 2,
        alpha: 2,
        ..transition_shape()
    };
    let mut replay = ReplayBuffer::new(shape, steps);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut rows, mut batch) = (Vec::new(), Batch::default());
    let warmup = 300;
    for step in 0..steps {
        let s: Vec<f32> = (0..STATE_DIM)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let u: f32 = rng.random_range(0.0..=1.0);
        let mut a = [0.0f32; ACTION_DIM];
        if step < warmup {
            a.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
        } else {
            a = act_at(agent, &s, u);
            for x in &mut a {
                let noise: f32 = rng.sample(StandardNormal);
                *x = (*x + 0.2 * noise).clamp(-1.0, 1.0);
            }
        }
        let next: Vec<f32> = s.iter().map(|x| -x).collect();
        replay
            .push(&TransitionView {
                obs: &s,
                action: &a,
                reward: &conditional_rewards(&a),
                next_obs: &next,
                done: 1.0,
                observables: &[0.0, observable(&a), 7.0],
                alpha: &[u, 1.0 - u],
            })
            .expect("shapes match");
        if step + 1 >= warmup {
            replay
                .sample_into(64, &mut rng, &mut rows, &mut batch)
                .expect("non-empty");
            agent.update(&batch, &replay).expect("update");
        }
    }
}

#[test]
fn conditional_networks_read_alpha_and_critics_give_one_value_per_objective() {
    for kind in [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let mut agent = build(&config(kind, 0), &conditional_shape(true_band())).unwrap();
        assert_eq!(
            agent.policy().layout().input_dim(),
            STATE_DIM + 2,
            "{kind:?}"
        );
        let critic = agent
            .tensors()
            .into_iter()
            .find(|(n, _, _)| n == "critic1.layers.0.weight")
            .expect("critic1");
        assert_eq!(
            critic.1[1],
            STATE_DIM + ACTION_DIM + 2,
            "{kind:?}: [s, a, α]"
        );
        let q = agent
            .critic_value(&[0.2, 0.1, 0.3, 0.7], &[0.3, -0.4], 1)
            .unwrap();
        assert_eq!(q.len(), 2, "{kind:?}");
        // Q(s, a, α) depends on α.
        let q_other = agent
            .critic_value(&[0.2, 0.1, 0.9, 0.1], &[0.3, -0.4], 1)
            .unwrap();
        assert_ne!(q, q_other, "{kind:?}");
        assert!(agent.critic_value(&[0.2, 0.1], &[0.3, -0.4], 1).is_err());

        // Batches must carry α, one pair per row.
        let replay = ReplayBuffer::new(transition_shape(), 1);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut batch = random_batch(&mut rng, 64, true);
        batch.reward = (0..128).map(|_| rng.random_range(-1.0..0.0)).collect();
        assert!(agent.update(&batch, &replay).is_err(), "{kind:?}: no α");
        batch.alpha = (0..64)
            .flat_map(|_| {
                let u: f32 = rng.random_range(0.0..=1.0);
                [u, 1.0 - u]
            })
            .collect();
        agent.update(&batch, &replay).unwrap();
        agent.update(&batch, &replay).unwrap();
        assert_eq!(agent.updates(), 2);
    }
}

/// The gradient of `−mean α · Q1(s, a, α)` (plus the constraint term) against central
/// differences, and α changes it.
#[test]
fn conditional_actor_gradient_matches_finite_differences() {
    let cfg = config(AgentKind::LcTd3, 2);
    let mut core = Td3Core::new(&cfg.td3, &conditional_shape(true_band()), 2).unwrap();
    assert_eq!(core.alpha_dim(), 2);
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let rows = 5;
    let batch = random_batch(&mut rng, rows, true);
    let (states, actions) = (batch.obs.clone(), batch.action.clone());
    let alpha: Vec<f32> = (0..rows)
        .flat_map(|_| {
            let u: f32 = rng.random_range(0.0..=1.0);
            [u, 1.0 - u]
        })
        .collect();
    let without = check_gradient(&mut core, None, &states, &alpha, &actions, rows);

    let mut neural =
        NeuralSurrogate::new(STATE_DIM, ACTION_DIM, &[16, 16], 1e-2, 64, 9, 0..0).unwrap();
    for _ in 0..5 {
        let b = random_batch(&mut rng, 64, true);
        let o: Vec<f32> = b.observables.chunks_exact(3).map(|r| r[1] * r[1]).collect();
        neural.fit(&b.obs, &b.action, &o, 64).unwrap();
    }
    let o: Vec<f32> = neural.predict(&states, &actions, rows).unwrap().to_vec();
    let hi = o.iter().fold(f64::MIN, |h, &x| h.max(f64::from(x)));
    let band = BandConstraint {
        observable: 1,
        lower: hi + 0.5,
        upper: hi + 1.0,
        weight: 5.0,
    };
    let with = check_gradient(
        &mut core,
        Some((&mut neural, band)),
        &states,
        &alpha,
        &actions,
        rows,
    );
    assert!(with.iter().zip(&without).any(|(a, b)| (a - b).abs() > 0.1));

    // Pure heat against pure trip preference: different objectives, different gradients.
    let heat: Vec<f32> = (0..rows).flat_map(|_| [1.0, 0.0]).collect();
    let trip: Vec<f32> = (0..rows).flat_map(|_| [0.0, 1.0]).collect();
    let g_heat = check_gradient(&mut core, None, &states, &heat, &actions, rows);
    let g_trip = check_gradient(&mut core, None, &states, &trip, &actions, rows);
    assert_ne!(g_heat, g_trip);
    // A preference row of the wrong length is refused.
    assert!(
        core.actor_objective_gradient(&states, &actions, &alpha[..7], rows, None)
            .is_err()
    );
}

/// Trained on random preferences, the conditional policy follows the scalarised optimum
/// `a = (u − 0.5, 0)` across α (a policy that ignored α would miss the ends by 0.5).
#[test]
fn conditional_td3_learns_preference_dependent_actions() {
    let mut agent = build(
        &config(AgentKind::Td3, 3),
        &conditional_shape(inactive_band()),
    )
    .unwrap();
    train_conditional(agent.as_mut(), 4000, 6);
    let mut rng = ChaCha8Rng::seed_from_u64(999);
    for u in [0.0f32, 0.25, 0.5, 0.75, 1.0] {
        let mut mean_a0 = 0.0;
        for _ in 0..8 {
            let s: Vec<f32> = (0..STATE_DIM)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let a = act_at(agent.as_ref(), &s, u);
            assert!(
                (a[0] - (u - 0.5)).abs() < 0.15 && a[1].abs() < 0.1,
                "u = {u}: π = {a:?}, optimum ({}, 0)",
                u - 0.5
            );
            mean_a0 += a[0] / 8.0;
        }
        assert!(
            (mean_a0 - (u - 0.5)).abs() < 0.1,
            "u = {u}: mean a0 {mean_a0}, optimum {}",
            u - 0.5
        );
    }
}

/// With the band on `o = 0.3 + a0 + 0.5 a1`, every agent keeps every preference's action in
/// band, near the training edge `o = 0.95` where the scalarised optimum lies: the projection
/// of `(u − 0.5, 0)` onto that line, `a0 = c + (0.65 − c)/1.25`, `a1 = 0.5 (0.65 − c)/1.25`
/// with `c = u − 0.5` (so a1 falls from 0.46 at u = 0 to 0.06 at u = 1).
#[test]
fn conditional_agents_keep_every_preference_in_band() {
    for kind in [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let mut agent = build(
            &config(kind, 11),
            &conditional_shape(true_band().tightened(MARGIN)),
        )
        .unwrap();
        train_conditional(agent.as_mut(), 4000, 5);
        let mut rng = ChaCha8Rng::seed_from_u64(998);
        let mut mean_a1 = Vec::new();
        for u in [0.0f32, 0.5, 1.0] {
            let c = u - 0.5;
            let t = (BAND.0 + MARGIN - INTERCEPT) as f32 - c;
            let expected = [c + t / 1.25, 0.5 * t / 1.25];
            let mut mean = [0.0f32; 2];
            for _ in 0..8 {
                let s: Vec<f32> = (0..STATE_DIM)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                let a = act_at(agent.as_ref(), &s, u);
                let o = observable(&a);
                assert!(
                    true_band().contains(f64::from(o)),
                    "{kind:?}, u = {u}: o = {o} outside {BAND:?}"
                );
                mean[0] += a[0] / 8.0;
                mean[1] += a[1] / 8.0;
            }
            let distance = (mean[0] - expected[0]).hypot(mean[1] - expected[1]);
            assert!(
                distance < 0.15,
                "{kind:?}, u = {u}: mean π = {mean:?}, optimum {expected:?}"
            );
            mean_a1.push(mean[1]);
        }
        // The trade-off follows α: the trip-minded policy (u = 0) leans on a1 far more.
        assert!(
            mean_a1[0] - mean_a1[2] > 0.2,
            "{kind:?}: mean a1 {mean_a1:?} across u = 0, 0.5, 1"
        );
    }
}

/// κ in TD3's reward `r + κ C(o)`: training with κ on rewards r is training with κ = 1 on
/// rewards `r − (1 − κ) C(o)` (the same critic targets), and κ changes what TD3 learns.
#[test]
fn td3_penalty_weight_scales_the_penalty_in_its_reward() {
    let cfg = config(AgentKind::Td3, 3);
    let band = shape().constraint;
    let kappa = 0.25;
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let batches: Vec<Batch> = (0..6).map(|_| random_batch(&mut rng, 64, true)).collect();
    let shifted: Vec<Batch> = batches
        .iter()
        .map(|b| {
            let mut b = b.clone();
            for (r, o) in b.reward.iter_mut().zip(b.observables.chunks_exact(3)) {
                *r -= ((1.0 - kappa) * band.value(f64::from(o[1]))) as f32;
            }
            b
        })
        .collect();
    assert!(
        batches
            .iter()
            .zip(&shifted)
            .any(|(b, s)| b.reward != s.reward),
        "the batches must have configurations outside the band"
    );
    let replay = ReplayBuffer::new(transition_shape(), 1);
    let run = |kappa: f64, batches: &[Batch]| {
        let mut agent = Td3::new(&cfg.td3, &shape(), kappa, cfg.seed).unwrap();
        for b in batches {
            agent.update(b, &replay).unwrap();
        }
        agent.tensors()
    };
    let weighted = run(kappa, &batches);
    let equivalent = run(1.0, &shifted);
    let paper = run(1.0, &batches);
    let max_diff = |a: &[(String, Vec<usize>, Vec<f32>)], b: &[(String, Vec<usize>, Vec<f32>)]| {
        a.iter()
            .zip(b)
            .flat_map(|(x, y)| x.2.iter().zip(&y.2).map(|(p, q)| (p - q).abs()))
            .fold(0.0f32, f32::max)
    };
    assert!(max_diff(&weighted, &equivalent) < 1e-5);
    assert!(max_diff(&weighted, &paper) > 1e-3);
    assert!(Td3::new(&cfg.td3, &shape(), 0.0, 1).is_err());
    assert!(Td3::new(&cfg.td3, &shape(), f64::NAN, 1).is_err());
}

/// Every tensor of two agents, bit for bit (`to_bits`: −0 and NaN payloads count), naming
/// the first that differs.
fn assert_same_bits(a: &dyn Agent, b: &dyn Agent, label: &str) {
    let (x, y) = (a.tensors(), b.tensors());
    assert_eq!(x.len(), y.len(), "{label}");
    for ((name, shape, p), (other, other_shape, q)) in x.iter().zip(&y) {
        assert_eq!((name, shape), (other, other_shape), "{label}");
        let first = p
            .iter()
            .zip(q)
            .position(|(p, q)| p.to_bits() != q.to_bits());
        assert!(first.is_none(), "{label}: {name}[{first:?}] differs");
    }
}

/// `td3.threads = 2` runs the update on a pool of two threads: the critics' steps, the
/// surrogate's fit and the two parts of the actor gradient at once, the large products split
/// by rows; every agent must end, from the same seed and batches, with
/// the same bits as with one thread: networks and targets, Adam's moments, generators and
/// counters. Batches mix terminal and continuing rows (the target networks run, and their
/// two forward passes go on two threads), and the default policy delay of 2 alternates
/// updates with and without the actor's step.
#[test]
fn two_threads_per_update_give_the_same_bits_as_one() {
    let cases = [
        (AgentKind::Td3, LibraryFit::GradientDescent),
        (AgentKind::LcTd3, LibraryFit::GradientDescent),
        (AgentKind::SparseLcTd3, LibraryFit::GradientDescent),
        (AgentKind::SparseLcTd3, LibraryFit::Stlsq),
    ];
    for (kind, fit) in cases {
        let label = format!("{kind:?} {fit:?}");
        let mut cfg = config(kind, 17);
        cfg.constraint.library_fit = fit;
        cfg.constraint.stlsq_every = 3;
        // Hidden layers wide enough that their products are split over the two threads.
        cfg.td3.hidden = vec![256, 256];
        let with = |threads: usize| {
            let mut cfg = cfg.clone();
            cfg.td3.threads = threads;
            build(&cfg, &shape()).unwrap()
        };
        let (mut one, mut two) = (with(1), with(2));
        let initial = one.tensors();
        // A buffer for the STLSQ refits (which read all of it) and the batches' source.
        let mut replay = ReplayBuffer::new(transition_shape(), 512);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..512 {
            let s: Vec<f32> = (0..STATE_DIM)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let a: Vec<f32> = (0..ACTION_DIM)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            push_step(&mut replay, &s, &a, 1.0);
        }
        let split_before = lcrl_nn::split_products();
        for i in 0..12 {
            let batch = random_batch(&mut rng, 64, i % 3 == 0);
            let stats = (
                one.update(&batch, &replay).unwrap(),
                two.update(&batch, &replay).unwrap(),
            );
            assert_eq!(
                format!("{:?}", stats.0),
                format!("{:?}", stats.1),
                "{label}"
            );
        }
        assert_same_bits(one.as_ref(), two.as_ref(), &label);
        // Debug prints every f32 and f64 so that it reads back exactly (−0 included).
        let state = |a: &dyn Agent| format!("{:?}", a.save_state());
        assert_eq!(state(one.as_ref()), state(two.as_ref()), "{label}");

        // The comparison has something to find: the updates moved the networks, the twin
        // critics differ (swapping their work would show), and the second agent's parallel
        // sections went through the pool's join.
        let moved = |t: &[(String, Vec<usize>, Vec<f32>)], name: &str| {
            let i = t.iter().position(|(n, _, _)| n == name).unwrap();
            (t[i].2.clone(), initial[i].2.clone())
        };
        let tensors = one.tensors();
        for name in ["actor.layers.0.weight", "critic1.layers.0.weight"] {
            let (now, before) = moved(&tensors, name);
            assert_ne!(now, before, "{label}: {name} did not move");
        }
        let (c1, _) = moved(&tensors, "critic1.layers.1.weight");
        let (c2, _) = moved(&tensors, "critic2.layers.1.weight");
        assert_ne!(c1, c2, "{label}");
        assert_eq!(one.core().parallel_sections(), 0, "{label}");
        // Two sections per update at least: the critics, and the actor's gradient (LC
        // agents) or the target critics (continuing rows).
        assert!(two.core().parallel_sections() >= 12, "{label}");
        assert!(
            lcrl_nn::split_products() > split_before,
            "{label}: no product was split"
        );
        assert_eq!(two.core().threads(), 2);
    }
}

#[test]
fn a_thread_count_other_than_one_or_two_is_refused_naming_it() {
    for threads in [0, 3] {
        let mut cfg = config(AgentKind::Td3, 1);
        cfg.td3.threads = threads;
        let e = build(&cfg, &shape()).err().expect("refused").to_string();
        assert!(e.contains(&format!("got {threads}")), "{e}");
    }
}

/// Actions of the deterministic policy at 8 fresh states.
fn actions_at_fresh_states(agent: &dyn Agent) -> Vec<[f32; ACTION_DIM]> {
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    (0..8)
        .map(|_| {
            let s: Vec<f32> = (0..STATE_DIM)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let mut a = [0.0f32; ACTION_DIM];
            agent.policy().act(&s, &mut a).expect("shapes match");
            a
        })
        .collect()
}

#[test]
fn without_the_state_input_every_agent_ignores_the_state_and_still_learns_the_band() {
    for kind in [AgentKind::Td3, AgentKind::LcTd3, AgentKind::SparseLcTd3] {
        let mut cfg = config(kind, 11);
        cfg.td3.state_input = false;
        let mut blind = build(&cfg, &shape()).expect("agent");
        train(blind.as_mut(), 4000, 5);
        let actions = actions_at_fresh_states(blind.as_ref());
        assert!(
            actions.iter().all(|a| a == &actions[0]),
            "{kind:?}: the policy's action depends on the state: {actions:?}"
        );
        let band = true_band();
        let o = observable(&actions[0]);
        assert!(
            band.contains(f64::from(o)),
            "{kind:?}: o = {o} outside {BAND:?}"
        );
        let cost: f32 = actions[0].iter().map(|x| x * x).sum();
        assert!(
            cost < 1.4 * optimal_cost(),
            "{kind:?}: Σa² = {cost}, optimum {}",
            optimal_cost()
        );
        // The critic too: Q1 of the same actions at other states is the same.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let uniform = |rng: &mut ChaCha8Rng, n: usize| -> Vec<f32> {
            (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
        };
        let a = uniform(&mut rng, 16 * ACTION_DIM);
        let core = blind.core_mut();
        let q = core
            .critic_value(&uniform(&mut rng, 16 * STATE_DIM), &a, 16)
            .unwrap();
        let q_other = core
            .critic_value(&uniform(&mut rng, 16 * STATE_DIM), &a, 16)
            .unwrap();
        assert_eq!(q, q_other, "{kind:?}: the critic depends on the state");
        // The guard: with the state input the same training gives state-dependent actions.
        let mut seeing = build(&config(kind, 11), &shape()).expect("agent");
        train(seeing.as_mut(), 300 + 50, 5);
        let actions = actions_at_fresh_states(seeing.as_ref());
        assert!(actions.iter().any(|a| a != &actions[0]), "{kind:?}");
    }
}

#[test]
fn lc_td3s_surrogate_without_the_state_input_ignores_the_state() {
    let mut neural =
        NeuralSurrogate::new(STATE_DIM, ACTION_DIM, &[16, 16], 1e-2, 64, 9, 0..STATE_DIM).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let rows = 64;
    let uniform = |rng: &mut ChaCha8Rng, n: usize| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    };
    for _ in 0..200 {
        let (s, a) = (
            uniform(&mut rng, rows * STATE_DIM),
            uniform(&mut rng, rows * ACTION_DIM),
        );
        let o: Vec<f32> = a.chunks_exact(ACTION_DIM).map(observable).collect();
        neural.fit(&s, &a, &o, rows).unwrap();
    }
    let a = uniform(&mut rng, rows * ACTION_DIM);
    let one = neural
        .predict(&uniform(&mut rng, rows * STATE_DIM), &a, rows)
        .unwrap()
        .to_vec();
    let other = neural
        .predict(&uniform(&mut rng, rows * STATE_DIM), &a, rows)
        .unwrap()
        .to_vec();
    assert_eq!(one, other);
    let truth: Vec<f32> = a.chunks_exact(ACTION_DIM).map(observable).collect();
    let rmse = (one
        .iter()
        .zip(&truth)
        .map(|(p, t)| (p - t) * (p - t))
        .sum::<f32>()
        / rows as f32)
        .sqrt();
    assert!(
        rmse < 0.1,
        "the surrogate still learns o from the action: rmse {rmse}"
    );
}

#[test]
fn a_conditional_policy_without_the_state_input_reads_the_preference_alone() {
    let mut cfg = config(AgentKind::Td3, 3);
    cfg.td3.state_input = false;
    let mut agent = build(&cfg, &conditional_shape(inactive_band())).unwrap();
    train_conditional(agent.as_mut(), 1500, 4);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for u in [0.1f32, 0.9] {
        let at: Vec<[f32; ACTION_DIM]> = (0..8)
            .map(|_| {
                let s: Vec<f32> = (0..STATE_DIM)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                act_at(agent.as_ref(), &s, u)
            })
            .collect();
        assert!(at.iter().all(|a| a == &at[0]), "u = {u}: {at:?}");
    }
    let (low, high) = (
        act_at(agent.as_ref(), &[0.0; STATE_DIM], 0.1),
        act_at(agent.as_ref(), &[0.0; STATE_DIM], 0.9),
    );
    // The optimum's a0 is u − 0.5: −0.4 and 0.4.
    assert!(
        high[0] - low[0] > 0.4,
        "the policy ignores the preference: {low:?} {high:?}"
    );
}
