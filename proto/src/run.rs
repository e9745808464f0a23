//! Run ids, service names and the per-run iceoryx2 configuration.
//!
//! Every run gets its own file prefix (`/dev/shm/lcrl_<run_id>.…`) and its own root
//! directory (`/tmp/iceoryx2/lcrl_<run_id>/`), so parallel runs and parallel tests never see
//! each other's services, and a run's leftovers can be found and removed by name. The prefix
//! ends in `.`, which a run id cannot contain, so no run's files start with another's prefix.

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::PathBuf;

use iceoryx2::config::Config;
use iceoryx2::prelude::{
    CallbackProgression, FileName, Node, NodeBuilder, NodeState, Path, SemanticString, ServiceName,
    ipc,
};

use crate::ProtoError;
use crate::layout::NAME_LEN;

/// Longest run id accepted. The tightest limit is a Unix socket's path (107 bytes): each
/// iceoryx2 event listener is one, at `<root><prefix><u128 id>.event`, and the run id is in
/// both the root and the prefix: `20 + L + 6 + L + 39 + 6 ≤ 107` allows 18; 16 leaves room.
pub const RUN_ID_MAX_LEN: usize = 16;

/// Longest path of a Unix domain socket (`sun_path` is 108 bytes with its NUL).
const UNIX_SOCKET_PATH_MAX: usize = 107;

// Root, prefix, the 39 digits of a u128 listener id, ".event": see `RUN_ID_MAX_LEN`.
const _: () = assert!(
    IPC_BASE_DIR.len()
        + "/lcrl_/".len()
        + RUN_ID_MAX_LEN
        + "lcrl_.".len()
        + RUN_ID_MAX_LEN
        + 39
        + ".event".len()
        <= UNIX_SOCKET_PATH_MAX
);

/// Directory under which every run's iceoryx2 root lies.
pub const IPC_BASE_DIR: &str = "/tmp/iceoryx2";

/// Where iceoryx2 keeps shared-memory files on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// The nodes of a run found by [`RunId::reap_dead_nodes`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeCount {
    /// Dead nodes, whose resources were removed.
    pub dead: usize,
    /// Nodes that may be alive (alive, or not yet readable: a process being born).
    pub alive: usize,
}

/// A validated run id: 1 to [`RUN_ID_MAX_LEN`] characters of `[A-Za-z0-9_-]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

fn check_token(what: &'static str, value: &str, max: usize) -> Result<(), ProtoError> {
    let reason = if value.is_empty() {
        Some("is empty".to_string())
    } else if value.len() > max {
        Some(format!(
            "has {} characters, at most {max} allowed",
            value.len()
        ))
    } else {
        value
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
            .map(|c| format!("contains {c:?}; only A-Z, a-z, 0-9, '_' and '-' are allowed"))
    };
    match reason {
        Some(reason) => Err(ProtoError::BadToken {
            what,
            value: value.to_string(),
            reason,
        }),
        None => Ok(()),
    }
}

