//! Logs written anywhere but a terminal are plain text: a run's `train.log` (a sweep sends
//! each trial's standard error there) and a CI log hold no ANSI colour codes.

#[test]
fn a_training_log_sent_to_a_file_has_no_colour_codes() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("small.toml"),
        "[td3]\nwarmup = 50\nbatch_size = 32\nhidden = [32, 32]\n\n[eval]\nevery = 100\nconfigurations = 4\n",
    )
    .expect("config");
    let log = std::fs::File::create(dir.path().join("train.log")).expect("log file");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_learner"))
        .current_dir(dir.path())
        .args(["train", "--serial", "--problem", "8d", "--steps", "200"])
        .args(["--config", "small.toml", "--out", "run"])
        .stderr(log)
        .status()
        .expect("learner");
    assert!(status.success(), "learner train failed");
    let text = std::fs::read_to_string(dir.path().join("train.log")).expect("log");
    assert!(text.contains("INFO"), "no log lines:\n{text}");
    assert!(
        !text.contains('\u{1b}'),
        "ANSI escape codes in a log file:\n{text}"
    );
}
