//! The tests' own process bookkeeping: a test that ends (or fails) with a script still running
//! leaves nothing behind, because [`Processes`] stops it with SIGTERM, which lets the script
//! stop what it started, before SIGKILL.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use lcrl_tests::{Processes, alive, run_id, wait_until};

#[test]
fn a_script_left_running_stops_its_children_when_the_test_ends() {
    let dir = tempfile::tempdir().expect("tempdir");
    let pid_file = dir.path().join("grandchild.pid");
    // Like run_local.sh: a script whose TERM trap stops the process it started.
    let script = format!(
        "sleep 600 & child=$!; echo $child > {}; trap 'kill $child; exit 0' TERM; wait",
        pid_file.display()
    );
    let run = run_id("sup");
    let grandchild = {
        let mut procs = Processes::new(&run);
        procs.spawn(
            "script",
            Command::new("bash").args(["-c", &script]),
            &dir.path().join("script.log"),
        );
        wait_until("the script's child pid", Duration::from_secs(10), || {
            read_pid(&pid_file).is_some()
        });
        let grandchild = read_pid(&pid_file).expect("pid");
        assert!(alive(grandchild), "the script's child runs");
        grandchild
        // `procs` is dropped here with the script still running, as after a failed assert.
    };
    wait_until(
        "the script's child to stop after the test's end",
        Duration::from_secs(5),
        || !alive(grandchild),
    );
}

fn read_pid(path: &Path) -> Option<u32> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}