impl RunId {
    pub fn new(run_id: &str) -> Result<Self, ProtoError> {
        check_token("run id", run_id, RUN_ID_MAX_LEN)?;
        Ok(Self(run_id.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The file-name prefix of every shared-memory file of this run.
    pub fn file_prefix(&self) -> String {
        format!("lcrl_{}.", self.0)
    }

    /// This run's iceoryx2 root directory.
    pub fn root_dir(&self) -> PathBuf {
        PathBuf::from(format!("{IPC_BASE_DIR}/lcrl_{}/", self.0))
    }

    /// The iceoryx2 configuration of every node of this run: defaults, with this run's
    /// prefix and root. Nodes clean up the resources of dead nodes of the same run when they
    /// are created, which is what lets a killed process restart under its old names.
    pub fn iceoryx_config(&self) -> Result<Config, ProtoError> {
        let mut config = Config::default();
        let prefix = self.file_prefix();
        config.global.prefix =
            FileName::new(prefix.as_bytes()).map_err(|e| ProtoError::Config {
                reason: format!("prefix {prefix:?}: {e:?}"),
            })?;
        let root = self.root_dir();
        let root_text = root.to_string_lossy();
        let root_path = Path::new(root_text.as_bytes()).map_err(|e| ProtoError::Config {
            reason: format!("root {root_text:?}: {e:?}"),
        })?;
        config.global.set_root_path(&root_path);
        config.global.node.cleanup_dead_nodes_on_creation = true;
        config.global.node.cleanup_dead_nodes_on_destruction = true;
        Ok(config)
    }

    /// Create a node of this run from `builder` (which sets everything but the config), with
    /// every file of the run its user's alone.
    ///
    /// Why not a umask alone: iceoryx2 0.10 sets the modes of its files and directories
    /// explicitly after creating them, whatever the umask, and it makes the node-counter
    /// segment (`/dev/shm/<prefix>…global_mgmt`) 0666, so that any user could overwrite the
    /// counter and block every later process of the run. So:
    /// - the run's root directory is made 0700 (created so before iceoryx2 puts its first
    ///   file there): nothing below it can be reached by another user, whatever its mode;
    /// - `/dev/shm` is shared by every run, so the run's files there are chmodded to 0600
    ///   right after the node exists (only the node counter needs it: iceoryx2 creates the
    ///   others 0600). Another user would have to open it in those microseconds after the
    ///   run's first process created it, and a file of the run's prefix that another user
    ///   made beforehand is refused rather than opened.
    pub fn create_node(&self, builder: NodeBuilder) -> Result<Node<ipc::Service>, ProtoError> {
        self.own_root_dir()?;
        self.own_shared_memory()?;
        let node = builder
            .config(&self.iceoryx_config()?)
            .create::<ipc::Service>()
            .map_err(|e| ProtoError::Node {
                run: self.0.clone(),
                reason: format!("{e:?}"),
            })?;
        self.own_shared_memory()?;
        Ok(node)
    }

    /// Create the run's root directory 0700, or make an existing one of this user 0700;
    /// refuse one of another user, or a link.
    fn own_root_dir(&self) -> Result<(), ProtoError> {
        let root = self.root_dir();
        let refuse = |reason: String| ProtoError::NotOwnerOnly {
            path: root.display().to_string(),
            reason,
        };
        if let Some(base) = root.parent() {
            std::fs::create_dir_all(base)
                .map_err(|e| refuse(format!("cannot be created ({e})")))?;
        }
        match std::fs::DirBuilder::new().mode(0o700).create(&root) {
            Err(e) if e.kind() != std::io::ErrorKind::AlreadyExists => {
                return Err(refuse(format!("cannot be created ({e})")));
            }
            _ => {}
        }
        let meta = std::fs::symlink_metadata(&root)
            .map_err(|e| refuse(format!("cannot be read ({e})")))?;
        if !meta.is_dir() {
            return Err(refuse("is not a directory".into()));
        }
        own(&root, &meta, 0o700).map_err(refuse)
    }

    /// Make the run's files in `/dev/shm` 0600; refuse one of another user.
    fn own_shared_memory(&self) -> Result<(), ProtoError> {
        let prefix = self.file_prefix();
        for entry in std::fs::read_dir(SHM_DIR).into_iter().flatten().flatten() {
            if !entry.file_name().to_string_lossy().starts_with(&prefix) {
                continue;
            }
            let path = entry.path();
            // A file removed meanwhile (a process of the run cleaning up) is no concern.
            let Ok(meta) = std::fs::symlink_metadata(&path) else {
                continue;
            };
            own(&path, &meta, 0o600).map_err(|reason| ProtoError::NotOwnerOnly {
                path: path.display().to_string(),
                reason,
            })?;
        }
        Ok(())
    }

    /// Every file this run has left: shared memory in `/dev/shm` and anything (other than
    /// directories) under its root. Empty once all of the run's processes have exited
    /// cleanly. For tests and for `deploy` scripts that check a clean shutdown.
    pub fn leftover_files(&self) -> Vec<PathBuf> {
        let prefix = self.file_prefix();
        let mut found: Vec<PathBuf> = std::fs::read_dir(SHM_DIR)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path())
            .collect();
        let mut stack = vec![self.root_dir()];
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
                let path = entry.path();
                if entry.file_type().is_ok_and(|t| t.is_dir()) {
                    stack.push(path);
                } else {
                    found.push(path);
                }
            }
        }
        found.sort();
        found
    }

