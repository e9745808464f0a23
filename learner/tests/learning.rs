//! Learning tests of issue 4, in release mode with fixed seeds: each agent on 8d (heat)
//! converges within 15,000 steps near the reference optimum; Sparse-LC-TD3 recovers the
//! exact energy equation; TD3 solves Pendulum in 20,000 steps.

use lcrl_agents::config::AgentKind;
use lcrl_training::config::TrainConfig;
use lcrl_training::run::{LogProgress, Summary};
use lcrl_training::train::train_serial;

fn run(cfg: &TrainConfig) -> (Summary, tempfile::TempDir) {
    let dir = tempfile::tempdir().expect("temp dir");
    let summary = train_serial(cfg, &dir.path().join("run"), &mut LogProgress)
        .unwrap_or_else(|e| panic!("{} on {}: {e}", cfg.agent.name(), cfg.problem));
    (summary, dir)
}

fn heat_8d(agent: AgentKind) -> (Summary, tempfile::TempDir) {
    let mut cfg = TrainConfig::defaults("8d", agent);
    cfg.steps = 15_000;
    cfg.seed = 1;
    run(&cfg)
}

fn assert_converged_near_optimum(s: &Summary) {
    let gap = s.gap_pct.expect("CEBAF runs report a gap");
    assert!(
        s.converged,
        "{}: {:.0}% of the 32 configurations in band",
        s.agent,
        100.0 * s.final_eval.in_band
    );
    assert!(
        gap < 3.0,
        "{}: mean heat {:.3} W is {gap:.2}% above the optimum",
        s.agent,
        s.final_eval.heat
    );
}

#[test]
fn td3_converges_on_8d_heat() {
    let (s, _dir) = heat_8d(AgentKind::Td3);
    assert_converged_near_optimum(&s);
}

#[test]
fn lc_td3_converges_on_8d_heat() {
    let (s, _dir) = heat_8d(AgentKind::LcTd3);
    assert_converged_near_optimum(&s);
}

#[test]
fn sparse_lc_td3_converges_on_8d_heat_and_recovers_the_energy_equation() {
    let (s, dir) = heat_8d(AgentKind::SparseLcTd3);
    assert_converged_near_optimum(&s);
    let eq = s
        .equation
        .as_ref()
        .expect("sparse agents report their equation");
    let text = std::fs::read_to_string(dir.path().join("run/equation.txt")).expect("equation.txt");
    assert!(
        eq.max_coef_rel_error < 0.05,
        "linear coefficients off by up to {:.4}\n{text}",
        eq.max_coef_rel_error
    );
    assert!(
        eq.intercept_rel_error < 0.01,
        "intercept off by {:.4}\n{text}",
        eq.intercept_rel_error
    );
    assert!(
        eq.spurious.is_empty(),
        "terms above τ outside the exact model: {:?}\n{text}",
        eq.spurious
    );
}

#[test]
fn td3_solves_pendulum() {
    let mut cfg = TrainConfig::defaults("pendulum", AgentKind::Td3);
    cfg.steps = 20_000;
    cfg.seed = 1;
    // The paper's comparison: TD3 "with no energy penalty (T_max → ∞)". With T_max = 2 no
    // policy can swing up without exceeding it: even at full torque the last climb from the
    // bottom needs 10 − 2π ≈ 3.7 J of kinetic energy there (docs/pendulum.md).
    cfg.constraint.tmax = f64::INFINITY;
    let (s, _dir) = run(&cfg);
    assert!(
        s.final_eval.reward >= -200.0,
        "mean evaluation return {:.1}",
        s.final_eval.reward
    );
}
