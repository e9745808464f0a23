//! `learner sweep --slurm` on a real Slurm: a one-node cluster (munged, slurmctld, slurmd of
//! Debian's `slurm-wlm`) started by the test on 127.0.0.1, the script submitted with `sbatch`,
//! every array task completed, `learner summarize` gathering every trial; a resubmitted task
//! skips its finished trial and an index past the script's table fails with the script's
//! message. Everything the test starts is stopped by PID, on failure too.
//!
//! The packages are installed (`apt-get install --no-install-recommends slurm-wlm munge`, as
//! root) when `sbatch` is missing. Where they cannot be installed or the cluster does not come
//! up, the test fails under CI (`$CI` set) and otherwise prints a SKIP line and passes.

use std::io::Write as _;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use lcrl_experiments::report::summary::SweepSummary;
use lcrl_tests::{alive, bin, log_of, small_config};

const TEST: &str = "a_sweep_runs_as_a_slurm_array_job_on_a_one_node_cluster";

/// The Slurm binaries the test runs; all of them come with the two packages.
const BINARIES: &[&str] = &[
    "sbatch",
    "squeue",
    "sinfo",
    "scontrol",
    "scancel",
    "slurmctld",
    "slurmd",
    "munged",
    "mungekey",
];

/// The node's name in the test's slurm.conf (slurmd is told it with `-N`).
const NODE: &str = "lcrlnode";

/// The environment variable every daemon and job of the test's cluster carries: its value is
/// the cluster's own directory, so the processes this test started (down to the trials
/// slurmstepd runs) can be told from anyone else's.
const MARKER: &str = "LCRL_SLURM_TEST";

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn both(o: &Output) -> String {
    format!("{}{}", text(&o.stdout), text(&o.stderr))
}

/// Under CI a missing Slurm is a failure; elsewhere the test passes after a SKIP line.
fn skip(why: &str) {
    assert!(std::env::var_os("CI").is_none(), "{TEST}: {why}");
    // Straight to stderr, past the test harness's capture, so the skip is seen.
    let _ = writeln!(std::io::stderr(), "SKIP {TEST}: {why}");
}

/// `name` on PATH, or in the system directories (a root shell without /usr/sbin on PATH still
/// finds the daemons).
fn find(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/usr/bin", "/sbin", "/bin"].map(PathBuf::from))
        .map(|dir| dir.join(name))
        .find(|p| p.is_file())
}

/// A Slurm or munge program (checked by [`install_slurm`]).
fn tool(name: &str) -> Command {
    Command::new(find(name).unwrap_or_else(|| PathBuf::from(name)))
}

/// While it lives, Debian packages do not start their services on installation (the standard
/// `policy-rc.d` answer 101): munge's would otherwise start a system-wide munged that outlives
/// the test. Created only where the system has no policy of its own, and removed again.
struct NoServiceStarts(Option<PathBuf>);

impl NoServiceStarts {
    fn new() -> Self {
        let path = PathBuf::from("/usr/sbin/policy-rc.d");
        if path.exists() {
            return Self(None);
        }
        let made = std::fs::write(&path, "#!/bin/sh\nexit 101\n").is_ok() && {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).is_ok()
        };
        Self(made.then_some(path))
    }
}

impl Drop for NoServiceStarts {
    fn drop(&mut self) {
        if let Some(path) = &self.0 {
            let _ = std::fs::remove_file(path);
        }
    }
}

fn apt_get(args: &[&str]) -> Result<(), String> {
    let o = Command::new("timeout")
        .arg("300")
        .arg("apt-get")
        // Another apt on the machine holds the lock for a while at most.
        .args(["-o", "DPkg::Lock::Timeout=120"])
        .args(args)
        .env("DEBIAN_FRONTEND", "noninteractive")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("running apt-get: {e}"))?;
    if o.status.success() {
        Ok(())
    } else {
        let out = both(&o);
        let tail: Vec<&str> = out.lines().rev().take(15).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        Err(format!(
            "apt-get {} failed ({}):\n{}",
            args.join(" "),
            o.status,
            tail.join("\n")
        ))
    }
}