    /// Remove the resources of the run's dead nodes (processes killed with -9). Node
    /// creation does this too; a process calls it to see a killed peer's ports go at once
    /// (an actor whose env-server died mid-request, [`Self::release`]).
    pub fn reap_dead_nodes(&self) -> Result<NodeCount, ProtoError> {
        let config = self.iceoryx_config()?;
        let mut count = NodeCount::default();
        let mut dead = Vec::new();
        Node::<ipc::Service>::list(&config, |state| {
            match state {
                NodeState::Dead(view) => dead.push(view),
                // Undefined or inaccessible nodes may belong to a process being born: keep
                // the run's shared files for them.
                _ => count.alive += 1,
            }
            CallbackProgression::Continue
        })
        .map_err(|e| ProtoError::Config {
            reason: format!("listing the run's nodes: {e:?}"),
        })?;
        count.dead = dead.len();
        for view in dead {
            // Another process may be cleaning the same node: that is fine, it gets done.
            let _ = view.try_remove_stale_resources();
        }
        Ok(count)
    }

    /// Call when a process of the run has dropped its node(s). Removes the resources of the
    /// run's dead nodes (processes killed with -9); then, if no live node is left, removes the
    /// run's node-counter segment (`…node….global_mgmt`, which iceoryx2 keeps for as long
    /// as its domain may be used), whatever dead nodes left under `nodes/` and the empty
    /// root directories. After the last process of a run has called this, the run leaves no
    /// file behind. Returns the live nodes left.
    pub fn release(&self) -> Result<usize, ProtoError> {
        let config = self.iceoryx_config()?;
        let NodeCount { alive, .. } = self.reap_dead_nodes()?;
        if alive == 0 {
            // SAFETY: no node of this run is alive, so no process of the run uses the
            // segment; it only holds the counter of node ids, which a later process of the
            // run recreates (ids also carry the process id and creation time).
            let _ =
                unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) };
            self.remove_dead_node_files();
            self.remove_empty_root();
        }
        Ok(alive)
    }

    /// Remove every node directory (`nodes/<node id>/`) and node-monitor file
    /// (`nodes/<prefix><node id>.node_monitor…`) of the run. Only for when no node of the run
    /// is alive: then they are what iceoryx2's cleanup of a dead node left when it stopped
    /// half-way. That cleanup removes the node's monitor as soon as it gives up (say, one
    /// of its services could not be read at that moment), so iceoryx2 no longer lists the
    /// node and never retries; its directory of details and port tags stays. Like the
    /// node-counter segment above, this would hurt a process of the run being born at this
    /// very moment (it writes its details before its monitor); a run's last process ends
    /// after the others have started, so that does not happen within a run.
    fn remove_dead_node_files(&self) {
        let nodes = self.root_dir().join("nodes");
        let prefix = self.file_prefix();
        let is_node_id = |name: &str| !name.is_empty() && name.parse::<u128>().is_ok();
        for entry in std::fs::read_dir(&nodes).into_iter().flatten().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                if is_node_id(&name) {
                    let _ = std::fs::remove_dir_all(&path);
                }
            } else if let Some((id, _)) = name
                .strip_prefix(&prefix)
                .and_then(|rest| rest.split_once(".node_monitor"))
                && is_node_id(id)
            {
                let _ = std::fs::remove_file(&path);
            }
        }
    }

    /// Remove the run's root directory if nothing but empty directories is left in it
    /// (iceoryx2 removes its files but not the directories it made). Never removes a file.
    pub fn remove_empty_root(&self) {
        fn prune(dir: &std::path::Path) -> bool {
            let Ok(entries) = std::fs::read_dir(dir) else {
                return false;
            };
            let mut empty = true;
            for entry in entries.flatten() {
                let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
                if !(is_dir && prune(&entry.path())) {
                    empty = false;
                }
            }
            empty && std::fs::remove_dir(dir).is_ok()
        }
        prune(&self.root_dir());
    }
}

impl std::fmt::Display for RunId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for RunId {
    type Err = ProtoError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

/// Check a problem name for use in service names and the spec: like a run id, and short
/// enough for the spec's fixed name field.
pub fn check_problem_name(problem: &str) -> Result<(), ProtoError> {
    check_token("problem name", problem, NAME_LEN - 1)
}

/// The service names of one env-server: `lcrl/<run_id>/env/<problem>/<role>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EnvServiceNames {
    /// Request-response: [`crate::EnvRequest`] → [`crate::EnvResponse`].
    pub step: String,
    /// Publish-subscribe with history 1: [`crate::EnvSpecMsg`].
    pub spec: String,
    /// Publish-subscribe with history 1: [`crate::EnvStatusMsg`].
    pub status: String,
    /// Event: clients notify after sending a request, so the server need not poll.
    pub request_ready: String,
    /// Event: the server notifies after answering, so clients need not poll.
    pub response_ready: String,
}

