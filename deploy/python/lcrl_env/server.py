"""The iceoryx2 side of the server: the services of ``docs/env-server-protocol.md``
section 2 with the Rust server's settings, and the loop that answers requests until
SIGINT/SIGTERM, then drops every port and the node and releases the run.
"""

from __future__ import annotations

import logging
import signal
import time
from types import FrameType
from typing import Any, Optional

import iceoryx2 as iox2

from . import layout as L
from .run import EnvServiceNames, RunId
from .service import EnvService

log = logging.getLogger("lcrl_env.server")

TICK_S = 0.005
STATUS_PERIOD_S = 1.0
SUMMARY_PERIOD_S = 10.0
MAX_CLIENTS = 256


class ServeError(RuntimeError):
    """The server could not start or keep serving."""


class Termination:
    """SIGINT/SIGTERM set a flag the loop reads; a second signal exits at once.

    iceoryx2 installs its own signal capture lazily, the first time one of its calls looks
    for a signal, and that replaces any handler installed before (a SIGTERM is then lost, or
    kills the process without cleanup; seen here). So, as ``proto/src/signals.rs`` does,
    make iceoryx2 install it now, then take SIGINT and SIGTERM over.
    """

    def __init__(self) -> None:
        self.requested: Optional[str] = None
        waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
        tick = waitset.attach_interval(iox2.Duration.from_secs(3600))
        # A wait set that handles signals looks for one before it waits; timeout 0 returns.
        waitset.wait_and_process_with_timeout(iox2.Duration.from_millis(0))
        del tick, waitset
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: Optional[FrameType]) -> None:
        if self.requested is not None:
            raise SystemExit(128 + signum)
        self.requested = signal.Signals(signum).name


def _service_name(name: str) -> Any:
    try:
        return iox2.ServiceName.new(name)
    except iox2.SemanticStringError as e:
        raise ServeError(f"service name {name!r} is not valid: {e}") from e


class Ports:
    """The node and every port of one env-server; :meth:`close` drops them in order."""

    def __init__(self, run: RunId, names: EnvServiceNames, problem: str) -> None:
        run.own_files()
        self.node = (
            iox2.NodeBuilder.new()
            # Our own handlers decide what a signal means (see Termination).
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .config(run.iceoryx_config())
            .create(iox2.ServiceType.Ipc)
        )
        run.own_files()
        node = self.node
        # open_or_create: actors that outlived a killed server still hold these open.
        step = (
            node.service_builder(_service_name(names.step))
            .request_response(L.EnvRequest, L.EnvResponse)
            .max_servers(1)
            .max_clients(MAX_CLIENTS)
            .max_nodes(MAX_CLIENTS + 2)
            .max_active_requests_per_client(4)
            .max_response_buffer_size(4)
            .open_or_create()
        )
        self.step = step
        try:
            self.server = step.server_builder().create()
        except iox2.ServerCreateError as e:
            if "ExceedsMaxSupportedServers" in repr(e) or "ExceedsMaxSupportedServers" in str(type(e)):
                raise ServeError(f"another env-server already serves problem {problem} in run {run}") from e
            raise
        def latest_value(name: str, payload: Any) -> Any:
            """A publisher whose last message a late subscriber still gets (history 1)."""
            return (
                node.service_builder(_service_name(name))
                .publish_subscribe(payload)
                .history_size(1)
                .subscriber_max_buffer_size(2)
                .max_publishers(1)
                .max_subscribers(MAX_CLIENTS)
                .max_nodes(MAX_CLIENTS + 2)
                .open_or_create()
                .publisher_builder()
                .create()
            )

        self.status_publisher = latest_value(names.status, L.EnvStatusMsg)
        self.spec_publisher = latest_value(names.spec, L.EnvSpecMsg)

        def event(name: str) -> Any:
            return (
                node.service_builder(_service_name(name))
                .event()
                .max_listeners(MAX_CLIENTS)
                .max_notifiers(MAX_CLIENTS)
                .max_nodes(MAX_CLIENTS + 2)
                .open_or_create()
            )

        self.request_ready = event(names.request_ready).listener_builder().create()
        self.response_ready = event(names.response_ready).notifier_builder().create()

    def close(self) -> None:
        """Drop the ports, then the node: iceoryx2 removes their files."""
        self.step = None
        for port in ("response_ready", "request_ready", "spec_publisher", "status_publisher", "server"):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)
        self.node = None


