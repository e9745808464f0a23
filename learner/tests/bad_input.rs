//! Bad input to `learner train` exits with status 2 and one message naming what is wrong
//! (the key, the flag, the directory), before anything is created or allocated.

use std::path::Path;
use std::process::Output;

fn learner(cwd: &Path, args: &[&str]) -> Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
        .current_dir(cwd)
        .args(["train", "--serial"])
        .args(args)
        .output()
        .expect("learner")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs a config of `toml` (on `problem`) and expects exit 2 naming `key`, and no run
/// directory.
fn assert_refused(dir: &Path, problem: &str, toml: &str, key: &str) {
    std::fs::write(dir.join("bad.toml"), toml).expect("config");
    let out = dir.join("run");
    let o = learner(
        dir,
        &[
            "--problem",
            problem,
            "--steps",
            "600",
            "--config",
            "bad.toml",
            "--out",
            "run",
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{toml}: {}", stderr(&o));
    assert!(stderr(&o).contains(key), "{toml}: {}", stderr(&o));
    assert!(!out.exists(), "{toml}: a run directory was created");
}

#[test]
fn every_out_of_range_number_exits_2_naming_its_key() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    for (problem, toml, key) in [
        ("8d", "[constraint]\nmargin = nan\n", "constraint.margin"),
        // Wider than half the 8d band (0.8 MeV): no band left to aim for.
        (
            "8d",
            "[constraint]\nmargin = 0.5\n",
            "constraint.margin 0.5 leaves no band",
        ),
        ("8d", "[td3]\nactor_lr = -1e-3\n", "td3.actor_lr"),
        ("8d", "[td3]\ncritic_lr = inf\n", "td3.critic_lr"),
        (
            "8d",
            "[constraint]\nsurrogate_lr = 0.0\n",
            "constraint.surrogate_lr",
        ),
        ("8d", "[constraint]\nbeta = nan\n", "constraint.beta"),
        (
            "8d",
            "[td3]\nexploration_noise = -0.1\n",
            "td3.exploration_noise",
        ),
        ("8d", "[td3]\ntarget_noise = inf\n", "td3.target_noise"),
        (
            "8d",
            "[td3]\nexploration_decades = 9.0\n",
            "td3.exploration_decades",
        ),
        (
            "8d",
            "[td3]\nexploration_decades = -1.0\n",
            "td3.exploration_decades",
        ),
        ("8d", "[td3]\nlr_decay = 1.5\n", "td3.lr_decay"),
        (
            "8d",
            "[constraint]\nstlsq_threshold = nan\n",
            "constraint.stlsq_threshold",
        ),
        (
            "8d",
            "[td3]\nbatch_size = 64\nreplay_capacity = 10\n",
            "td3.replay_capacity (10) must be at least td3.batch_size (64)",
        ),
        ("pendulum", "[constraint]\ntmax = 0.0\n", "constraint.tmax"),
        ("pendulum", "[constraint]\ntmax = -2.0\n", "constraint.tmax"),
        ("pendulum", "[constraint]\ntmax = nan\n", "constraint.tmax"),
        (
            "8d",
            "[td3]\nthreads = 3\n",
            "td3.threads must be 1 or 2, got 3",
        ),
        (
            "8d",
            "[td3]\nthreads = 0\n",
            "td3.threads must be 1 or 2, got 0",
        ),
    ] {
        assert_refused(dir, problem, toml, key);
    }
}

/// Sizes that would exhaust memory or time, or that the agent would refuse only once
/// built: refused up front with exit 2, in serial and distributed mode alike, before any
/// run directory exists (distributed mode waits for no env-server first).
const RESOURCE_BOMBS: [(&str, &str); 5] = [
    (
        "[eval]\nconfigurations = 1000000000000\n",
        "eval.configurations 1000000000000",
    ),
    (
        "[td3]\nupdates_per_step = 1000000000\n",
        "td3.updates_per_step must be at most",
    ),
    (
        "[td3]\nhidden = [8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8]\n",
        "td3.hidden has 16 layers",
    ),
    (
        "[constraint.library]\ndegree = 1000\n",
        "constraint.library: library degree 1000",
    ),
    (
        "[constraint.library]\nmax_terms = 0\n",
        "constraint.library: library over 8 variables",
    ),
];

#[test]
fn resource_bombs_and_unbuildable_libraries_exit_2_in_both_modes_writing_nothing() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    for (toml, key) in RESOURCE_BOMBS {
        assert_refused(dir, "8d", toml, key);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
            .current_dir(dir)
            .args(["train", "--run-id", &format!("bomb{}", std::process::id())])
            .args(["--steps", "600", "--config", "bad.toml", "--out", "run"])
            .output()
            .expect("learner");
        assert_eq!(o.status.code(), Some(2), "{toml}: {}", stderr(&o));
        assert!(stderr(&o).contains(key), "{toml}: {}", stderr(&o));
        assert!(
            !dir.join("run").exists(),
            "{toml}: a run directory was created"
        );
    }
}

