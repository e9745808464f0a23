//! `learner evaluate`: a run's policy scored again without training gives the run's final
//! evaluation (summary.json), on the model and on a running env-server alike; a pareto
//! run gives one row per preference and its NH; what is not a run, or not this policy's
//! table, is refused with exit status 2 naming it; and `deploy/python/load_policy.py`
//! (numpy only) computes from the checkpoint the settings evaluation.csv lists.
//!
//! The Python test's interpreter is `$LCRL_PYTHON`, else `target/python-venv/bin/python`,
//! made by `deploy/python/setup_venv.sh` (pip, from PyPI). If that fails the test fails
//! under CI (`$CI` set) and otherwise prints a SKIP line and passes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use lcrl_proto::{EnvClient, RunId};
use lcrl_tests::{
    Processes, assert_nothing_left, bin, env_server, learner, python, run_id, small_config,
    stop_env_server, workspace_root,
};
use serde_json::Value;

/// Steps of the tiny runs: past the warm-up, a second or so.
const STEPS: u64 = 300;

/// Evaluation configurations of `SMALL_CONFIG`.
const CONFIGURATIONS: usize = 10;

/// A tiny serial Sparse-LC-TD3 run on 8d in `dir/name`; its directory.
fn tiny_run(dir: &Path, name: &str, seed: u64) -> PathBuf {
    let out = dir.join(name);
    let status = learner(None, STEPS, seed, &small_config(dir), &out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("serial learner");
    assert!(status.success(), "training {name}");
    out
}

/// `learner evaluate ARGS…`: its output.
fn evaluate(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(bin("learner"))
        .arg("evaluate")
        .args(args)
        .output()
        .expect("learner evaluate")
}

fn os(s: &str) -> &std::ffi::OsStr {
    s.as_ref()
}

/// Exit status 2 with `needle` in stderr.
fn refused(output: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains(needle), "{needle:?} not in: {stderr}");
}

fn succeeded(output: &Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(output.status.success(), "{text}");
    text
}

fn json(path: &Path) -> Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).expect("valid JSON")
}

fn num(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} is not a number in {v}"))
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-9 * b.abs().max(1e-12),
        "{what}: {a} against {b}"
    );
}

/// evaluation.csv's header and rows.
fn csv_rows(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut reader = csv::Reader::from_path(path).expect("evaluation.csv");
    let header = reader
        .headers()
        .expect("header")
        .iter()
        .map(String::from)
        .collect();
    let rows = reader
        .records()
        .map(|r| r.expect("row").iter().map(String::from).collect())
        .collect();
    (header, rows)
}

fn column(header: &[String], rows: &[Vec<String>], name: &str) -> Vec<f64> {
    let i = header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    rows.iter()
        .map(|r| r[i].parse().expect("a number"))
        .collect()
}

/// The evaluation.json keys a run's final evaluation must reproduce, checked against its
/// summary.json.
fn assert_reproduces_summary(eval: &Value, summary: &Value) {
    let last = &summary["final_eval"];
    for key in ["heat", "trip", "energy", "reward", "in_band"] {
        close(num(eval, key), num(last, key), key);
    }
    for key in ["gap_pct", "gap_heat_pct", "gap_trip_pct"] {
        close(num(eval, key), num(summary, key), key);
    }
    assert_eq!(eval["converged"], summary["converged"]);
    assert_eq!(eval["optimum"], summary["optimum"]);
    assert_eq!(eval["seed"], summary["seed"]);
}

