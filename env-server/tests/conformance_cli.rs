//! The conformance kit, run as a user runs it (`env-server conformance`), against the
//! simulator served by `env-server serve`: it must pass with every protection feature on,
//! and it must fail, with a non-zero exit, when there is nothing conforming to talk to.

mod common;

use std::process::{Command, Output};

use common::{BIN, EXAMPLE_BIN, Run, Server, TIMEOUT};

fn conformance(args: &[&str]) -> Output {
    // The kit bounds each of its waits with --timeout-ms; `timeout` guards the whole.
    Command::new("timeout")
        .args(["120", BIN, "conformance"])
        .args(args)
        .output()
        .expect("running env-server conformance")
}

fn checklist(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

#[test]
fn the_simulator_passes_with_every_protection_on() {
    let run = Run::new("conf");
    let protection = [
        "--watchdog-ms",
        "150",
        "--max-step-change",
        "0.5",
        // Fast enough that the kit's waits for the rate stay under the watchdog's silence.
        "--max-change-per-s",
        "5",
        "--energy-interlock=0.5",
    ];
    let _cebaf = Server::start(&run, "8d", &protection);
    let _pendulum = Server::start(&run, "pendulum", &protection);
    // Both are up (their specs are out) before the kit looks for them.
    drop((_cebaf.connect(1), _pendulum.connect(1)));
    // No --problem: the kit discovers both servers of the run and checks each.
    let out = conformance(&[
        "--run-id",
        run.as_str(),
        "--timeout-ms",
        &TIMEOUT.as_millis().to_string(),
    ]);
    let text = checklist(&out);
    assert!(out.status.success(), "{text}");
    assert_eq!(text.matches("0 failed").count(), 2, "{text}");
    assert!(!text.contains("[FAIL]"), "{text}");
    for check in [
        "[PASS] watchdog",
        "[PASS] change limit",
        "[PASS] rate limit",
        "[PASS] actor id in use",
        "[PASS] concurrent actors",
        "[PASS] version mismatch",
    ] {
        assert_eq!(
            text.matches(check).count(),
            2,
            "{check} for both problems:\n{text}"
        );
    }
    // Resets leave a setting and the energy can leave the band only on CEBAF.
    for check in ["[PASS] reset change limit", "[PASS] energy interlock"] {
        assert!(text.contains(check), "{check} for 8d:\n{text}");
    }
}

#[test]
fn the_simulator_passes_for_the_north_linac_without_options() {
    let run = Run::new("conf-north");
    let _server = Server::start(&run, "north-linac", &[]);
    let out = conformance(&["--run-id", run.as_str(), "--problem", "north-linac"]);
    let text = checklist(&out);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("[SKIP] watchdog") && text.contains("[SKIP] change limit"),
        "{text}"
    );
}

#[test]
fn no_server_means_failure_and_a_non_zero_exit() {
    let run = Run::new("conf-none");
    let out = conformance(&[
        "--run-id",
        run.as_str(),
        "--problem",
        "8d",
        "--timeout-ms",
        "300",
    ]);
    let text = checklist(&out);
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("[FAIL] handshake"), "{text}");
    let out = conformance(&["--run-id", run.as_str(), "--timeout-ms", "300"]);
    assert!(!out.status.success());
    assert!(
        checklist(&out).contains("no env-server found"),
        "{}",
        checklist(&out)
    );
}

#[test]
fn the_template_server_written_against_proto_alone_passes_and_exits_cleanly() {
    let run = Run::new("toy");
    let mut toy = Server::spawn(EXAMPLE_BIN, &["--run-id", run.as_str()], &run, "toy");
    let out = conformance(&["--run-id", run.as_str(), "--problem", "toy"]);
    let text = checklist(&out);
    assert!(
        out.status.success(),
        "{text}\nserver log:\n{}",
        toy.log_text()
    );
    assert!(text.contains("0 failed"), "{text}");
    let status = toy.terminate();
    assert!(status.success(), "{status:?}: {}", toy.log_text());
    assert!(
        run.leftover_files().is_empty(),
        "{:?}",
        run.leftover_files()
    );
}
