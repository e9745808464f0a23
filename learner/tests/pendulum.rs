//! Pendulum's library recovers the exact kinetic-energy equation
//! (`lcrl_training::pendulum::exact_kinetic_energy`): by least squares on random-action
//! transitions, and in short Sparse-LC-TD3 runs (STLSQ and the paper's gradient descent).
//! The same checks refuse the action-only library and the library that keeps `s0²`, so their
//! tolerances can fail.

use lcrl_agents::config::{AgentKind, LibraryFit};
use lcrl_agents::equation::{EquationReport, ExactModel, compare_with_model};
use lcrl_agents::library::{LibraryConfig, PolynomialLibrary};
use lcrl_agents::stlsq::{StlsqConfig, stlsq};
use lcrl_experiments::report::checkpoint::Checkpoint;
use lcrl_physics::pendulum::MAX_SPEED;
use lcrl_physics::{Env, Objective, PendulumEnv};
use lcrl_training::config::TrainConfig;
use lcrl_training::pendulum::exact_kinetic_energy;
use lcrl_training::run::LogProgress;
use lcrl_training::train::train_serial;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Random-action transitions as the warm-up stores them: observation, action in [−1, 1],
/// kinetic energy after the step, all `f32`.
struct Transitions {
    states: Vec<f32>,
    actions: Vec<f32>,
    energies: Vec<f32>,
    rows: usize,
    /// Per row: the speed was clipped to ±8 rad/s (where the polynomial is not exact).
    clipped: Vec<bool>,
}

impl Transitions {
    /// The rows off the clip.
    fn unclipped(&self) -> Transitions {
        let keep: Vec<usize> = (0..self.rows).filter(|&r| !self.clipped[r]).collect();
        Transitions {
            states: keep
                .iter()
                .flat_map(|&r| self.states[3 * r..3 * r + 3].iter().copied())
                .collect(),
            actions: keep.iter().map(|&r| self.actions[r]).collect(),
            energies: keep.iter().map(|&r| self.energies[r]).collect(),
            rows: keep.len(),
            clipped: vec![false; keep.len()],
        }
    }
}

fn random_action_episodes(episodes: usize, seed: u64) -> Transitions {
    let mut env = PendulumEnv::new(Objective::Reward, f64::INFINITY, seed).expect("pendulum");
    let spec = env.spec().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Transitions {
        states: Vec::new(),
        actions: Vec::new(),
        energies: Vec::new(),
        rows: 0,
        clipped: Vec::new(),
    };
    let mut torque = Vec::new();
    for _ in 0..episodes {
        let mut obs = env.reset(None).expect("reset");
        loop {
            let a = rng.random_range(-1.0f32..1.0);
            lcrl_physics::to_env_units(&[a], &spec.action_low, &spec.action_high, &mut torque);
            let step = env.step(&torque).expect("step");
            // The clamp returns the limit itself; a free speed hits it with probability 0.
            let [_, speed] = env.state().expect("reset");
            t.clipped.push(speed.abs() == MAX_SPEED);
            t.states.extend(obs.iter().map(|&x| x as f32));
            t.actions.push(a);
            t.energies.push(step.observables[0] as f32);
            t.rows += 1;
            obs = step.next_obs;
            if step.truncated || step.terminated {
                break;
            }
        }
    }
    t
}

fn exact() -> ExactModel {
    let spec = PendulumEnv::new(Objective::Reward, 2.0, 0)
        .expect("pendulum")
        .spec()
        .clone();
    exact_kinetic_energy(spec.action_low[0], spec.action_high[0])
}

/// The pendulum default's STLSQ threshold, as the report's τ (the f32 config value widened
/// to f64 would print as 0.004999999888).
const STLSQ_TAU: f64 = 0.005;

/// STLSQ of `library` on the transitions, at the pendulum default's threshold, compared with
/// the exact equation at that threshold.
fn stlsq_report(library: LibraryConfig, data: &Transitions) -> (EquationReport, usize) {
    let cfg = TrainConfig::defaults("pendulum", AgentKind::SparseLcTd3);
    let lib = PolynomialLibrary::new(library, 3, 1).expect("library");
    let mut features = vec![0.0; data.rows * lib.len()];
    lib.evaluate(&data.states, &data.actions, data.rows, &mut features)
        .expect("features");
    let config = StlsqConfig {
        threshold: f64::from(cfg.constraint.stlsq_threshold),
        ..StlsqConfig::default()
    };
    let w = stlsq(&features, &data.energies, data.rows, lib.len(), &config).expect("stlsq");
    let support = w.iter().filter(|x| **x != 0.0).count();
    let report = compare_with_model(&lib.term_names(), &w, &exact(), STLSQ_TAU).expect("report");
    (report, support)
}

