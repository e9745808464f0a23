//! `actor --policy`: a trained policy run, deterministic and without a learner, against
//! `env-server serve`. What it logs is what the checkpoint's policy asks for, the server
//! applied exactly the steps it logged, a checkpoint that does not fit the server is refused
//! with exit status 2, and a step the server's protection refuses is shown and logged.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use lcrl_nn::PolicyFile;
use lcrl_nn::policy_file::{TensorFile, write_tensors};
use lcrl_proto::{EnvClient, RunId};
use lcrl_tests::{Processes, bin, env_server, log_of, run_id, small_config};

const EPISODES: usize = 6;

/// A tiny serial 8d run (trained once per test binary); its run directory.
fn trained() -> &'static Path {
    static RUN: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, out) = RUN.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("run");
        let config = small_config(dir.path());
        let status = lcrl_tests::learner(None, 300, 4, &config, &out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .expect("learner");
        assert!(status.success(), "training the policy");
        assert!(out.join("checkpoint.safetensors").exists());
        (dir, out)
    });
    out
}

/// `actor --policy POLICY` in `run`; its exit status and stdout + stderr.
fn frozen(run: &RunId, problem: &str, policy: &Path, extra: &[&str]) -> (i32, String) {
    let out = Command::new(bin("actor"))
        .args(["--run-id", run.as_str(), "--problem", problem])
        .arg("--policy")
        .arg(policy)
        .args(["--actor-id", "3", "--timeout-s", "20"])
        .args(extra)
        .output()
        .expect("actor --policy");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

/// The env-server's steps served, as its published counters say once they are current.
fn steps_served(run: &RunId, at_least: u64) -> u64 {
    let mut client = EnvClient::connect(run, "8d", 90, Duration::from_secs(10)).expect("client");
    let status = client
        .wait_for_status(Duration::from_secs(5), |s| s.steps_served >= at_least)
        .expect("status");
    // Give a surplus the chance to show up too.
    std::thread::sleep(Duration::from_millis(200));
    let latest = client.status().expect("status").cloned();
    latest.or(status).map_or(0, |s| s.steps_served)
}

/// One CSV line's fields (a quoted field may hold commas and doubled quotes).
fn split(line: &str) -> Vec<String> {
    let (mut fields, mut field, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => fields.push(std::mem::take(&mut field)),
            (c, _) => field.push(c),
        }
    }
    fields.push(field);
    fields
}

/// The CSV log: its header and rows.
fn rows(log: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = log_of(log);
    let mut lines = text.lines();
    let header = split(lines.next().expect("a header"));
    let rows: Vec<Vec<String>> = lines.map(split).collect();
    assert!(rows.iter().all(|r| r.len() == header.len()), "{text}");
    (header, rows)
}

#[test]
fn the_frozen_policy_logs_its_own_settings_and_the_server_served_exactly_those() {
    let policy = trained();
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("fp");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    let log = dir.path().join("deploy.csv");
    let episodes = EPISODES.to_string();
    let (code, text) = frozen(
        &run,
        "8d",
        policy,
        &["--episodes", &episodes, "--log", log.to_str().unwrap()],
    );
    assert_eq!(code, 0, "{text}");
    assert!(
        text.contains(&format!("{EPISODES} episodes completed, 0 refused")),
        "{text}"
    );
    assert!(
        text.contains("mean heat") && text.contains("in band"),
        "{text}"
    );

    // Recompute every setting from the checkpoint and the observation the log holds.
    let file = PolicyFile::read(&policy.join("checkpoint.safetensors")).expect("checkpoint");
    let (header, rows) = rows(&log);
    assert_eq!(rows.len(), EPISODES, "one setting per CEBAF episode");
    let obs_dim = 8;
    let first_setting = 3 + obs_dim;
    // evaluation.csv's names: the card's inputs and outputs, the observables, the reward.
    assert_eq!(
        header[3..first_setting],
        file.card.inputs[..obs_dim],
        "{header:?}"
    );
    assert_eq!(
        header[first_setting..first_setting + 8],
        file.card.outputs[..],
        "{header:?}"
    );
    for name in ["energy", "heat", "trip", "reward", "in_band"] {
        assert!(header.iter().any(|h| h == name), "no {name} in {header:?}");
    }
    let (mut action, mut expected) = (vec![0.0f32; 8], Vec::new());
    for (k, row) in rows.iter().enumerate() {
        assert_eq!(row[0], (k + 1).to_string(), "episode");
        assert_eq!((row[1].as_str(), row[2].as_str()), ("1", "applied"));
        let input: Vec<f32> = row[3..first_setting]
            .iter()
            .map(|v| v.parse::<f64>().expect("an observation") as f32)
            .collect();
        file.act(&input, &mut action, &mut expected).expect("act");
        let logged: Vec<f64> = row[first_setting..first_setting + 8]
            .iter()
            .map(|v| v.parse().expect("a setting"))
            .collect();
        assert_eq!(logged, expected, "episode {}", k + 1);
        for (i, v) in logged.iter().enumerate() {
            assert!(
                (file.card.action_low[i]..=file.card.action_high[i]).contains(v),
                "{v} MV/m"
            );
        }
    }
    // The seeded resets give different starts, so the rows are not one setting repeated.
    assert_ne!(rows[0][3..first_setting], rows[1][3..first_setting]);
    assert_eq!(steps_served(&run, EPISODES as u64), EPISODES as u64);
    lcrl_tests::stop_env_server(&mut procs, &run);
    lcrl_tests::assert_nothing_left(&run);
}

