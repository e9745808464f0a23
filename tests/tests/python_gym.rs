//! The Python package of the CEBAF simulators (`deploy/python/lcrl_gym`): its wheel is built
//! with maturin and installed into a venv of its own, then its tests run with that venv's
//! Python against this build's `env-server`:
//!
//! - the same resets and actions give bit-identical observations, observables, constraint
//!   and rewards through the package and through `env-server step`, on every problem and
//!   objective, single and vectorised;
//! - `gymnasium.utils.env_checker.check_env` passes for every registered id, and the vector
//!   env agrees with Gymnasium's own `SyncVectorEnv`;
//! - the reference optimum is `env-server optimum`'s bit for bit, and the exact energy
//!   equation gives every step's energy.
//!
//! The venv is `target/gym-venv`, made (or brought up to date) by
//! `deploy/python/lcrl_gym/setup_venv.sh` (pip, from PyPI; the wheel from this checkout). If
//! that fails the tests fail under CI (`$CI` set) and otherwise print a SKIP line and pass.

use std::path::Path;
use std::process::Command;

use lcrl_tests::{bin, gym_python as python, workspace_root};

/// Run one module of `deploy/python/lcrl_gym/tests` with unittest; panic with its output if
/// any of its tests fails or is skipped.
fn unittest(python: &Path, module: &str) {
    let tests = workspace_root().join("deploy/python/lcrl_gym/tests");
    let out = Command::new("timeout")
        .arg("300")
        .arg(python)
        .args(["-m", "unittest", "-v", module])
        .current_dir(&tests)
        .env("PYTHONPATH", &tests)
        .env("LCRL_ENV_SERVER", bin("env-server"))
        .output()
        .expect("running the venv's python");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{module} failed:\n{text}");
    // A test that skipped itself checked nothing.
    assert!(!text.contains("skipped"), "{module} skipped tests:\n{text}");
    assert!(text.contains("\nOK"), "{module}: no OK line:\n{text}");
}

#[test]
fn package_steps_bit_identically_to_env_server_step() {
    if let Some(python) = python("package_steps_bit_identically_to_env_server_step") {
        unittest(&python, "test_against_env_server");
    }
}

#[test]
fn every_id_passes_gymnasiums_env_checker() {
    if let Some(python) = python("every_id_passes_gymnasiums_env_checker") {
        unittest(&python, "test_gymnasium");
    }
}

#[test]
fn optimum_and_energy_equation_are_lcrls() {
    if let Some(python) = python("optimum_and_energy_equation_are_lcrls") {
        unittest(&python, "test_yardsticks");
    }
}
