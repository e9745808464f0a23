//! No file of a run can be read or changed by another user: a process of uid 65534
//! (`nobody`, through `setpriv`) tries to open every iceoryx2 file of a running run and
//! every file of its run directory, for reading and for writing, and to create a file in
//! each of their directories. Needs root (to become `nobody`), which CI is.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;

use lcrl_tests::{
    Processes, actor, env_server, learner, run_id, small_config, wait_for_first_evaluation,
};

/// Every file and directory under `dir`, `dir` included.
fn tree(dir: &Path) -> Vec<PathBuf> {
    let mut found = vec![dir.to_path_buf()];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let path = entry.path();
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                stack.push(path.clone());
            }
            found.push(path);
        }
    }
    found
}

/// What `nobody` could do to `paths`: one line per success, `R <path>` (opened for reading),
/// `W <path>` (opened for writing) or `C <dir>` (created a file in it). A path removed
/// meanwhile fails every attempt, which is what the run's own files must do anyway.
fn what_nobody_can_do(paths: &[PathBuf]) -> Vec<String> {
    // `>>` on a file opens it for appending without changing it; on a directory it fails,
    // so directories are tried by creating an entry in them instead.
    const PROBE: &str = r#"for f; do
  (exec 3<"$f") 2>/dev/null && echo "R $f"
  if [ -d "$f" ]; then
    (: >"$f/.nobody-was-here") 2>/dev/null && echo "C $f"
  else
    (exec 3>>"$f") 2>/dev/null && echo "W $f"
  fi
done"#;
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"])
        .args(["sh", "-c", PROBE, "sh"])
        .args(paths)
        .current_dir("/")
        .output()
        .expect("setpriv (util-linux) runs");
    assert!(
        out.status.success(),
        "the probe as nobody failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_string)
        .collect()
}

/// Whether this test can become another user; without CI, a non-root developer skips it.
fn running_as_root() -> bool {
    let euid = std::fs::metadata("/proc/self").map(|m| m.uid()).ok();
    if euid == Some(0) {
        return true;
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must run the owner-only test as root (uid {euid:?})"
    );
    eprintln!("skipped: becoming uid 65534 needs root (CI runs this test as root)");
    false
}

#[test]
fn nobody_can_open_or_change_any_file_of_a_running_run() {
    if !running_as_root() {
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // The test's own directory is open to all (tempfile makes it 0700, which would hide the
    // run directory whatever its mode), so what is checked is the learner's own modes.
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755))
        .expect("chmod the test directory");
    let logs = tempfile::tempdir().expect("log dir");
    let config = small_config(logs.path());
    let run = run_id("oo");
    let mut procs = Processes::new(&run);
    let out = dir.path().join("run");
    procs.spawn(
        "env-server",
        &mut env_server(&run),
        &logs.path().join("es.log"),
    );
    procs.spawn(
        "learner",
        // Far more steps than the test waits for: the run is alive while it is probed.
        &mut learner(Some(&run), 1_000_000, 1, &config, &out),
        &logs.path().join("learner.log"),
    );
    procs.spawn("actor", &mut actor(&run, 0), &logs.path().join("actor.log"));
    wait_for_first_evaluation(&out);

    // The probe can see what it should: a file the test leaves open to all.
    let control = dir.path().join("control.txt");
    std::fs::write(&control, "open to all").expect("control file");
    std::fs::set_permissions(&control, std::fs::Permissions::from_mode(0o666))
        .expect("chmod the control file");

    let mut paths: Vec<PathBuf> = std::fs::read_dir(lcrl_proto::run::SHM_DIR)
        .expect("/dev/shm")
        .flatten()
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(&run.file_prefix())
        })
        .map(|e| e.path())
        .collect();
    assert!(
        paths
            .iter()
            .any(|p| p.to_string_lossy().ends_with("global_mgmt")),
        "the run's node counter is not in /dev/shm: {paths:?}"
    );
    let root = tree(&run.root_dir());
    assert!(root.len() > 1, "nothing under {}", run.root_dir().display());
    paths.extend(root);
    let run_dir = tree(&out);
    assert!(
        run_dir.iter().any(|p| p.ends_with("metrics.csv")),
        "{run_dir:?}"
    );
    paths.extend(run_dir);
    paths.push(control.clone());

    let allowed = what_nobody_can_do(&paths);
    let control_text = control.display().to_string();
    assert!(
        allowed.contains(&format!("R {control_text}"))
            && allowed.contains(&format!("W {control_text}")),
        "the probe cannot see even an open file: {allowed:?}"
    );
    let leaks: Vec<&String> = allowed
        .iter()
        .filter(|line| !line.ends_with(&control_text))
        .collect();
    assert!(
        leaks.is_empty(),
        "nobody (uid 65534) can open or change {} of the run's {} files and directories: {leaks:#?}",
        leaks.len(),
        paths.len() - 1
    );
    assert!(procs.running("learner"), "the run ended before the probe");
    // Processes' drop kills the run's processes and releases the run.
}
