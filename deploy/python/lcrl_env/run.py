"""Run ids, service names and the per-run iceoryx2 configuration, as ``proto/src/run.rs``.

Every process of a run uses the prefix ``lcrl_<run_id>.`` and the root
``/tmp/iceoryx2/lcrl_<run_id>/``, so runs never see each other's services and a run's
leftovers can be found by name.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import iceoryx2 as iox2

RUN_ID_MAX_LEN = 16
IPC_BASE_DIR = "/tmp/iceoryx2"
SHM_DIR = "/dev/shm"
_TOKEN = re.compile(r"^[A-Za-z0-9_-]+$")

log = logging.getLogger("lcrl_env.run")


class BadName(ValueError):
    """A run id or problem name that the protocol does not accept."""


class NotOwnerOnly(RuntimeError):
    """A file of the run that another user owns: it could read it or block the run."""


def check_token(what: str, value: str, max_len: int) -> str:
    """Refuse ``value`` unless it is 1..=max_len characters of ``[A-Za-z0-9_-]``."""
    if not value:
        raise BadName(f"{what} {value!r} is empty")
    if len(value) > max_len:
        raise BadName(f"{what} {value!r} has {len(value)} characters, at most {max_len} allowed")
    if not _TOKEN.match(value):
        bad = next(c for c in value if not (c.isascii() and (c.isalnum() or c in "_-")))
        raise BadName(f"{what} {value!r} contains {bad!r}; only A-Z, a-z, 0-9, '_' and '-' are allowed")
    return value


@dataclass(frozen=True)
class RunId:
    """A validated run id."""

    value: str

    def __post_init__(self) -> None:
        check_token("run id", self.value, RUN_ID_MAX_LEN)

    def __str__(self) -> str:
        return self.value

    @property
    def file_prefix(self) -> str:
        return f"lcrl_{self.value}."

    @property
    def root_dir(self) -> Path:
        return Path(f"{IPC_BASE_DIR}/lcrl_{self.value}/")

    def iceoryx_config(self) -> "iox2.config.Config":
        """iceoryx2's defaults with this run's prefix and root; nodes clean up dead nodes."""
        config = iox2.config.default()
        config.global_cfg.prefix = iox2.FileName.new(self.file_prefix)
        config.global_cfg.root_path = iox2.Path.new(f"{self.root_dir}/")
        config.global_cfg.node.cleanup_dead_nodes_on_creation = True
        config.global_cfg.node.cleanup_dead_nodes_on_destruction = True
        return config

    def own_files(self) -> None:
        """Make the run's files its user's alone, as ``RunId::create_node`` in Rust, whose
        comment says why a umask is not enough (iceoryx2 sets modes itself, and makes the
        node counter in /dev/shm 0666). Call before creating a node (the root becomes 0700
        before iceoryx2 puts a file there) and again after (the node counter becomes 0600).
        Raises :class:`NotOwnerOnly` for a root or shared-memory file of another user.
        """
        euid = os.geteuid()
        root = self.root_dir
        try:
            os.makedirs(IPC_BASE_DIR, exist_ok=True)
            os.mkdir(root, 0o700)
        except FileExistsError:
            pass
        except OSError as e:
            raise NotOwnerOnly(f"{root} cannot be created ({e})") from e
        paths = [(root, 0o700)] + [
            (Path(SHM_DIR, n), 0o600) for n in _listdir(SHM_DIR) if n.startswith(self.file_prefix)
        ]
        for path, mode in paths:
            try:
                st = os.lstat(path)
            except FileNotFoundError:  # removed meanwhile by a process of the run
                continue
            if st.st_uid != euid:
                raise NotOwnerOnly(f"{path} belongs to uid {st.st_uid}, not to this process's uid {euid}")
            if st.st_mode & 0o777 & ~mode:
                try:
                    os.chmod(path, mode)
                except OSError as e:
                    raise NotOwnerOnly(f"{path} cannot be made {mode:o} ({e})") from e

    def leftover_files(self) -> list[Path]:
        """Every file of this run: shared memory under /dev/shm and files under its root."""
        found = [Path(SHM_DIR, n) for n in _listdir(SHM_DIR) if n.startswith(self.file_prefix)]
        for dirpath, _dirs, files in os.walk(self.root_dir):
            found.extend(Path(dirpath, f) for f in files)
        return sorted(found)

    def release(self) -> int:
        """Call after this process's node is gone (``RunId::release`` in Rust).

        Removes the resources of the run's dead nodes; if no live node is left, also the
        run's node-counter segment and its empty directories. Returns the live nodes left.
        """
        config = self.iceoryx_config()
        alive = 0
        for state in iox2.Node.list(iox2.ServiceType.Ipc, config):
            if isinstance(state, iox2.NodeState.Dead):
                try:
                    state._0.try_remove_stale_resources()
                except iox2.NodeCleanupFailure as e:  # another process may be cleaning it
                    log.debug("cleaning a dead node: %s", e)
            else:
                # Undefined or inaccessible nodes may be processes being born: keep the files.
                alive += 1
        if alive == 0:
            # Only the node-id counter is left; a later process of the run recreates it.
            for name in _listdir(SHM_DIR):
                if name.startswith(self.file_prefix) and name.endswith(".global_mgmt"):
                    try:
                        os.unlink(Path(SHM_DIR, name))
                    except FileNotFoundError:
                        pass
            _prune_empty(self.root_dir)
        return alive


def _listdir(path: str) -> list[str]:
    try:
        return os.listdir(path)
    except FileNotFoundError:
        return []


def _prune_empty(directory: Path) -> bool:
    """Remove ``directory`` if it holds nothing but empty directories; never a file."""
    try:
        entries = list(directory.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return False
    empty = True
    for entry in entries:
        if not (entry.is_dir() and not entry.is_symlink() and _prune_empty(entry)):
            empty = False
    if empty:
        try:
            directory.rmdir()
        except OSError:
            return False
    return empty


def check_problem_name(problem: str) -> str:
    """A problem name: like a run id, and short enough for the spec's name field."""
    return check_token("problem name", problem, 31)


@dataclass(frozen=True)
class EnvServiceNames:
    """The service names of one env-server: ``lcrl/<run>/env/<problem>/<role>``."""

    step: str
    spec: str
    status: str
    request_ready: str
    response_ready: str

    @staticmethod
    def of(run: RunId, problem: str) -> "EnvServiceNames":
        check_problem_name(problem)
        base = f"lcrl/{run}/env/{problem}"
        return EnvServiceNames(
            step=f"{base}/step",
            spec=f"{base}/spec",
            status=f"{base}/status",
            request_ready=f"{base}/request-ready",
            response_ready=f"{base}/response-ready",
        )