#[test]
fn a_runs_policy_scored_again_gives_its_final_evaluation_and_bad_run_dirs_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = tiny_run(dir.path(), "run", 4);
    let output = evaluate(&[run.as_os_str()]);
    let text = succeeded(&output);
    assert!(text.contains("mean heat"), "{text}");
    let out = run.join("evaluation");
    let eval = json(&out.join("evaluation.json"));
    let summary = json(&run.join("summary.json"));
    assert_reproduces_summary(&eval, &summary);
    assert_eq!(eval["configurations"], CONFIGURATIONS);
    assert_eq!(eval["evaluated_on"], "model");
    assert_eq!(eval["policy_from"], "card");
    assert_eq!(eval["step"], STEPS);

    // One row per configuration, reset with eval.seed + k; their mean is the summary's.
    let (header, rows) = csv_rows(&out.join("evaluation.csv"));
    assert_eq!(rows.len(), CONFIGURATIONS);
    let seeds = column(&header, &rows, "seed");
    let first = num(&eval, "eval_seed");
    assert!(
        seeds
            .iter()
            .enumerate()
            .all(|(k, &s)| s == first + k as f64)
    );
    let heat = column(&header, &rows, "heat");
    let mean = heat.iter().sum::<f64>() / heat.len() as f64;
    assert!((mean - num(&eval, "heat")).abs() < 1e-9 * mean, "{mean}");
    let in_band = column(&header, &rows, "in_band");
    assert!(in_band.iter().all(|&x| x == 0.0 || x == 1.0));
    let fraction = in_band.iter().sum::<f64>() / in_band.len() as f64;
    assert_eq!(fraction, num(&eval, "in_band"));
    // The settings are in MV/m, inside each cavity's range as the checkpoint's card says.
    assert!(header.iter().any(|h| h == "1L10-1"), "{header:?}");
    let setting = column(&header, &rows, "1L10-1");
    assert!(
        setting.iter().all(|&g| (0.0..=30.0).contains(&g)),
        "{setting:?}"
    );

    // Another seed and count: other states, as many rows, to another directory.
    let other = dir.path().join("other");
    succeeded(&evaluate(&[
        run.as_os_str(),
        os("--configurations"),
        os("4"),
        os("--seed"),
        os("7"),
        os("--out"),
        other.as_os_str(),
    ]));
    let (_, rows4) = csv_rows(&other.join("evaluation.csv"));
    assert_eq!(rows4.len(), 4);
    let e4 = json(&other.join("evaluation.json"));
    assert_eq!(
        (e4["eval_seed"].as_u64(), e4["configurations"].as_u64()),
        (Some(7), Some(4))
    );
    assert_ne!(num(&e4, "heat"), num(&eval, "heat"));

    // The shipped table given as a file is the checkpoint's table; an edited one is not.
    let table = dir.path().join("8d.csv");
    let shipped = Command::new(bin("env-server"))
        .args(["table", "--problem", "8d"])
        .output()
        .expect("env-server table");
    assert!(shipped.status.success());
    std::fs::write(&table, &shipped.stdout).expect("table");
    let same = dir.path().join("same-table");
    succeeded(&evaluate(&[
        run.as_os_str(),
        os("--table"),
        table.as_os_str(),
        os("--out"),
        same.as_os_str(),
    ]));
    close(
        num(&json(&same.join("evaluation.json")), "heat"),
        num(&eval, "heat"),
        "heat on the same table",
    );
    let text = String::from_utf8(shipped.stdout).expect("UTF-8");
    let edited = text.replacen(",960,", ",961,", 1);
    assert_ne!(edited, text, "the 8d table changed: edit another value");
    let edited_table = dir.path().join("edited.csv");
    std::fs::write(&edited_table, edited).expect("table");
    refused(
        &evaluate(&[run.as_os_str(), os("--table"), edited_table.as_os_str()]),
        "differs from the checkpoint's table hash",
    );

    // Not a run: no such directory, no config.toml, no checkpoint.
    refused(
        &evaluate(&[dir.path().join("nowhere").as_os_str()]),
        "no such directory",
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).expect("dir");
    refused(&evaluate(&[empty.as_os_str()]), "no config.toml");
    let bare = dir.path().join("bare");
    std::fs::create_dir(&bare).expect("dir");
    std::fs::copy(run.join("config.toml"), bare.join("config.toml")).expect("copy");
    refused(&evaluate(&[bare.as_os_str()]), "no checkpoint.safetensors");
    refused(
        &evaluate(&[run.as_os_str(), os("--on"), os("env-server")]),
        "--run-id",
    );
    // Another run's checkpoint: here, a configuration edited to another objective.
    let foreign = dir.path().join("foreign");
    std::fs::create_dir(&foreign).expect("dir");
    let config = std::fs::read_to_string(run.join("config.toml")).expect("config");
    let edited = config.replacen("objective = \"heat\"", "objective = \"trip\"", 1);
    assert_ne!(edited, config, "config.toml's objective line changed");
    std::fs::write(foreign.join("config.toml"), edited).expect("config");
    std::fs::copy(
        run.join("checkpoint.safetensors"),
        foreign.join("checkpoint.safetensors"),
    )
    .expect("copy");
    refused(
        &evaluate(&[foreign.as_os_str()]),
        "a policy of objective heat, but the run's config.toml says trip",
    );

    // A checkpoint without a policy card (as lcrl wrote before cards): the configuration's
    // layout, the same numbers.
    let bytes = std::fs::read(run.join("checkpoint.safetensors")).expect("checkpoint");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let plain = safetensors::serialize(st.tensors(), None).expect("serialise");
    std::fs::write(bare.join("checkpoint.safetensors"), plain).expect("write");
    succeeded(&evaluate(&[bare.as_os_str()]));
    let old = json(&bare.join("evaluation/evaluation.json"));
    assert_eq!(old["policy_from"], "config");
    close(num(&old, "heat"), num(&eval, "heat"), "heat without a card");
}

