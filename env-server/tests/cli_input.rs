//! Command-line input of `env-server`: each subcommand's `--help` lists the problems it
//! accepts, and only those; numbers out of range exit 2 naming the flag.

fn help(subcommand: &str) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_env-server"))
        .args([subcommand, "--help"])
        .output()
        .expect("env-server");
    assert!(o.status.success(), "{subcommand} --help");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn help_lists_only_the_problems_a_subcommand_accepts() {
    // optimum and table need a cavity table: CEBAF problems only.
    for subcommand in ["optimum", "table"] {
        let text = help(subcommand);
        assert!(text.contains("8d, 16d, 32d or north-linac"), "{text}");
        assert!(!text.contains("pendulum"), "{subcommand} --help: {text}");
        let refused = std::process::Command::new(env!("CARGO_BIN_EXE_env-server"))
            .args([subcommand, "--problem", "pendulum"])
            .output()
            .expect("env-server");
        assert_eq!(
            refused.status.code(),
            Some(2),
            "{subcommand} --problem pendulum"
        );
    }
    // step serves Pendulum too.
    assert!(help("step").contains("pendulum"));
}

/// `env-server serve --problem 8d --run-id ID EXTRA…` must exit 2 at once with `says` on
/// stderr; were it accepted, the server would run until stopped (it is stopped after 5 s).
fn serve_refuses(run_id: &str, extra: &[&str], says: &str) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_env-server"))
        .args(["serve", "--problem", "8d", "--run-id", run_id])
        .args(extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("env-server");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while child.try_wait().expect("try_wait").is_none() {
        if std::time::Instant::now() > deadline {
            // SIGTERM, so that it removes the run's shared memory.
            let _ = std::process::Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
            let _ = child.wait();
            panic!("{extra:?} was accepted: the server kept serving");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let o = child.wait_with_output().expect("output");
    assert_eq!(o.status.code(), Some(2), "{extra:?}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(says), "{extra:?}: {err}");
}

/// `serve --max-actors 0` would serve no actor at all.
#[test]
fn serve_refuses_max_actors_0_naming_the_flag() {
    serve_refuses("maxact0", &["--max-actors", "0"], "--max-actors");
}

/// Protection that is advertised but does nothing is refused: a tolerance that clamps any
/// action into range, an interlock margin past every energy the machine reaches.
#[test]
fn serve_refuses_protection_that_would_do_nothing() {
    serve_refuses(
        "tol308",
        &["--action-tolerance", "1e308"],
        "none refused as out of range",
    );
    serve_refuses("ilk308", &["--energy-interlock=1e308"], "could never trip");
}