#[test]
fn load_policy_py_reads_a_deploy_log_as_it_reads_an_evaluation() {
    let Some(python) =
        lcrl_tests::python("load_policy_py_reads_a_deploy_log_as_it_reads_an_evaluation")
    else {
        return;
    };
    let policy = trained();
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("fl");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    let log = dir.path().join("deploy.csv");
    let (code, text) = frozen(
        &run,
        "8d",
        policy,
        &["--episodes", "3", "--log", log.to_str().unwrap()],
    );
    assert_eq!(code, 0, "{text}");
    lcrl_tests::stop_env_server(&mut procs, &run);
    let settings = dir.path().join("settings.csv");
    let output = Command::new(&python)
        .arg(lcrl_tests::workspace_root().join("deploy/python/load_policy.py"))
        .arg(policy.join("checkpoint.safetensors"))
        .arg("--obs-csv")
        .arg(&log)
        .arg("--out")
        .arg(&settings)
        .output()
        .expect("python load_policy.py");
    assert!(output.status.success(), "{output:?}");
    // Every setting the actor logged, recomputed from the log's inputs by numpy alone.
    let (header, logged) = rows(&log);
    let (theirs_header, theirs) = rows(&settings);
    assert_eq!(theirs.len(), logged.len());
    for (name, column) in theirs_header.iter().zip(0..) {
        let ours = header
            .iter()
            .position(|h| h == name)
            .expect("the same column names");
        for (row, their) in logged.iter().zip(&theirs) {
            let (a, b): (f64, f64) = (row[ours].parse().unwrap(), their[column].parse().unwrap());
            assert!((a - b).abs() < 1e-5, "{name}: {a} against {b}");
        }
    }
    lcrl_tests::assert_nothing_left(&run);
}

#[test]
fn a_checkpoint_of_another_problem_table_or_none_is_refused_with_status_2() {
    let policy = trained();
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("fm");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &dir.path().join("es.log"),
    );
    // Another problem than the checkpoint's: refused before any request.
    let (code, text) = frozen(&run, "16d", policy, &[]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("problem is 8d, not --problem 16d"), "{text}");

    // The same weights with another table's hash, and with no card at all.
    let original = TensorFile::read(&policy.join("checkpoint.safetensors")).expect("read");
    let tensors: Vec<_> = original
        .names()
        .map(|n| {
            let (shape, values) = original.tensor(n).expect("tensor");
            (n.to_string(), shape.to_vec(), values.to_vec())
        })
        .collect();
    let mut meta: Vec<(String, String)> = original.metadata.clone().into_iter().collect();
    for (k, v) in &mut meta {
        if k == "table_hash" {
            *v = "0123456789abcdef".into();
        }
    }
    let other_table = dir.path().join("other-table");
    std::fs::create_dir_all(&other_table).unwrap();
    std::fs::write(
        other_table.join("checkpoint.safetensors"),
        write_tensors(&tensors, meta).expect("write"),
    )
    .unwrap();
    let (code, text) = frozen(&run, "8d", &other_table, &[]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("table_hash 0123456789abcdef"), "{text}");

    let no_card = dir.path().join("no-card");
    std::fs::create_dir_all(&no_card).unwrap();
    std::fs::write(
        no_card.join("checkpoint.safetensors"),
        write_tensors(&tensors, Vec::new()).expect("write"),
    )
    .unwrap();
    let (code, text) = frozen(&run, "8d", &no_card, &[]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("no policy card"), "{text}");

    // Nothing reached the machine.
    assert_eq!(steps_served(&run, 0), 0);
    lcrl_tests::stop_env_server(&mut procs, &run);
    lcrl_tests::assert_nothing_left(&run);
}

