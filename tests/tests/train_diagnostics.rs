//! Training diagnostics of a serial run: `train.csv` has a row every `log.train_every`
//! updates with the losses, mean Q, rates, σ, episode return, updates/s and replay size, and
//! the TensorBoard event files under `tensorboard/` hold the same scalars at the same steps
//! (read back by TensorBoard's own reader) with the evaluations of `metrics.csv`;
//! `--no-tensorboard` writes none; a resumed run's files hold each point once.
//! Distributed mode's `train.csv` is checked against the serial one in `distributed.rs`
//! (lockstep), and resumed rows against an uninterrupted run's in
//! `learner/tests/resume.rs`.
//!
//! The TensorBoard reader runs in `target/tensorboard-venv`, made by
//! `deploy/python/setup_tensorboard_venv.sh` (pip, from PyPI); if that fails the check
//! fails under CI (`$CI` set) and otherwise prints a SKIP line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use lcrl_agents::config::AgentKind;
use lcrl_tests::{SMALL_CONFIG, bin, tensorboard_python};
use lcrl_training::config::TrainConfig;
use lcrl_training::metrics::Evaluation;
use lcrl_training::run::Progress;
use lcrl_training::train::{SerialOptions, train_serial_with};

const STEPS: u64 = 1500;
/// SMALL_CONFIG's warm-up: updates start at this step, one per step.
const WARMUP: u64 = 100;
const EVERY: u64 = 50;

const COLUMNS: [&str; 14] = [
    "step",
    "updates",
    "critic1_loss",
    "critic2_loss",
    "actor_loss",
    "q_mean",
    "surrogate_loss",
    "actor_lr",
    "critic_lr",
    "surrogate_lr",
    "explore_sigma",
    "episode_return",
    "updates_per_s",
    "replay_size",
];

/// Each column of `train.csv` but step and updates, with the TensorBoard tag it goes to.
const TAGS: [(&str, &str); 12] = [
    ("critic1_loss", "loss/critic1"),
    ("critic2_loss", "loss/critic2"),
    ("actor_loss", "loss/actor"),
    ("q_mean", "q/mean"),
    ("surrogate_loss", "loss/surrogate"),
    ("actor_lr", "lr/actor"),
    ("critic_lr", "lr/critic"),
    ("surrogate_lr", "lr/surrogate"),
    ("explore_sigma", "explore/sigma"),
    ("episode_return", "episode/return"),
    ("updates_per_s", "perf/updates_per_s"),
    ("replay_size", "replay/size"),
];

/// `learner train --serial` of `agent` on 8d with SMALL_CONFIG and `log.train_every`
/// [`EVERY`]; its run directory.
fn train(dir: &Path, agent: &str, extra: &[&str]) -> PathBuf {
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        format!("{SMALL_CONFIG}\n[log]\ntrain_every = {EVERY}\n"),
    )
    .expect("config");
    let out = dir.join("run");
    let o = Command::new(bin("learner"))
        .args(["train", "--serial", "--problem", "8d", "--agent", agent])
        .args(["--steps", &STEPS.to_string(), "--seed", "5"])
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .args(extra)
        .output()
        .expect("learner");
    assert!(
        o.status.success(),
        "learner: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// A CSV file's header and rows, each row by column name (`None`: an empty field).
type Rows = Vec<BTreeMap<String, Option<f64>>>;

fn read_csv(path: &Path) -> (Vec<String>, Rows) {
    let text = std::fs::read_to_string(path).expect("csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(|x| {
                    (!x.is_empty()).then(|| x.parse::<f64>().unwrap_or_else(|_| panic!("{x}")))
                }))
                .collect()
        })
        .collect();
    (header, rows)
}

fn close(a: f64, b: f64, rel: f64, abs: f64) -> bool {
    (a - b).abs() <= abs + rel * b.abs()
}