impl EnvServiceNames {
    pub fn new(run: &RunId, problem: &str) -> Result<Self, ProtoError> {
        check_problem_name(problem)?;
        let base = format!("lcrl/{}/env/{problem}", run.as_str());
        Ok(Self {
            step: format!("{base}/step"),
            spec: format!("{base}/spec"),
            status: format!("{base}/status"),
            request_ready: format!("{base}/request-ready"),
            response_ready: format!("{base}/response-ready"),
        })
    }

    /// The common beginning of every env-server service name of a run: what a client lists
    /// to discover which problems are served.
    pub fn run_prefix(run: &RunId) -> String {
        format!("lcrl/{}/env/", run.as_str())
    }
}

/// Make every file and directory this process creates from now on its user's alone
/// (umask 077): the run directory, checkpoints, metrics, `transport.json` and logs. Every
/// lcrl binary calls it first thing in `main`; iceoryx2's own files are seen to by
/// [`RunId::create_node`], since iceoryx2 sets their modes itself.
pub fn restrict_new_files_to_owner() {
    // SAFETY: umask has no failure mode; it changes only this process's creation mask.
    unsafe { libc::umask(0o077) };
}

/// Require `path` (described by `meta`) to belong to this process's user, and make it
/// `mode` if it allows more; the reason otherwise.
fn own(path: &std::path::Path, meta: &std::fs::Metadata, mode: u32) -> Result<(), String> {
    // SAFETY: geteuid cannot fail and has no side effects.
    let euid = unsafe { libc::geteuid() };
    if meta.uid() != euid {
        return Err(format!(
            "belongs to uid {}, not to this process's uid {euid}",
            meta.uid()
        ));
    }
    if meta.mode() & 0o777 & !mode != 0 {
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
            .map_err(|e| format!("cannot be made {mode:o} ({e})"))?;
    }
    Ok(())
}