/// Slurm and munge from Debian's packages, unless `sbatch` is there already.
fn install_slurm() -> Result<(), String> {
    if find("sbatch").is_none() {
        let _policy = NoServiceStarts::new();
        let install = [
            "install",
            "-y",
            "--no-install-recommends",
            "slurm-wlm",
            "munge",
        ];
        // A clean image has no package lists: fetch them once and try again.
        if apt_get(&install).is_err() {
            apt_get(&["update"])?;
            apt_get(&install)?;
        }
    }
    match BINARIES.iter().find(|b| find(b).is_none()) {
        Some(missing) => Err(format!("{missing} is not on PATH")),
        None => Ok(()),
    }
}

/// Two distinct free TCP ports on 127.0.0.1 (free when asked; the daemons bind them moments
/// later).
fn free_ports() -> Result<[u16; 2], String> {
    let bind =
        || TcpListener::bind("127.0.0.1:0").map_err(|e| format!("a free port on 127.0.0.1: {e}"));
    // Both held at once, so they differ.
    let (a, b) = (bind()?, bind()?);
    let port = |l: &TcpListener| l.local_addr().map(|a| a.port()).map_err(|e| e.to_string());
    Ok([port(&a)?, port(&b)?])
}

/// `/proc/PID/environ` holds `needle`.
fn environ_holds(pid: u32, needle: &[u8]) -> bool {
    std::fs::read(format!("/proc/{pid}/environ"))
        .map(|env| env.split(|&b| b == 0).any(|var| var == needle))
        .unwrap_or(false)
}

fn signal(pid: u32, sig: &str) {
    let _ = Command::new("kill")
        .args([sig, &pid.to_string()])
        .stderr(Stdio::null())
        .status();
}