#[test]
fn on_a_running_env_server_the_numbers_are_the_models() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = tiny_run(dir.path(), "run", 6);
    let on_model = dir.path().join("model");
    succeeded(&evaluate(&[
        run.as_os_str(),
        os("--out"),
        on_model.as_os_str(),
    ]));

    let id = run_id("evc");
    let mut procs = Processes::new(&id);
    procs.spawn(
        "env-server",
        &mut env_server(&id),
        &dir.path().join("es.log"),
    );
    let served = dir.path().join("served");
    let text = succeeded(&evaluate(&[
        run.as_os_str(),
        os("--on"),
        os("env-server"),
        os("--run-id"),
        os(id.as_str()),
        os("--out"),
        served.as_os_str(),
    ]));
    assert!(text.contains("evaluated on env-server"), "{text}");
    // Every row bit for bit.
    let read = |d: &Path| std::fs::read_to_string(d.join("evaluation.csv")).expect("csv");
    assert_eq!(read(&served), read(&on_model));
    let (mut a, mut b) = (
        json(&served.join("evaluation.json")),
        json(&on_model.join("evaluation.json")),
    );
    assert_eq!(a["evaluated_on"], "env-server");
    assert_eq!(a["run_id"], id.as_str());
    for v in [&mut a, &mut b] {
        let o = v.as_object_mut().expect("object");
        o.remove("evaluated_on");
        o.remove("run_id");
    }
    assert_eq!(a, b);
    assert_reproduces_summary(&a, &json(&run.join("summary.json")));
    // The server stepped the evaluation's configurations, and nothing else.
    let mut client = EnvClient::connect(&id, "8d", 7_000, Duration::from_secs(10)).expect("client");
    let status = client
        .wait_for_status(Duration::from_secs(10), |s| {
            s.steps_served >= CONFIGURATIONS as u64
        })
        .expect("status")
        .expect("the server counted the evaluation's steps");
    assert_eq!(status.steps_served, CONFIGURATIONS as u64);
    drop(client);
    stop_env_server(&mut procs, &id);
    assert_nothing_left(&id);
}

#[test]
fn no_env_server_is_a_failure_not_bad_input() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = tiny_run(dir.path(), "run", 2);
    let id: RunId = run_id("evn");
    let output = evaluate(&[
        run.as_os_str(),
        os("--on"),
        os("env-server"),
        os("--run-id"),
        os(id.as_str()),
        os("--timeout-s"),
        os("1"),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(id.as_str()), "{stderr}");
    let _ = id.release();
    assert_nothing_left(&id);
}