/// Checks the rows' schedule and values; `surrogate`: the agent has a surrogate (rate 0.01).
fn check_rows(rows: &Rows, surrogate: bool) {
    let expected = (STEPS - WARMUP + 1) / EVERY;
    assert_eq!(rows.len() as u64, expected, "one row per {EVERY} updates");
    let mut last_size = 0.0;
    for (i, row) in rows.iter().enumerate() {
        let get = |c: &str| row[c];
        let value = |c: &str| get(c).unwrap_or_else(|| panic!("row {i}: no {c}"));
        let updates = value("updates");
        let step = value("step");
        assert_eq!(updates, (i as u64 + 1) as f64 * EVERY as f64, "row {i}");
        assert_eq!(step, updates + WARMUP as f64 - 1.0, "row {i}");
        // Nothing is evicted (capacity above the run's steps): one transition per step.
        let size = value("replay_size");
        assert_eq!(size, step, "row {i}");
        assert!(size > last_size, "row {i}: the replay buffer grows");
        last_size = size;
        for c in ["critic1_loss", "critic2_loss", "actor_loss", "q_mean"] {
            assert!(value(c).is_finite(), "row {i}: {c}");
        }
        assert!(value("critic1_loss") >= 0.0 && value("critic2_loss") >= 0.0);
        assert!(value("episode_return").is_finite(), "row {i}");
        assert!(value("updates_per_s") > 0.0, "row {i}");
        // The toolkit's schedules: ×0.95 every 1,000 updates (rates) and actions (σ).
        let decay = |n: f64| 0.95f64.powi((n / 1000.0).floor() as i32);
        assert!(
            close(value("actor_lr"), 3e-4 * decay(updates - 1.0), 1e-6, 0.0),
            "row {i}: actor_lr {}",
            value("actor_lr")
        );
        assert!(close(value("critic_lr"), value("actor_lr"), 1e-6, 0.0));
        assert!(
            close(value("explore_sigma"), 0.01 * decay(step), 1e-6, 0.0),
            "row {i}: explore_sigma {}",
            value("explore_sigma")
        );
        if surrogate {
            assert!(value("surrogate_loss").is_finite(), "row {i}");
            assert!(close(value("surrogate_lr"), 0.01, 1e-6, 0.0), "row {i}");
        } else {
            assert_eq!(get("surrogate_loss"), None, "row {i}: TD3 has no surrogate");
            assert_eq!(get("surrogate_lr"), None, "row {i}");
        }
    }
    // Learning happens: the critics fit better at the end than at the first row.
    let c = |row: &BTreeMap<String, Option<f64>>| row["critic1_loss"].expect("loss");
    assert!(c(&rows[rows.len() - 1]) < c(&rows[0]));
}

/// TensorBoard's scalars of `dir`, by tag: (step, value) pairs, as its reader gives them.
fn tensorboard_scalars(python: &Path, dir: &Path) -> BTreeMap<String, Vec<(u64, f64)>> {
    const READ: &str = "\
import json, sys
from tensorboard.backend.event_processing import event_accumulator as ea
acc = ea.EventAccumulator(sys.argv[1], size_guidance={ea.SCALARS: 0})
acc.Reload()
print(json.dumps({t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()['scalars']}))
";
    read_with(python, READ, &[dir.as_os_str()], "the event files' scalars")
}

/// Runs the TensorBoard reader `script` on `args` and parses the JSON it prints.
fn read_with<T: serde::de::DeserializeOwned>(
    python: &Path,
    script: &str,
    args: &[&std::ffi::OsStr],
    what: &str,
) -> T {
    let o = Command::new(python)
        .args(["-c", script])
        .args(args)
        .output()
        .expect("python");
    assert!(
        o.status.success(),
        "reading {what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("the reader's JSON")
}

#[test]
fn a_serial_run_logs_train_csv_and_tensorboard_events_with_the_same_scalars() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = train(tmp.path(), "sparse-lc-td3", &[]);
    let (header, rows) = read_csv(&out.join("train.csv"));
    assert_eq!(header, COLUMNS);
    check_rows(&rows, true);

    let events: Vec<_> = std::fs::read_dir(out.join("tensorboard"))
        .expect("tensorboard/")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(events.len(), 1, "{events:?}");
    assert!(
        events[0].starts_with("events.out.tfevents."),
        "{}",
        events[0]
    );

    let Some(python) = tensorboard_python("tensorboard_events") else {
        return;
    };
    let tb = tensorboard_scalars(&python, &out.join("tensorboard"));
    assert_same_scalars(&tb, &out);
    // The configuration, as TensorBoard's text panel reads it: config.toml, at step 0.
    let (step, plugin, text) = tensorboard_text(&python, &out.join("tensorboard"), "config");
    assert_eq!((step, plugin.as_str()), (0, "text"));
    let config = std::fs::read_to_string(out.join("config.toml")).expect("config.toml");
    let shown: Vec<&str> = text
        .lines()
        .map(|l| l.strip_prefix("    ").unwrap_or(l))
        .collect();
    assert_eq!(shown, config.lines().collect::<Vec<_>>());
}

/// The first text summary of `tag` in `dir`, as TensorBoard's reader gives it: its step,
/// the plugin its metadata names, and the text.
fn tensorboard_text(python: &Path, dir: &Path, tag: &str) -> (u64, String, String) {
    const READ: &str = "\
import json, sys
from tensorboard.backend.event_processing import event_accumulator as ea
from tensorboard.util import tensor_util
acc = ea.EventAccumulator(sys.argv[1], size_guidance={ea.TENSORS: 0})
acc.Reload()
e = acc.Tensors(sys.argv[2])[0]
text = tensor_util.make_ndarray(e.tensor_proto).item().decode()
plugin = acc.SummaryMetadata(sys.argv[2]).plugin_data.plugin_name
print(json.dumps([e.step, plugin, text]))
";
    read_with(
        python,
        READ,
        &[dir.as_os_str(), tag.as_ref()],
        "the text summary",
    )
}

