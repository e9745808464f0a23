//! Learning tests of the larger linacs with the shipped per-problem defaults, in release mode
//! with seed 1: each run converges (32/32 configurations in band) within a short budget and
//! ends within a few per cent of the reference optimum. With the toolkit's settings (8d's:
//! penalty weight 1 and β 20, decaying exploration and learning rates) each of these fails:
//! docs/tuning.md has those runs. The LC agents on 16d were near the optimum before too, so
//! only TD3 is tested there. The 32d TD3 and north-linac tests also fail with the defaults
//! before `td3.state_input = false` (the thresholds' comments give both figures).

use lcrl_agents::config::AgentKind;
use lcrl_training::config::TrainConfig;
use lcrl_training::run::{LogProgress, Summary};
use lcrl_training::train::train_serial;

/// Trains `agent` on `problem` (heat) with the defaults, for `steps` steps, seed 1.
fn heat_run(problem: &str, agent: AgentKind, steps: u64) -> Summary {
    let mut cfg = TrainConfig::defaults(problem, agent);
    cfg.steps = steps;
    cfg.seed = 1;
    let dir = tempfile::tempdir().expect("temp dir");
    train_serial(&cfg, &dir.path().join("run"), &mut LogProgress)
        .unwrap_or_else(|e| panic!("{} on {problem}: {e}", agent.name()))
}

fn assert_converged_within(s: &Summary, max_gap_pct: f64) {
    let gap = s.gap_pct.expect("CEBAF runs report a gap");
    assert!(
        s.converged,
        "{} on {}: {:.0}% of the 32 configurations in band",
        s.agent,
        s.problem,
        100.0 * s.final_eval.in_band
    );
    assert!(
        gap < max_gap_pct,
        "{} on {}: mean heat {:.2} W is {gap:.2}% above the optimum (allowed {max_gap_pct}%)",
        s.agent,
        s.problem,
        s.final_eval.heat
    );
}

#[test]
fn td3_converges_near_the_optimum_on_16d() {
    assert_converged_within(&heat_run("16d", AgentKind::Td3, 14_000), 3.5);
}

/// Without the state input (`td3.state_input = false`, 32d TD3's default) seed 1 is at
/// 5.5 % after 15,000 steps; with it, at 10.8 %.
#[test]
fn td3_converges_near_the_optimum_on_32d() {
    assert_converged_within(&heat_run("32d", AgentKind::Td3, 15_000), 8.0);
}

#[test]
fn lc_td3_converges_near_the_optimum_on_32d() {
    assert_converged_within(&heat_run("32d", AgentKind::LcTd3, 15_000), 5.0);
}

#[test]
fn sparse_lc_td3_converges_near_the_optimum_on_32d() {
    assert_converged_within(&heat_run("32d", AgentKind::SparseLcTd3, 15_000), 4.0);
}

/// The north linac's defaults (no state input, actor learning rate 1e-3): 8.3 % above the
/// optimum after 10,000 steps, seed 1, where the defaults before them were at 17.2 %.
#[test]
fn sparse_lc_td3_converges_near_the_optimum_on_the_north_linac() {
    assert_converged_within(
        &heat_run("north-linac", AgentKind::SparseLcTd3, 10_000),
        12.0,
    );
}