#[test]
fn a_pareto_run_gives_one_row_per_preference_and_its_nh() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("pareto.toml");
    let text = format!(
        "{}preferences = 7\noptimum_front_points = 20\n",
        lcrl_tests::SMALL_CONFIG
    );
    std::fs::write(&config, text).expect("config");
    let run = dir.path().join("run");
    let status = Command::new(bin("learner"))
        .args(["train", "--serial", "--problem", "8d", "--agent", "td3"])
        .args([
            "--objective",
            "pareto",
            "--steps",
            &STEPS.to_string(),
            "--seed",
            "3",
        ])
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&run)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("learner");
    assert!(status.success());

    // The run's own preferences: its final NH.
    succeeded(&evaluate(&[run.as_os_str()]));
    let eval = json(&run.join("evaluation/evaluation.json"));
    let summary = json(&run.join("summary.json"));
    close(num(&eval, "nh"), num(&summary, "nh"), "nh");
    close(
        num(&eval, "optimum_nh"),
        num(&summary, "optimum_nh"),
        "optimum_nh",
    );
    close(
        num(&eval, "heat"),
        num(&summary["final_eval"], "heat"),
        "heat",
    );
    assert_eq!(eval["configurations"], 7);

    // K preferences: K rows, α = (u, 1 − u) evenly spaced, the NH of their in-band front.
    let out = dir.path().join("five");
    succeeded(&evaluate(&[
        run.as_os_str(),
        os("--preferences"),
        os("5"),
        os("--out"),
        out.as_os_str(),
    ]));
    let (header, rows) = csv_rows(&out.join("evaluation.csv"));
    assert_eq!(rows.len(), 5);
    let alpha = column(&header, &rows, "alpha.heat");
    let expected = [0.0, 0.25, 0.5, 0.75, 1.0];
    assert_eq!(alpha, expected);
    let trip_weight = column(&header, &rows, "alpha.trip");
    assert!(alpha.iter().zip(&trip_weight).all(|(a, b)| a + b == 1.0));
    let five = json(&out.join("evaluation.json"));
    assert_eq!(five["configurations"], 5);
    let nh = num(&five, "nh");
    assert!((0.0..=100.0).contains(&nh), "NH {nh}");
    // NH is zero exactly when no row is in band.
    let in_band = column(&header, &rows, "in_band");
    assert_eq!(
        nh > 0.0,
        in_band.contains(&1.0),
        "NH {nh}, in band {in_band:?}"
    );
}

#[test]
fn load_policy_py_gives_the_settings_of_evaluation_csv() {
    let Some(python) = python("load_policy_py_gives_the_settings_of_evaluation_csv") else {
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let run = tiny_run(dir.path(), "run", 5);
    succeeded(&evaluate(&[run.as_os_str()]));
    let csv_path = run.join("evaluation/evaluation.csv");
    let settings = dir.path().join("settings.csv");
    let output = Command::new(&python)
        .arg(workspace_root().join("deploy/python/load_policy.py"))
        .arg(run.join("checkpoint.safetensors"))
        .arg("--obs-csv")
        .arg(&csv_path)
        .arg("--out")
        .arg(&settings)
        .output()
        .expect("python load_policy.py");
    succeeded(&output);

    let (header, rows) = csv_rows(&csv_path);
    let (theirs_header, theirs) = csv_rows(&settings);
    assert_eq!(theirs.len(), rows.len());
    // index, then one column per cavity: the checkpoint's outputs.
    assert_eq!(theirs_header[0], "index");
    assert_eq!(theirs_header.len(), 9, "{theirs_header:?}");
    for cavity in &theirs_header[1..] {
        let ours = column(&header, &rows, cavity);
        let python = column(&theirs_header, &theirs, cavity);
        for (k, (a, b)) in ours.iter().zip(&python).enumerate() {
            // Absolute, in MV/m: float32 round-off of the forward pass is ~1e-6 of it.
            assert!(
                (a - b).abs() < 1e-5,
                "row {k}, {cavity}: {a} MV/m against {b}"
            );
        }
    }
    assert_eq!(
        column(&theirs_header, &theirs, "index"),
        column(&header, &rows, "index")
    );

    // A CSV without the policy's input columns: exit 2, naming the first missing.
    let wrong = dir.path().join("wrong.csv");
    std::fs::write(&wrong, "index,x\n0,1\n").expect("csv");
    let output = Command::new(&python)
        .arg(workspace_root().join("deploy/python/load_policy.py"))
        .arg(run.join("checkpoint.safetensors"))
        .arg("--obs-csv")
        .arg(&wrong)
        .output()
        .expect("python load_policy.py");
    refused(&output, "1L10-1 gradient");

    // A checkpoint without a policy card: exit 2, saying so.
    let bytes = std::fs::read(run.join("checkpoint.safetensors")).expect("checkpoint");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let plain = dir.path().join("plain.safetensors");
    std::fs::write(
        &plain,
        safetensors::serialize(st.tensors(), None).expect("serialise"),
    )
    .expect("write");
    let output = Command::new(&python)
        .arg(workspace_root().join("deploy/python/load_policy.py"))
        .arg(&plain)
        .arg("--obs-csv")
        .arg(&csv_path)
        .output()
        .expect("python load_policy.py");
    refused(&output, "no policy card");
}