/// Every exact coefficient within `rel` of its value, no other term above the report's τ.
fn check(report: &EquationReport, rel: f64) -> Result<(), String> {
    if report.max_rel_error > rel {
        return Err(format!(
            "{:?} off by {:.4} (allowed {rel})\n{report}",
            report.max_rel_error_term, report.max_rel_error
        ));
    }
    if !report.spurious.is_empty() {
        return Err(format!("spurious terms {:?}\n{report}", report.spurious));
    }
    Ok(())
}

#[test]
fn stlsq_on_random_action_transitions_recovers_the_kinetic_energy_equation() {
    let all = random_action_episodes(20, 3);
    let clipped = all.clipped.iter().filter(|&&c| c).count();
    let data = all.unclipped();
    let default = TrainConfig::defaults("pendulum", AgentKind::SparseLcTd3)
        .constraint
        .library;
    // Episodes that start near the top fall through the bottom at the speed limit.
    assert!(
        (1..=all.rows / 100).contains(&clipped),
        "{clipped} of {} rows clipped",
        all.rows
    );
    let (report, support) = stlsq_report(default.clone(), &data);
    check(&report, 1e-3).unwrap_or_else(|e| panic!("{e}"));
    // The six exact terms and nothing else: every other weight was zeroed.
    assert_eq!(support, 6, "{report}");
    // The few clipped rows (17 of 4,000) bias least squares by several per cent (s1² by
    // 8 %): the agents' buffers hold such rows, hence the looser check of their runs below.
    let (biased, _) = stlsq_report(default, &all);
    assert!(check(&biased, 0.02).is_err(), "{biased}");

    // The same check refuses the libraries that cannot give this answer: the CEBAF
    // (action-only) library lacks the state terms, and with s0² kept the fit is not unique
    // (the least-norm solution spreads 0.094 s1² over 1, s0² and s1²).
    let (actions_only, _) = stlsq_report(LibraryConfig::cebaf(), &data);
    assert!(check(&actions_only, 0.1).is_err(), "{actions_only}");
    let redundant = LibraryConfig {
        unit_circle: Vec::new(),
        ..LibraryConfig::pendulum()
    };
    let (redundant, _) = stlsq_report(redundant, &data);
    assert!(check(&redundant, 0.1).is_err(), "{redundant}");
}

/// A 3,000-step Sparse-LC-TD3 run on Pendulum (T_max = 2) with the default library, seed 1:
/// its final library weights, and `equation.txt`.
fn short_run(fit: LibraryFit) -> (Vec<String>, Vec<f32>, String) {
    let mut cfg = TrainConfig::defaults("pendulum", AgentKind::SparseLcTd3);
    cfg.steps = 3000;
    cfg.seed = 1;
    cfg.constraint.library_fit = fit;
    let dir = tempfile::tempdir().expect("temp dir");
    let run = dir.path().join("run");
    let summary = train_serial(&cfg, &run, &mut LogProgress)
        .unwrap_or_else(|e| panic!("sparse-lc-td3 on pendulum: {e}"));
    let text = std::fs::read_to_string(run.join("equation.txt")).expect("equation.txt");
    // The learned and the exact equation, then the term-by-term table.
    let exact_line = summary.equation.expect("an equation summary").exact;
    assert!(
        exact_line.starts_with("KE' = 0.09 s1^2 + 0.25 s1*s2"),
        "{text}"
    );
    assert!(
        text.contains("learned (terms with |w| > 0.05):\n  KE' = "),
        "{text}"
    );
    assert!(
        text.contains(&format!("exact:\n  {exact_line}\n")),
        "{text}"
    );
    let checkpoint =
        Checkpoint::read(&run.join("checkpoint.safetensors")).expect("checkpoint.safetensors");
    let (_, w) = checkpoint
        .tensor("library.weights")
        .expect("library weights");
    let names = PolynomialLibrary::new(cfg.constraint.library.clone(), 3, 1)
        .expect("library")
        .term_names();
    (names, w.to_vec(), text)
}

/// A short run's weights against the exact equation: the five terms above τ within 20 %
/// (the clipped rows in the buffer bias them by up to ~13 % at 3,000 steps), nothing else
/// above τ. a0² (0.015 J, below τ) is left out: neither fit pins it down this early (Adam's
/// steps are ~lr = 0.01; STLSQ on the biased rows thresholds it away).
fn check_run(names: &[String], w: &[f32]) -> Result<(), String> {
    let mut model = exact();
    model.terms.retain(|(n, _)| n != "a0^2");
    let report = compare_with_model(names, w, &model, 0.05).map_err(|e| e.to_string())?;
    check(&report, 0.2)
}

#[test]
fn sparse_lc_td3_learns_the_kinetic_energy_equation_on_pendulum() {
    for fit in [LibraryFit::Stlsq, LibraryFit::GradientDescent] {
        let (names, w, text) = short_run(fit);
        check_run(&names, &w).unwrap_or_else(|e| panic!("{fit:?}: {e}\n{text}"));
    }
}