#[test]
fn a_step_the_protection_refuses_is_shown_logged_and_not_sent_again() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Every cavity at its highest gradient (tanh(10)), far above the energy band.
    let policy = lcrl_tests::constant_policy(trained(), 10.0, dir.path());
    let run = run_id("fr");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        env_server(&run).args(["--max-step-change", "0.05", "--energy-interlock"]),
        &dir.path().join("es.log"),
    );
    let log = dir.path().join("refused.csv");
    let (code, text) = frozen(
        &run,
        "8d",
        &policy,
        &["--episodes", "2", "--log", log.to_str().unwrap()],
    );
    assert_eq!(code, 3, "ended with refusals: {text}");
    // Each episode ramps up from the in-band operating setting until the interlock trips:
    // the step is refused (the machine is put back where it was last in band), shown with
    // the server's reason, and the next episode starts where the machine is again.
    assert_eq!(
        text.matches("REFUSED by the env-server").count(),
        2,
        "{text}"
    );
    assert!(text.contains("energy interlock"), "{text}");
    assert!(text.contains("0 episodes completed, 2 refused"), "{text}");
    let (header, rows) = rows(&log);
    let status: Vec<&str> = rows.iter().map(|r| r[2].as_str()).collect();
    let refused: Vec<usize> = (0..rows.len())
        .filter(|&i| status[i] == "refused")
        .collect();
    assert_eq!(refused.len(), 2, "{status:?}");
    assert!(
        status.iter().all(|s| *s == "ramp" || *s == "refused"),
        "{status:?}"
    );
    assert!(refused[0] > 0, "a ramp came before the trip: {status:?}");
    // Every ramp step was applied in band; the refused row carries the server's reason.
    let in_band = header.iter().position(|h| h == "in_band").expect("in_band");
    for (r, s) in rows.iter().zip(&status) {
        match *s {
            "ramp" => assert_eq!(r[in_band], "1", "{r:?}"),
            _ => assert!(r.last().unwrap().contains("interlock_tripped"), "{r:?}"),
        }
    }
    let ramps = status.iter().filter(|s| **s == "ramp").count() as u64;
    assert_eq!(steps_served(&run, ramps), ramps);
    lcrl_tests::stop_env_server(&mut procs, &run);
    lcrl_tests::assert_nothing_left(&run);
}

#[test]
fn a_policy_reaches_its_settings_on_a_protected_machine_in_ramps_never_refused() {
    let policy = trained();
    let dir = tempfile::tempdir().expect("tempdir");
    let run = run_id("fp");
    let stats = dir.path().join("stats.json");
    let mut procs = Processes::new(&run);
    procs.spawn(
        "env-server",
        env_server(&run)
            .args(["--max-step-change", "0.05", "--stats-file"])
            .arg(&stats),
        &dir.path().join("es.log"),
    );
    let log = dir.path().join("ramped.csv");
    let (code, text) = frozen(
        &run,
        "8d",
        policy,
        &["--episodes", "4", "--log", log.to_str().unwrap()],
    );
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("4 episodes completed, 0 refused"), "{text}");
    assert!(text.contains("ramp steps on the way"), "{text}");
    let (_, rows) = rows(&log);
    let applied = rows.iter().filter(|r| r[2] == "applied").count() as u64;
    let ramps = rows.iter().filter(|r| r[2] == "ramp").count() as u64;
    assert_eq!(applied, 4, "{rows:?}");
    assert!(
        ramps > 0,
        "the policy's first setting is more than one step away"
    );
    lcrl_tests::stop_env_server(&mut procs, &run);
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("JSON");
    assert_eq!(record["refused"], serde_json::json!({}), "{record}");
    assert_eq!(record["steps_applied"], applied + ramps, "{record}");
    assert!(
        record["max_step_change_applied"].as_f64().unwrap() <= 0.05,
        "{record}"
    );
    lcrl_tests::assert_nothing_left(&run);
}