#[test]
fn a_threads_flag_other_than_1_or_2_exits_2_naming_the_value() {
    let tmp = tempfile::tempdir().expect("tempdir");
    for bad in ["3", "0", "two"] {
        let o = learner(
            tmp.path(),
            &["--steps", "600", "--threads", bad, "--out", "run"],
        );
        assert_eq!(o.status.code(), Some(2), "--threads {bad}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(
            e.contains("--threads") && e.contains(&format!("\"{bad}\"")),
            "{e}"
        );
        assert!(!tmp.path().join("run").exists());
    }
}

/// Sizes whose memory the machine does not have are refused, naming them, instead of an
/// allocation failure's abort (exit 134).
#[test]
fn a_run_larger_than_the_memory_available_exits_2_naming_its_sizes() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // About 56 TB of networks.
    assert_refused(
        tmp.path(),
        "8d",
        "[td3]\nhidden = [1000000, 1000000]\n",
        "td3.hidden [1000000, 1000000]",
    );
    assert_refused(
        tmp.path(),
        "8d",
        "[td3]\nbatch_size = 100000000000\nreplay_capacity = 100000000000\n",
        "td3.batch_size 100000000000",
    );
}

/// An `--out` that holds a run and an objective of another problem are bad input (exit 2),
/// and each message is printed once (not once more as its own cause).
#[test]
fn an_existing_out_and_a_foreign_objective_exit_2_with_one_message() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    std::fs::create_dir(dir.join("run")).expect("mkdir");
    std::fs::write(dir.join("run/metrics.csv"), "step\n").expect("metrics");
    let o = learner(dir, &["--steps", "600", "--out", "run"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(
        stderr(&o).matches("already holds a run").count(),
        1,
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("run/metrics.csv")).expect("metrics"),
        "step\n"
    );

    let o = learner(
        dir,
        &[
            "--problem",
            "pendulum",
            "--objective",
            "heat",
            "--steps",
            "10",
            "--out",
            "p",
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("objective heat does not apply to problem pendulum"),
        "{}",
        stderr(&o)
    );
    assert!(!dir.join("p").exists());
}

/// A cavity table whose model overflows (trip rate inf at the top of a cavity's range) is
/// refused at load, naming the row.
#[test]
fn a_table_whose_trip_rate_overflows_exits_2_naming_the_row() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let shipped =
        lcrl_physics::registry::load_linac(lcrl_physics::Problem::by_name("8d").expect("8d"), None)
            .expect("shipped table");
    let mut bad = shipped.clone();
    bad.cavities[2].trip = Some(lcrl_physics::cavity::TripModel {
        slope: 1000.0,
        offset: 0.0,
    });
    std::fs::write(
        tmp.path().join("t.csv"),
        lcrl_physics::table::write_table(&bad),
    )
    .expect("table");
    let o = learner(
        tmp.path(),
        &["--table", "t.csv", "--steps", "600", "--out", "run"],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // The header is line 1, so the third cavity is line 4.
    assert!(
        stderr(&o).contains("t.csv:4: column 'trip_slope': the model's trip rate is inf"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_budget_within_the_warm_up_exits_2_naming_both_and_writes_nothing() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // The default warm-up is 500 steps: a run of 500 would only ever act at random.
    for (steps, extra) in [("500", None), ("300", Some("[td3]\nwarmup = 300\n"))] {
        let mut args = vec!["--steps", steps, "--out", "run"];
        if let Some(config) = extra {
            std::fs::write(tmp.path().join("short.toml"), config).expect("config");
            args.extend(["--config", "short.toml"]);
        }
        for distributed in [false, true] {
            let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_learner"));
            command.current_dir(tmp.path()).arg("train");
            match distributed {
                // Refused before it looks for an env-server: none runs under this id.
                true => command.args(["--run-id", &format!("warm{}", std::process::id())]),
                false => command.arg("--serial"),
            };
            let o = command.args(&args).output().expect("learner");
            let e = stderr(&o);
            assert_eq!(o.status.code(), Some(2), "--steps {steps}: {e}");
            assert!(
                e.contains("td3.warmup") && e.contains("--steps") && e.contains(steps),
                "{e}"
            );
            assert!(
                !tmp.path().join("run").exists(),
                "nothing written for a refused run"
            );
        }
    }
}

/// The help names the actor ids the evaluations really use.
#[test]
fn the_help_names_the_evaluation_actor_ids_the_code_uses() {
    let help = |sub: &str| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
            .args([sub, "--help"])
            .output()
            .expect("learner --help");
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let as_power = |id: u64| format!("2^64 - {}", u64::MAX - id + 1);
    let training = as_power(lcrl_training::distributed::EVALUATION_ACTOR_ID);
    let evaluate = as_power(lcrl_training::evaluate::EVALUATE_ACTOR_ID);
    for sub in ["train", "evaluate"] {
        let text = help(sub);
        assert!(
            text.contains(&training) && text.contains(&evaluate),
            "{sub} --help should name {training} and {evaluate}:\n{text}"
        );
    }
}