def node_alive(step: Any, node: int) -> bool:
    """Whether node ``node`` (a request's ``client_node`` as one number) has opened the
    step service and is alive, as ``lcrl_proto::client::node_alive``: node 0 (not given)
    never is; one that cannot be told alive or dead, or a failed listing, counts as alive."""
    if node == 0:
        return False
    try:
        states = step.nodes
    except Exception:  # iceoryx2's NodeListFailure and kin: keep the machine with its owner
        return True
    for state in states:
        view = state._0
        if isinstance(state, iox2.NodeState.Alive):
            found, alive = view.id.value, True
        elif isinstance(state, iox2.NodeState.Dead):
            found, alive = view.id.value, False
        else:
            found, alive = view.value, True
        if found == node:
            return alive
    return False


def _origin(active: Any, request: L.EnvRequest) -> tuple[int, int]:
    """(client port id, declared node id) of a received request."""
    origin = active.origin
    client = (origin() if callable(origin) else origin).value
    return client, int(request.client_node[1]) << 64 | int(request.client_node[0])


def serve(run: RunId, service: EnvService, termination: Termination) -> str:
    """Serve ``service`` in ``run`` until a signal; returns why it stopped."""
    spec_msg = service.spec.encode()
    names = EnvServiceNames.of(run, service.spec.problem)
    ports = Ports(run, names, service.spec.problem)
    try:
        # The spec goes out last: once a client has it, every service above exists.
        ports.spec_publisher.send_copy(spec_msg)
        s = service.spec
        log.info(
            "env-server serving",
            extra={
                "run": str(run),
                "problem": s.problem,
                "objective": s.objective,
                "obs_dim": s.obs_dim,
                "action_dim": s.action_dim,
                "state_dim": s.state_dim,
                "max_step_change": s.max_step_change,
                "watchdog_s": s.watchdog_s,
                "table_hash": f"{s.table_hash:016x}",
                "service": names.step,
            },
        )
        return _loop(ports, service, termination)
    finally:
        ports.close()
        del ports


def _loop(ports: Ports, service: EnvService, termination: Termination) -> str:
    tick = TICK_S
    if service.spec.watchdog_s is not None:
        tick = max(0.001, min(TICK_S, service.spec.watchdog_s / 4))
    wait = iox2.Duration.from_secs_f64(tick)
    last_status: Optional[tuple] = None
    last_status_at = 0.0
    last_summary = (time.monotonic(), service.counters.snapshot())
    while termination.requested is None:
        try:
            # Wakes on a client's request-ready notification, or after a tick at worst.
            ports.request_ready.timed_wait(wait)
        except iox2.ListenerWaitError as e:
            if termination.requested is not None:
                break
            log.debug("waiting for requests: %s", e)
        answered = False
        while True:
            active = ports.server.receive()
            if active is None:
                break
            request = active.payload().contents
            response = service.handle(
                request, time.monotonic(), _origin(active, request), lambda node: node_alive(ports.step, node)
            )
            try:
                active.send_copy(response)
            except iox2.SendError as e:  # the client went away after asking
                log.debug("response not delivered: %s", e, extra={"actor": response.envelope.actor_id})
            active.delete()
            answered = True
        if answered:
            ports.response_ready.notify()
        now = time.monotonic()
        service.watchdog(now)
        # Late subscribers get the history only when the publishers update their connections.
        ports.spec_publisher.update_connections()
        ports.status_publisher.update_connections()
        snapshot = service.counters.snapshot()
        if last_status != snapshot or now - last_status_at >= STATUS_PERIOD_S:
            ports.status_publisher.send_copy(service.status_msg(now))
            last_status, last_status_at = snapshot, now
        if now - last_summary[0] >= SUMMARY_PERIOD_S and last_summary[1] != snapshot:
            log.info("served", extra=service.summary())
            last_summary = (now, snapshot)
    return f"termination signal ({termination.requested})"