/// A service name as iceoryx2 takes it.
pub fn service_name(name: &str) -> Result<ServiceName, ProtoError> {
    ServiceName::new(name).map_err(|e| ProtoError::Config {
        reason: format!("service name {name:?}: {e:?}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_validated() {
        for good in ["a", "run-1", "Test_42", &"x".repeat(RUN_ID_MAX_LEN)] {
            assert!(RunId::new(good).is_ok(), "{good}");
        }
        for bad in [
            "",
            "a/b",
            "a.b",
            "a b",
            "ü",
            "../x",
            &"x".repeat(RUN_ID_MAX_LEN + 1),
        ] {
            let err = RunId::new(bad).unwrap_err().to_string();
            assert!(err.contains("run id"), "{err}");
        }
    }

    #[test]
    fn the_longest_event_socket_path_of_the_longest_run_id_fits() {
        let run = RunId::new(&"r".repeat(RUN_ID_MAX_LEN)).unwrap();
        let worst = format!(
            "{}{}{}.event",
            run.root_dir().display(),
            run.file_prefix(),
            u128::MAX
        );
        assert!(
            worst.len() <= UNIX_SOCKET_PATH_MAX,
            "{} bytes: {worst}",
            worst.len()
        );
    }

    #[test]
    fn a_node_and_an_event_listener_work_with_the_longest_run_id() {
        let run = RunId::new(&format!("L{}", std::process::id())).unwrap();
        let run = RunId::new(&format!(
            "{}{}",
            run,
            "x".repeat(RUN_ID_MAX_LEN - run.as_str().len())
        ))
        .unwrap();
        {
            let node = iceoryx2::prelude::NodeBuilder::new()
                .config(&run.iceoryx_config().unwrap())
                .create::<ipc::Service>()
                .unwrap();
            let event = node
                .service_builder(&service_name("lcrl/probe").unwrap())
                .event()
                .create()
                .unwrap();
            let listener = event.listener_builder().create().unwrap();
            let notifier = event.notifier_builder().create().unwrap();
            notifier.notify().unwrap();
            let mut heard = 0;
            listener
                .timed_wait(|_| heard += 1, std::time::Duration::from_secs(1))
                .unwrap();
            assert_eq!(heard, 1);
        }
        assert_eq!(run.release().unwrap(), 0);
        assert!(
            run.leftover_files().is_empty(),
            "{:?}",
            run.leftover_files()
        );
        assert!(!run.root_dir().exists());
    }

    /// The environment variable that makes [`a_node_held_until_killed`] a child process.
    const CHILD_RUN: &str = "LCRL_PROTO_TEST_CHILD_RUN";
    /// What the child prints once its node and ports exist.
    const CHILD_READY: &str = "lcrl-child-ready";

    /// A node with an actor's ports (transitions, policy, an event listener) that it holds
    /// until it is killed. Only [`kill_a_child_node`]'s child process runs it.
    #[test]
    #[ignore = "the child process of the tests that SIGKILL a node"]
    fn a_node_held_until_killed() {
        use std::io::Write;
        let Ok(id) = std::env::var(CHILD_RUN) else {
            return;
        };
        let run = RunId::new(&id).unwrap();
        let names = crate::runtime::RuntimeServiceNames::new(&run);
        let node = crate::runtime::run_node(&run).unwrap();
        let transitions = crate::runtime::transition_service(&node, &names).unwrap();
        let _publisher = crate::runtime::transition_publisher(&transitions).unwrap();
        let policy = crate::runtime::policy_service(&node, &names).unwrap();
        let _subscriber = crate::runtime::policy_subscriber(&policy).unwrap();
        let _listener = crate::runtime::listener(&node, &names.policy_ready).unwrap();
        println!("{CHILD_READY}");
        std::io::stdout().flush().unwrap();
        loop {
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
    }

    type TransitionSubscriber =
        iceoryx2::port::subscriber::Subscriber<ipc::Service, crate::runtime::TransitionMsg, ()>;
    type PolicyPublisher =
        iceoryx2::port::publisher::Publisher<ipc::Service, [f32], crate::runtime::PolicyHeader>;

    /// A surviving process's node on the actor's services, as the learner's is when an
    /// actor is killed: the dead node must also be taken out of the services it shared.
    /// (Ports before the node: fields drop in order.)
    struct Survivor {
        _transitions: TransitionSubscriber,
        _policy: PolicyPublisher,
        _policy_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
        node: Node<ipc::Service>,
    }

    fn survivor(run: &RunId) -> Survivor {
        let names = crate::runtime::RuntimeServiceNames::new(run);
        let node = crate::runtime::run_node(run).unwrap();
        let transitions = crate::runtime::transition_service(&node, &names).unwrap();
        let policy = crate::runtime::policy_service(&node, &names).unwrap();
        Survivor {
            _transitions: crate::runtime::transition_subscriber(&transitions).unwrap(),
            _policy: crate::runtime::policy_publisher(&policy, 4).unwrap(),
            _policy_ready: crate::runtime::notifier(&node, &names.policy_ready).unwrap(),
            node,
        }
    }

    /// Start [`a_node_held_until_killed`] in a child process, wait for its node, SIGKILL it.
    fn kill_a_child_node(run: &RunId) {
        use std::io::BufRead;
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--ignored",
                "--exact",
                "run::tests::a_node_held_until_killed",
            ])
            .args(["--nocapture", "--test-threads=1"])
            .env(CHILD_RUN, run.as_str())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // The test harness prints "test … ... " before the child's own line; a thread reads
        // so that a child that hangs fails the test instead of blocking it.
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let ready = std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
                .any(|line| line.ends_with(CHILD_READY));
            let _ = tx.send(ready);
        });
        let ready = rx
            .recv_timeout(std::time::Duration::from_secs(30))
            .unwrap_or(false);
        // The child may already have exited (it failed); then there is nothing to kill.
        let _ = child.kill();
        child.wait().unwrap();
        assert!(ready, "the child never created its node");
    }

    /// The node directories under the run's `nodes/`.
    fn node_dirs(run: &RunId) -> Vec<String> {
        let mut dirs: Vec<String> = std::fs::read_dir(run.root_dir().join("nodes"))
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        dirs.sort();
        dirs
    }

    fn assert_nothing_left(run: &RunId) {
        assert!(
            run.leftover_files().is_empty(),
            "{:?}",
            run.leftover_files()
        );
        assert!(!run.root_dir().exists());
    }

    #[test]
    fn release_removes_every_file_of_a_node_killed_with_sigkill() {
        let run = RunId::new(&format!("k{}", std::process::id())).unwrap();
        let survivor = survivor(&run);
        kill_a_child_node(&run);
        // The kill left the child's node directory (and its ports' files) behind.
        assert_eq!(node_dirs(&run).len(), 2, "{:?}", run.leftover_files());

        // While a node lives, release keeps the run and cleans only the dead node.
        assert_eq!(run.release().unwrap(), 1);
        let own = survivor.node.id().value().to_string();
        assert_eq!(node_dirs(&run), vec![own], "{:?}", run.leftover_files());
        drop(survivor);
        assert_eq!(run.release().unwrap(), 0);
        assert_nothing_left(&run);
    }

    #[test]
    fn the_last_release_removes_what_a_half_finished_cleanup_of_a_dead_node_left() {
        let run = RunId::new(&format!("h{}", std::process::id())).unwrap();
        let survivor = survivor(&run);
        kill_a_child_node(&run);
        let own = survivor.node.id().value().to_string();
        let dead: Vec<String> = node_dirs(&run).into_iter().filter(|d| *d != own).collect();
        assert_eq!(dead.len(), 1, "{:?}", run.leftover_files());
        // What iceoryx2 leaves when its cleanup of a dead node gives up after taking the
        // node out of its services: the node's directory without its monitor, which
        // iceoryx2 then no longer lists. Made here by keeping a copy of the directory
        // through a full cleanup and putting it back.
        let nodes = run.root_dir().join("nodes");
        let saved = std::env::temp_dir().join(format!("lcrl-proto-test-{}", run.as_str()));
        let _ = std::fs::remove_dir_all(&saved);
        std::fs::create_dir_all(&saved).unwrap();
        let files: Vec<std::path::PathBuf> = std::fs::read_dir(nodes.join(&dead[0]))
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .collect();
        assert!(!files.is_empty());
        for f in &files {
            std::fs::copy(f, saved.join(f.file_name().unwrap())).unwrap();
        }
        assert_eq!(run.release().unwrap(), 1);
        assert_eq!(node_dirs(&run), vec![own.clone()]);
        std::fs::create_dir(nodes.join(&dead[0])).unwrap();
        for f in &files {
            std::fs::copy(saved.join(f.file_name().unwrap()), f).unwrap();
        }
        std::fs::remove_dir_all(&saved).unwrap();
        let mut listed = 0;
        Node::<ipc::Service>::list(&run.iceoryx_config().unwrap(), |_| {
            listed += 1;
            CallbackProgression::Continue
        })
        .unwrap();
        assert_eq!(listed, 1, "iceoryx2 lists only the survivor");

        // A release while the survivor lives leaves the stale directory alone …
        assert_eq!(run.release().unwrap(), 1);
        let mut both = vec![dead[0].clone(), own];
        both.sort();
        assert_eq!(node_dirs(&run), both);
        // … and the run's last one removes it.
        drop(survivor);
        assert_eq!(run.release().unwrap(), 0);
        assert_nothing_left(&run);
    }

    #[test]
    fn no_run_prefix_is_a_prefix_of_another_runs() {
        let a = RunId::new("abc").unwrap();
        let b = RunId::new("abc_d").unwrap();
        assert!(!b.file_prefix().starts_with(&a.file_prefix()));
        assert!(!b.root_dir().starts_with(a.root_dir()));
    }

    #[test]
    fn config_carries_the_runs_prefix_and_root() {
        let run = RunId::new("cfg-test").unwrap();
        let config = run.iceoryx_config().unwrap();
        assert_eq!(config.global.prefix.as_bytes(), b"lcrl_cfg-test.");
        assert_eq!(
            config.global.root_path().as_bytes(),
            b"/tmp/iceoryx2/lcrl_cfg-test/"
        );
    }

    #[test]
    fn service_names_are_under_the_run_and_valid() {
        let run = RunId::new("r7").unwrap();
        let names = EnvServiceNames::new(&run, "north-linac").unwrap();
        assert_eq!(names.step, "lcrl/r7/env/north-linac/step");
        assert!(names.spec.starts_with(&EnvServiceNames::run_prefix(&run)));
        for n in [
            &names.step,
            &names.spec,
            &names.status,
            &names.request_ready,
            &names.response_ready,
        ] {
            assert!(service_name(n).is_ok());
        }
        assert!(EnvServiceNames::new(&run, "bad/name").is_err());
        assert!(EnvServiceNames::new(&run, &"p".repeat(NAME_LEN)).is_err());
    }
}