/// A one-node cluster in a temporary directory: config, munge key and socket, state and
/// spool directories, logs. Dropping it cancels its jobs and stops its daemons by PID.
struct Cluster {
    /// munged, slurmctld, slurmd, in the order they were started; each with its log.
    daemons: Vec<(&'static str, Child, PathBuf)>,
    jobs: Vec<String>,
    conf: PathBuf,
    stopped: bool,
    /// Last, so that the daemons are gone before their directory is removed.
    dir: tempfile::TempDir,
}

impl Cluster {
    fn start() -> Result<Self, String> {
        // munged wants every directory above its socket searchable by all (0755), and its
        // key readable by the daemon's user alone.
        let dir = tempfile::Builder::new()
            .prefix("lcrl-slurm-")
            .tempdir()
            .map_err(|e| format!("tempdir: {e}"))?;
        let root = dir.path().to_path_buf();
        let mut cluster = Self {
            daemons: Vec::new(),
            jobs: Vec::new(),
            conf: root.join("slurm.conf"),
            stopped: false,
            dir,
        };
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o755))
                .map_err(|e| format!("{}: {e}", root.display()))?;
        }
        for sub in ["munge", "state", "spool", "log"] {
            std::fs::create_dir(root.join(sub)).map_err(|e| format!("{sub}: {e}"))?;
        }
        let munge = root.join("munge");
        let key = munge.join("munge.key");
        let socket = munge.join("munge.socket");
        let o = tool("mungekey")
            .arg("--create")
            .arg(format!("--keyfile={}", key.display()))
            .output()
            .map_err(|e| format!("mungekey: {e}"))?;
        if !o.status.success() {
            return Err(format!("mungekey failed: {}", both(&o)));
        }
        let mut munged = tool("munged");
        munged
            .arg("--foreground")
            .arg(format!("--socket={}", socket.display()))
            .arg(format!("--key-file={}", key.display()))
            .arg(format!("--pid-file={}", munge.join("munged.pid").display()))
            .arg(format!(
                "--seed-file={}",
                munge.join("munged.seed").display()
            ))
            .arg(format!("--log-file={}", munge.join("munged.log").display()));
        cluster.spawn("munged", munged)?;
        cluster.wait("munged's socket", Duration::from_secs(20), |_| {
            socket.exists()
        })?;

        std::fs::write(&cluster.conf, slurm_conf(&root, &socket)?)
            .map_err(|e| format!("slurm.conf: {e}"))?;
        let mut ctld = tool("slurmctld");
        ctld.arg("-D").arg("-f").arg(&cluster.conf);
        cluster.spawn("slurmctld", ctld)?;
        let mut slurmd = tool("slurmd");
        slurmd.args(["-D", "-N", NODE, "-f"]).arg(&cluster.conf);
        cluster.spawn("slurmd", slurmd)?;
        cluster.wait("the node idle in sinfo", Duration::from_secs(60), |c| {
            c.command("sinfo")
                .args(["-h", "-N", "-o", "%N %t"])
                .output()
                .is_ok_and(|o| text(&o.stdout).trim() == format!("{NODE} idle"))
        })?;
        Ok(cluster)
    }

    /// `program` of this cluster: its slurm.conf, and the marker its processes carry.
    fn command(&self, program: &str) -> Command {
        let mut c = tool(program);
        c.env("SLURM_CONF", &self.conf)
            .env(MARKER, self.dir.path())
            .stdin(Stdio::null());
        c
    }

    fn spawn(&mut self, name: &'static str, mut command: Command) -> Result<(), String> {
        let log = self.dir.path().join("log").join(format!("{name}.out"));
        let file = std::fs::File::create(&log).map_err(|e| format!("{name}'s log: {e}"))?;
        let err = file.try_clone().map_err(|e| format!("{name}'s log: {e}"))?;
        command
            .env("SLURM_CONF", &self.conf)
            .env(MARKER, self.dir.path())
            .stdin(Stdio::null())
            .stdout(file)
            .stderr(err);
        let child = command
            .spawn()
            .map_err(|e| format!("starting {name}: {e}"))?;
        self.daemons.push((name, child, log));
        Ok(())
    }

    /// Poll `ready` until it holds; an error (with the daemons' logs) when one of them exits
    /// or `timeout` passes.
    fn wait(
        &mut self,
        what: &str,
        timeout: Duration,
        mut ready: impl FnMut(&Self) -> bool,
    ) -> Result<(), String> {
        let deadline = Instant::now() + timeout;
        while !ready(self) {
            let exited = self
                .daemons
                .iter_mut()
                .find_map(|(name, child, _)| Some((*name, child.try_wait().ok()??)));
            if let Some((name, status)) = exited {
                return Err(format!(
                    "{name} exited ({status}) while waiting for {what}\n{}",
                    self.log_tails()
                ));
            }
            if Instant::now() > deadline {
                return Err(format!(
                    "no {what} within {timeout:?}\n{}",
                    self.log_tails()
                ));
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        Ok(())
    }

    fn log_tails(&self) -> String {
        let mut s = String::new();
        for (name, _, log) in &self.daemons {
            let all = log_of(log);
            let lines: Vec<&str> = all.lines().collect();
            let tail = &lines[lines.len().saturating_sub(20)..];
            s.push_str(&format!("--- {name}:\n{}\n", tail.join("\n")));
        }
        s
    }

    /// `sbatch --parsable ARGS`: the job id.
    fn submit(&mut self, args: &[&str]) -> String {
        let o = self
            .command("sbatch")
            .arg("--parsable")
            .args(args)
            .output()
            .expect("running sbatch");
        assert!(o.status.success(), "sbatch {args:?}: {}", both(&o));
        let id = text(&o.stdout).trim().to_string();
        self.jobs.push(id.clone());
        id
    }

    /// The job's tasks still pending or running (`squeue` lists only those).
    fn queued(&self, job: &str) -> Vec<String> {
        let o = self
            .command("squeue")
            .args(["-h", "-j", job, "-o", "%i %T"])
            .output()
            .expect("running squeue");
        text(&o.stdout).lines().map(str::to_string).collect()
    }

    /// Wait until no task of `job` is queued or running.
    fn wait_for_job(&self, job: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            let queued = self.queued(job);
            if queued.is_empty() {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "job {job} not finished within {timeout:?}: {queued:?}\n{}",
                self.log_tails()
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// Each array task of `job` as (task index, JobState, ExitCode), from `scontrol`: without
    /// accounting, the controller keeps finished jobs for MinJobAge (300 s by default).
    fn tasks(&self, job: &str) -> Vec<(usize, String, String)> {
        let o = self
            .command("scontrol")
            .args(["-o", "show", "job", job])
            .output()
            .expect("running scontrol");
        assert!(o.status.success(), "scontrol show job {job}: {}", both(&o));
        let field = |line: &str, key: &str| {
            line.split_whitespace()
                .find_map(|f| f.strip_prefix(key))
                .unwrap_or_else(|| panic!("no {key} in {line}"))
                .to_string()
        };
        let mut tasks: Vec<(usize, String, String)> = text(&o.stdout)
            .lines()
            .map(|l| {
                (
                    field(l, "ArrayTaskId=").parse().expect("one task per line"),
                    field(l, "JobState="),
                    field(l, "ExitCode="),
                )
            })
            .collect();
        tasks.sort();
        tasks
    }

    /// The live processes of this cluster other than its daemons: those carrying its marker
    /// (job scripts and what they start) and those with a file or working directory in its
    /// directory (slurmstepd, whose environment its title overwrites, keeps its spool socket
    /// open). The directory is this test's own, so nobody else's process matches.
    fn strays(&self) -> Vec<u32> {
        let root = self.dir.path();
        let needle = format!("{MARKER}={}", root.display()).into_bytes();
        let within = |link: PathBuf| std::fs::read_link(link).is_ok_and(|t| t.starts_with(root));
        let holds_file = |pid: u32| {
            within(PathBuf::from(format!("/proc/{pid}/cwd")))
                || std::fs::read_dir(format!("/proc/{pid}/fd"))
                    .into_iter()
                    .flatten()
                    .flatten()
                    .any(|fd| within(fd.path()))
        };
        let daemons: Vec<u32> = self.daemons.iter().map(|(_, c, _)| c.id()).collect();
        let me = std::process::id();
        std::fs::read_dir("/proc")
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| e.file_name().to_string_lossy().parse::<u32>().ok())
            .filter(|pid| *pid != me && !daemons.contains(pid))
            .filter(|&pid| alive(pid) && (environ_holds(pid, &needle) || holds_file(pid)))
            .collect()
    }

    /// Cancel the jobs, stop the Slurm daemons, kill what they left (by the marker), stop
    /// munged last (the others talk to it until they exit). Returns the left-over processes
    /// that had to be killed: none when Slurm cleaned up after itself.
    fn stop(&mut self) -> Vec<u32> {
        if self.stopped {
            return Vec::new();
        }
        self.stopped = true;
        let running = |c: &mut Child| c.try_wait().ok().flatten().is_none();
        let ctld_up = self
            .daemons
            .iter_mut()
            .any(|(n, c, _)| *n == "slurmctld" && running(c));
        if ctld_up && !self.jobs.is_empty() {
            let _ = self.command("scancel").args(&self.jobs).status();
            let deadline = Instant::now() + Duration::from_secs(20);
            while Instant::now() < deadline && self.jobs.iter().any(|j| !self.queued(j).is_empty())
            {
                std::thread::sleep(Duration::from_millis(250));
            }
        }
        let stop = |c: &mut Child| {
            if c.try_wait().ok().flatten().is_none() {
                signal(c.id(), "-TERM");
                let deadline = Instant::now() + Duration::from_secs(10);
                while Instant::now() < deadline && c.try_wait().ok().flatten().is_none() {
                    std::thread::sleep(Duration::from_millis(50));
                }
                let _ = c.kill();
            }
            let _ = c.wait();
        };
        for name in ["slurmd", "slurmctld"] {
            if let Some((_, c, _)) = self.daemons.iter_mut().find(|(n, ..)| *n == name) {
                stop(c);
            }
        }
        // A job script may start another process between a scan and its kill: a few rounds.
        let strays = self.strays();
        let mut left = strays.clone();
        for _ in 0..5 {
            if left.is_empty() {
                break;
            }
            for &pid in &left {
                signal(pid, "-KILL");
            }
            std::thread::sleep(Duration::from_millis(100));
            left = self.strays();
        }
        if let Some((_, c, _)) = self.daemons.iter_mut().find(|(n, ..)| *n == "munged") {
            stop(c);
        }
        strays
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The cluster's slurm.conf: one node (this machine's CPUs and memory, as `slurmd -C`
/// reports them) at 127.0.0.1, one partition, free ports, no accounting, no cgroups.
fn slurm_conf(root: &Path, socket: &Path) -> Result<String, String> {
    let o = tool("slurmd")
        .arg("-C")
        .output()
        .map_err(|e| format!("slurmd -C: {e}"))?;
    // "NodeName=host CPUs=2 Boards=1 SocketsPerBoard=1 CoresPerSocket=2 ThreadsPerCore=1
    // RealMemory=24105": the hardware, under this test's node name.
    let hardware: Vec<String> = text(&o.stdout)
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .filter(|f| !f.starts_with("NodeName="))
        .map(str::to_string)
        .collect();
    if !o.status.success() || !hardware.iter().any(|f| f.starts_with("CPUs=")) {
        return Err(format!("slurmd -C: {}", both(&o)));
    }
    // slurmctld checks that it runs on the SlurmctldHost it is configured as.
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map_err(|e| format!("hostname: {e}"))?;
    let host = host.trim().split('.').next().unwrap_or("localhost");
    let r = root.display();
    let [ctld_port, slurmd_port] = free_ports()?;
    Ok(format!(
        "ClusterName=lcrltest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
# Bind to the configured addresses (127.0.0.1), not to every interface.
CommunicationParameters=NoInAddrAny,NoCtldInAddrAny
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={socket}
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool
SlurmctldPidFile={r}/slurmctld.pid
SlurmdPidFile={r}/slurmd.pid
SlurmctldLogFile={r}/log/slurmctld.log
SlurmdLogFile={r}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/builtin
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
KillWait=5
NodeName={NODE} NodeHostname={host} NodeAddr=127.0.0.1 {hardware} State=UNKNOWN
PartitionName=lcrl Nodes={NODE} Default=YES MaxTime=INFINITE State=UP
",
        socket = socket.display(),
        hardware = hardware.join(" "),
    ))
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("valid JSON")
}

#[test]
fn a_sweep_runs_as_a_slurm_array_job_on_a_one_node_cluster() {
    let started = Instant::now();
    if let Err(why) = install_slurm() {
        return skip(&why);
    }
    let installed = started.elapsed();
    let mut cluster = match Cluster::start() {
        Ok(c) => c,
        Err(why) => return skip(&format!("the one-node cluster did not start: {why}")),
    };
    let up = started.elapsed();

    let work = tempfile::tempdir().expect("tempdir");
    let out = work.path().join("sweep");
    let script = work.path().join("sweep.sbatch");
    let config = small_config(work.path());
    let agents = ["td3", "sparse-lc-td3"];
    let trials = 2;
    let steps = 600;
    let w = Command::new(bin("learner"))
        .args(["sweep", "--problems", "8d", "--objectives", "heat"])
        .args(["--agents", &agents.join(",")])
        .args([
            "--trials",
            &trials.to_string(),
            "--steps",
            &steps.to_string(),
        ])
        .args(["--jobs", "2", "--slurm-time", "00:10:00"])
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&out)
        .arg("--slurm")
        .arg(&script)
        .output()
        .expect("running learner sweep");
    assert!(w.status.success(), "learner sweep --slurm: {}", both(&w));
    let n = agents.len() * trials;

    let script_s = script.to_str().expect("a UTF-8 path");
    let job = cluster.submit(&[script_s]);
    cluster.wait_for_job(&job, Duration::from_secs(180));
    let tasks = cluster.tasks(&job);
    let done: Vec<(usize, String, String)> = (0..n)
        .map(|i| (i, "COMPLETED".into(), "0:0".into()))
        .collect();
    assert_eq!(tasks, done, "every array task completed");
    for i in 0..n {
        let log = out.join(format!("slurm/{job}_{i}.out"));
        assert!(log.is_file(), "{} (the task's Slurm log)", log.display());
    }

    // Every trial of the plan has its run directory, with the plan's seed and steps.
    let mut heats = Vec::new();
    for agent in agents {
        let mut agent_heats = Vec::new();
        for k in 0..trials {
            let dir = out.join(format!("8d/heat/{agent}/trial-{k}"));
            let s = json(&dir.join("summary.json"));
            assert_eq!(s["seed"], k as u64, "{}", dir.display());
            assert_eq!(s["steps"], steps, "{}", dir.display());
            assert!(dir.join("train.log").is_file());
            agent_heats.push(s["final_eval"]["heat"].as_f64().expect("final heat"));
        }
        heats.push(agent_heats);
    }

    // Resubmitted: task 0 finds its trial done; task n lies past the table and fails with
    // the script's own message, naming the script that was submitted.
    let again = cluster.submit(&[&format!("--array=0,{n}"), script_s]);
    cluster.wait_for_job(&again, Duration::from_secs(60));
    let tasks = cluster.tasks(&again);
    assert_eq!(
        tasks,
        [
            (0, "COMPLETED".to_string(), "0:0".to_string()),
            (n, "FAILED".to_string(), "1:0".to_string())
        ]
    );
    let skipped = log_of(&out.join(format!("slurm/{again}_0.out")));
    assert!(skipped.contains("done already"), "{skipped}");
    let refused = log_of(&out.join(format!("slurm/{again}_{n}.out")));
    assert!(
        refused.contains(&format!("no trial {n} in {script_s}")),
        "{refused}"
    );

    // summarize gathers every trial: a row per agent, both trials finished, the mean of
    // their final heat.
    let s = Command::new(bin("learner"))
        .arg("summarize")
        .arg(&out)
        .output()
        .expect("running learner summarize");
    assert!(s.status.success(), "learner summarize: {}", both(&s));
    let csv = log_of(&out.join("summary.csv"));
    let header: Vec<&str> = SweepSummary::CSV_HEADER.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), agents.len(), "{csv}");
    for (agent, agent_heats) in agents.iter().zip(&heats) {
        let row = rows
            .iter()
            .find(|r| r[col("agent")] == *agent)
            .unwrap_or_else(|| panic!("no {agent} row in {csv}"));
        assert_eq!(&row[..5], ["8d", "heat", agent, "2", "0"], "{csv}");
        let mean: f64 = row[col("heat_mean")].parse().expect("heat_mean");
        let wanted = agent_heats.iter().sum::<f64>() / agent_heats.len() as f64;
        assert!((mean - wanted).abs() < 1e-9, "{agent}: {mean} vs {wanted}");
    }

    // Stopped by PID; Slurm left no process of the jobs behind.
    let strays = cluster.stop();
    assert!(strays.is_empty(), "processes left by the jobs: {strays:?}");
    eprintln!(
        "slurm test: install/check {:.1} s, cluster up {:.1} s, total {:.1} s",
        installed.as_secs_f64(),
        (up - installed).as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}