/// The event files hold `train.csv`'s columns and `metrics.csv`'s evaluations, each point
/// once, at the rows' steps.
fn assert_same_scalars(tb: &BTreeMap<String, Vec<(u64, f64)>>, out: &Path) {
    let (_, rows) = read_csv(&out.join("train.csv"));
    for (column, tag) in TAGS {
        let points = tb.get(tag).unwrap_or_else(|| panic!("no tag {tag}"));
        let expected: Vec<(u64, f64)> = rows
            .iter()
            .filter_map(|r| r[column].map(|v| (r["step"].expect("step") as u64, v)))
            .collect();
        assert_eq!(points.len(), expected.len(), "{tag}: points");
        for (&(step, got), &(want_step, want)) in points.iter().zip(&expected) {
            assert_eq!(step, want_step, "{tag}");
            // f32 in the event file.
            assert!(
                close(got, want, 1e-6, 0.0),
                "{tag} at {step}: {got} against {want}"
            );
        }
    }
    // The evaluations, at metrics.csv's steps (written there with 6 decimals; the
    // surrogate's error with 5 significant digits).
    let (_, metrics) = read_csv(&out.join("metrics.csv"));
    assert_eq!(metrics.len() as u64, STEPS / 500);
    for (column, rel, abs) in [
        ("reward", 1e-6, 1e-6),
        ("heat", 1e-6, 1e-6),
        ("trip", 1e-6, 1e-6),
        ("energy", 1e-6, 1e-6),
        ("in_band", 1e-6, 1e-6),
        ("surrogate_error", 1e-4, 0.0),
    ] {
        let tag = format!("eval/{column}");
        let points = tb.get(&tag).unwrap_or_else(|| panic!("no tag {tag}"));
        assert_eq!(points.len(), metrics.len(), "{tag}");
        for (&(step, got), row) in points.iter().zip(&metrics) {
            let want = row[column].expect("value");
            assert_eq!(step as f64, row["step"].expect("step"), "{tag}");
            assert!(
                close(got, want, rel, abs),
                "{tag} at {step}: {got} against {want}"
            );
        }
    }
}

/// Stops the "process" at one evaluation, as a kill would (what is on disk stays).
struct CrashAt(Option<u64>);

impl Progress for CrashAt {
    fn on_eval(&mut self, eval: &Evaluation, _total: u64) {
        if Some(eval.step) == self.0 {
            panic!("simulated crash at step {}", eval.step);
        }
    }
}

#[test]
fn a_resumed_run_appends_and_tensorboard_drops_the_dead_runs_later_points() {
    let mut cfg = TrainConfig::defaults("8d", AgentKind::SparseLcTd3);
    cfg.steps = STEPS;
    cfg.seed = 5;
    cfg.td3.warmup = WARMUP;
    cfg.td3.batch_size = 64;
    cfg.td3.hidden = vec![64, 64];
    cfg.eval.every = 500;
    cfg.eval.configurations = 10;
    cfg.log.train_every = EVERY;
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = tmp.path().join("run");
    let options = |resume| SerialOptions {
        checkpoint_every: 400,
        resume,
    };
    // Checkpoint at update 800 (step 899); the crash at the evaluation of step 1000, after
    // rows at steps 949 and 999 and that evaluation were logged.
    let crashed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_serial_with(&cfg, &out, &mut CrashAt(Some(1000)), &options(false))
    }));
    assert!(crashed.is_err(), "the first run must die at step 1000");
    let (_, before) = read_csv(&out.join("train.csv"));
    assert_eq!(before.last().and_then(|r| r["step"]), Some(999.0));
    train_serial_with(&cfg, &out, &mut CrashAt(None), &options(true)).expect("resume");

    let (header, rows) = read_csv(&out.join("train.csv"));
    assert_eq!(header, COLUMNS);
    // Every row once, in order (the rows after the checkpoint were cut, then written again).
    check_rows(&rows, true);
    let Some(python) = tensorboard_python("tensorboard_resume") else {
        return;
    };
    let tb = tensorboard_scalars(&python, &out.join("tensorboard"));
    assert_same_scalars(&tb, &out);
}

#[test]
fn no_tensorboard_writes_train_csv_alone_and_td3_has_no_surrogate_columns() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = train(tmp.path(), "td3", &["--no-tensorboard"]);
    assert!(
        !out.join("tensorboard").exists(),
        "--no-tensorboard wrote tensorboard/"
    );
    let config = std::fs::read_to_string(out.join("config.toml")).expect("config.toml");
    assert!(config.contains("tensorboard = false"), "{config}");
    let (header, rows) = read_csv(&out.join("train.csv"));
    assert_eq!(header, COLUMNS);
    check_rows(&rows, false);
}
