"""The request logic of an env-server without IPC, as ``EnvService`` in
``env-server/src/serve.rs``: one environment per actor, the protocol's rules in the
documented order, machine protection ahead of the environment, the watchdog, counters.

Protection is the machine's, not the client's. An environment whose class sets
``shared_machine = True`` (the EPICS linac: every actor id drives the one machine) has one
record of when its setting was applied and of its last safe state, whoever moved it. A
state access with ``current_setting(env)`` gives the machine's actual setting, the change
limit's reference; with ``measure(env)`` (the observables where the machine stands) a reset
is measured and interlocked like a step, and a read answers them.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from . import layout as L
from .adapters import Band, EnvRefusal, ObservablesFn, StateAccess
from .layout import Envelope, EnvRequest, EnvResponse, RequestKind, Status
from .protection import Protection, check_measurement

log = logging.getLogger("lcrl_env.service")

ACTOR_IDLE_EVICTION_S = 60.0


@dataclass
class Spec:
    """What the server publishes (the decoded ``EnvSpecMsg``)."""

    problem: str
    objective: str
    obs_dim: int
    action_dim: int
    state_dim: int
    observable_names: list[str]
    objective_names: list[str]
    action_low: list[float]
    action_high: list[float]
    episode_len: int
    band: Band
    table_hash: int
    server_instance: int
    action_tolerance: float
    max_step_change: Optional[float]
    watchdog_s: Optional[float]
    max_change_per_s: Optional[float] = None
    # The energy interlock's margin outside the band; None: off.
    energy_interlock_margin: Optional[float] = None

    def encode(self) -> L.EnvSpecMsg:
        """The fixed layout; refuses anything that does not fit (``LayoutError``)."""
        for what, n, cap in [
            ("obs_dim", self.obs_dim, L.MAX_DIM),
            ("action_dim", self.action_dim, L.MAX_DIM),
            ("state_dim", self.state_dim, L.MAX_DIM),
            ("observables", len(self.observable_names), L.MAX_OBSERVABLES),
            ("objectives", len(self.objective_names), L.MAX_OBJECTIVES),
        ]:
            if n > cap:
                raise L.LayoutError(
                    f"problem {self.problem} has {what} = {n}, more than the lcrl protocol carries ({cap})"
                )
        if not 0 <= self.band.observable < len(self.observable_names):
            raise L.LayoutError(
                f"constraint on observable {self.band.observable} of {len(self.observable_names)}"
            )
        msg = L.EnvSpecMsg()
        msg.protocol_version = L.PROTOCOL_VERSION
        msg.obs_dim = self.obs_dim
        msg.action_dim = self.action_dim
        msg.state_dim = self.state_dim
        msg.observables_len = len(self.observable_names)
        msg.objectives_len = len(self.objective_names)
        msg.episode_len = self.episode_len
        msg.constraint_observable = self.band.observable
        msg.constraint_lower = self.band.lower
        msg.constraint_upper = self.band.upper
        msg.constraint_weight = self.band.weight
        msg.table_hash = self.table_hash & 0xFFFFFFFFFFFFFFFF
        msg.server_instance = self.server_instance
        msg.action_tolerance = self.action_tolerance
        msg.max_step_change = math.inf if self.max_step_change is None else self.max_step_change
        msg.watchdog_ms = 0 if self.watchdog_s is None else max(1, round(self.watchdog_s * 1000))
        L.write_name(msg.problem, "problem", self.problem)
        L.write_name(msg.objective, "objective", self.objective)
        for i, name in enumerate(self.observable_names):
            L.write_name(msg.observable_names[i], "observable name", name)
        for i, name in enumerate(self.objective_names):
            L.write_name(msg.objective_names[i], "objective name", name)
        L.fill(msg.action_low, self.action_low)
        L.fill(msg.action_high, self.action_high)
        msg.max_change_per_s = math.inf if self.max_change_per_s is None else self.max_change_per_s
        msg.energy_interlock_margin = (
            math.inf if self.energy_interlock_margin is None else self.energy_interlock_margin
        )
        return msg


@dataclass
class Counters:
    """The numbers published on ``…/status``."""

    resets_served: int = 0
    steps_served: int = 0
    watchdog_restores: int = 0
    responses: list[int] = field(default_factory=lambda: [0] * L.STATUS_SLOTS)

    def snapshot(self) -> tuple:
        return (self.resets_served, self.steps_served, self.watchdog_restores, tuple(self.responses))


@dataclass
class Plant:
    """What protection remembers of one physical machine, whichever actor moved it."""

    # Current setting in action units: the change limit's reference (when the state
    # access cannot read the machine's own).
    setting: Optional[list[float]] = None
    # When the current setting was applied: the rate limit's reference.
    applied_at: float = 0.0
    # The last measured in-band state: what a fault or the watchdog restores.
    safe_state: Optional[list[float]] = None
    # The watchdog's clock: the last request of any actor driving this machine, and
    # whether one came since the last restore (a silent machine is restored once).
    last_activity: float = 0.0
    armed: bool = False


@dataclass
class Machine:
    """One actor's environment and what the server remembers about it."""

    env: Any
    # The seed of the actor's first reset without one (then None: the stream goes on).
    first_seed: Optional[int]
    plant: Plant = field(default_factory=Plant)
    episode: Optional[int] = None
    done: bool = False
    last_sequence: int = 0
    # (client port id, node id) of the actor id's first client, kept while its node lives.
    owner: Optional[tuple[int, int]] = None
    # The last request of this actor id (the idlest is evicted to make room).
    last_activity: float = 0.0
    # The watchdog restored the machine since the last reset: the episode is void.
    voided: bool = False
    obs: Any = None


def actor_seed(seed: int, actor_id: int) -> int:
    """splitmix64 of the server seed and the actor id, as the Rust server mixes them."""
    m = 0xFFFFFFFFFFFFFFFF
    z = (seed ^ (actor_id * 0x9E3779B97F4A7C15)) & m
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
    return z ^ (z >> 31)


def _floats(x: Any) -> list[float]:
    return [float(v) for v in np.ravel(np.asarray(x, dtype=np.float64))]


class EnvService:
    """Answers requests; never raises on any request content."""

    def __init__(
        self,
        make_env: Callable[[], Any],
        spec: Spec,
        protection: Protection,
        observables: ObservablesFn,
        flatten_obs: Callable[[Any], list[float]],
        state: Optional[Callable[[Any], StateAccess]],
        seed: int = 0,
        max_actors: int = 1024,
        action_dtype: Any = np.float64,
    ) -> None:
        self.make_env = make_env
        self.spec = spec
        self.protection = protection
        self.observables = observables
        self.flatten_obs = flatten_obs
        self.state_factory = state
        self.state: Optional[StateAccess] = None
        self.seed = seed
        self.max_actors = max_actors
        self.action_dtype = action_dtype
        self.machines: dict[int, Machine] = {}
        self.counters = Counters()
        self.started = time.monotonic()
        self.prefix = f"env-server {spec.problem}"
        # The one plant of a shared machine (created with its first environment).
        self.shared_plant: Optional[Plant] = None
        self.interlock_trips = 0
        self.max_step_change_applied = 0.0

    # --- bookkeeping -------------------------------------------------------------------

    def handle(
        self,
        request: EnvRequest,
        now: float,
        origin: tuple[int, int] = (0, 0),
        node_alive: Callable[[int], bool] = lambda _node: True,
    ) -> EnvResponse:
        """Answer one request from ``origin`` (client port id, declared node id; in-process
        callers are all one client) and count it. ``node_alive(node)`` says whether a
        machine's owner still lives when another client asks for its actor id."""
        try:
            response = self._answer(request, now, origin, node_alive)
        except Exception as e:  # a user environment may raise anything: report, never die
            log.exception("environment failed", extra={"actor": request.envelope.actor_id})
            machine = self.machines.get(request.envelope.actor_id)
            if machine is not None:
                machine.done = True
            response = self._refuse(request.envelope, Status.MACHINE_FAULT, f"{type(e).__name__}: {e}")
        status = Status(response.status)  # always one of ours
        self.counters.responses[int(status)] += 1
        count = self.counters.responses[int(status)]
        if status == Status.OK:
            if request.envelope.kind == RequestKind.STEP:
                self.counters.steps_served += 1
            elif request.envelope.kind != RequestKind.READ:
                self.counters.resets_served += 1
        else:
            # Every refusal at debug; at warning the 1st, 2nd, 4th, 8th, … of each kind.
            level = logging.WARNING if count & (count - 1) == 0 else logging.DEBUG
            log.log(
                level,
                "refused: %s",
                L.read_text(response.message),
                extra={"actor": request.envelope.actor_id, "status": status.label, "count": count},
            )
        return response

    def _refuse(self, envelope: Envelope, status: Status, reason: str) -> EnvResponse:
        return L.refusal(envelope, status, f"{self.prefix}: {reason}")

    def status_msg(self, now: float) -> L.EnvStatusMsg:
        msg = L.EnvStatusMsg()
        msg.protocol_version = L.PROTOCOL_VERSION
        msg.actors = min(len(self.machines), 0xFFFFFFFF)
        msg.server_instance = self.spec.server_instance
        msg.uptime_ms = int((now - self.started) * 1000)
        msg.resets_served = self.counters.resets_served
        msg.steps_served = self.counters.steps_served
        msg.watchdog_restores = self.counters.watchdog_restores
        msg.responses[:] = self.counters.responses
        return msg

    # --- the rules, in the order of docs/env-server-protocol.md section 5 -----------------

    def _answer(
        self,
        request: EnvRequest,
        now: float,
        origin: tuple[int, int],
        node_alive: Callable[[int], bool],
    ) -> EnvResponse:
        e = request.envelope
        if e.protocol_version != L.PROTOCOL_VERSION:
            return self._refuse(
                e,
                Status.VERSION_MISMATCH,
                f"speaks lcrl protocol v{L.PROTOCOL_VERSION}, the request v{e.protocol_version}",
            )
        if e.kind not in tuple(RequestKind):
            return self._refuse(e, Status.UNKNOWN_REQUEST, f"unknown request kind {e.kind}")
        if request.len > L.MAX_DIM:
            return self._refuse(
                e,
                Status.WRONG_DIMENSION,
                f"request claims {request.len} values, a request holds at most {L.MAX_DIM}",
            )
        values = list(request.values[: request.len])
        machine = self.machines.get(e.actor_id)
        if machine is None:
            refused = self._make_room(e, now)
            if refused is not None:
                return refused
            machine = self._new_machine(e.actor_id, now)
        if machine.owner is None:
            machine.owner = origin
        elif machine.owner[0] != origin[0]:
            owner_node = machine.owner[1]
            # Node 0 is "not given": such an owner cannot be told alive, so it keeps nothing.
            if owner_node != 0 and node_alive(owner_node):
                return self._refuse(
                    e,
                    Status.ACTOR_IN_USE,
                    f"actor id {e.actor_id} belongs to another client, which is still alive; "
                    "nothing applied (give every actor its own id)",
                )
            # The owner is gone (a restarted actor takes its id back): a new session.
            log.info(
                "the actor's previous client is gone; its machine passes to the new one",
                extra={"actor": e.actor_id},
            )
            machine.owner = origin
            machine.episode = None
            machine.last_sequence = 0
        kind = RequestKind(e.kind)
        if kind == RequestKind.STEP and e.sequence <= machine.last_sequence:
            return self._refuse(
                e,
                Status.OUT_OF_ORDER,
                f"sequence {e.sequence} is not above the actor's previous {machine.last_sequence}",
            )
        machine.last_sequence = e.sequence
        machine.last_activity = now
        machine.plant.last_activity = now
        machine.plant.armed = True
        if kind == RequestKind.STEP:
            return self._step(request, machine, values, now)
        if kind == RequestKind.READ:
            return self._read(e, machine)
        return self._reset(request, machine, kind, values, now)

    def _make_room(self, e: Envelope, now: float) -> Optional[EnvResponse]:
        if len(self.machines) < self.max_actors:
            return None
        idlest = min(self.machines.items(), key=lambda kv: kv[1].last_activity, default=None)
        if idlest is not None and now - idlest[1].last_activity >= ACTOR_IDLE_EVICTION_S:
            log.info("dropping the machine of an idle actor to make room", extra={"actor": idlest[0]})
            self._close(self.machines.pop(idlest[0]))
            return None
        return self._refuse(
            e, Status.TOO_MANY_ACTORS, f"already keeps machines for {len(self.machines)} actors"
        )

    def _new_machine(self, actor_id: int, now: float) -> Machine:
        env = self.make_env()
        machine = Machine(env=env, first_seed=actor_seed(self.seed, actor_id), last_activity=now)
        if getattr(env, "shared_machine", False):
            if self.shared_plant is None:
                self.shared_plant = Plant(applied_at=now)
            machine.plant = self.shared_plant
        self.machines[actor_id] = machine
        log.info("new actor", extra={"actor": actor_id})
        return machine

    @staticmethod
    def _close(machine: Machine) -> None:
        try:
            machine.env.close()
        except Exception as e:  # closing is best effort
            log.warning("closing an environment: %s", e)

    def _state_access(self, env: Any) -> Optional[StateAccess]:
        if self.state_factory is None:
            return None
        if self.state is None:
            self.state = self.state_factory(env)
        return self.state

    def _reference(self, machine: Machine) -> Optional[list[float]]:
        """The setting a move is measured from: the machine's own where it can be read,
        else the last one this server applied."""
        hook = getattr(self._state_access(machine.env), "current_setting", None)
        if hook is not None:
            return _floats(hook(machine.env))
        return machine.plant.setting

    def _measure(self, env: Any) -> Optional[list[float]]:
        """The observables where the machine stands, when the state access can measure."""
        hook = getattr(self._state_access(env), "measure", None)
        return None if hook is None else [float(o) for o in hook(env)]

    def _moved(self, before: Optional[list[float]], after: Optional[list[float]]) -> None:
        if before is not None and after is not None:
            change = max((abs(a - b) for a, b in zip(before, after)), default=0.0)
            self.max_step_change_applied = max(self.max_step_change_applied, change)

    def _interlocked(
        self, e: Envelope, machine: Machine, what: str, measured: list, now: float
    ) -> Optional[EnvResponse]:
        """Check what a move measured; on a fault (the move was applied) restore the last
        safe settings, end the episode and answer MachineFault."""
        band = self.spec.band
        fault = check_measurement(
            measured, band.observable, band.lower, band.upper, self.spec.energy_interlock_margin
        )
        if fault is None:
            return None
        tripped = fault.startswith("energy interlock")
        if tripped:
            self.interlock_trips += 1
        restored = self._restore_safe(machine, now)
        machine.done = True
        machine.episode = None
        status = Status.INTERLOCK_TRIPPED if tripped else Status.MACHINE_FAULT
        return self._refuse(e, status, f"{what}{fault}; {restored}; reset to start a new episode")

    def _read(self, e: Envelope, machine: Machine) -> EnvResponse:
        """Where the machine is and what it measures there; nothing moves."""
        here = self._reference(machine)
        if here is None and machine.obs is not None:
            here = self.flatten_obs(machine.obs)
        if here is None:
            return self._refuse(e, Status.NOT_RESET, "nothing to read: this machine was never reset")
        response = L.answer(e, Status.OK)
        response.obs_len = L.fill(response.obs, here)
        try:
            observables = self._measure(machine.env)
        except EnvRefusal as err:
            return self._refuse(e, err.status, f"read: {err}")
        if observables is not None:
            response.observables_len = L.fill(response.observables, observables)
            response.constraint = self.spec.band.penalty(observables)
        return response

    def _setting_after_reset(self, env: Any, obs: Any) -> Optional[list[float]]:
        access = self._state_access(env)
        hook = getattr(access, "setting_after_reset", None)
        if hook is None:
            return None
        setting = hook(env, obs)
        return None if setting is None else _floats(setting)

    def _reset(
        self, request: EnvRequest, machine: Machine, kind: RequestKind, values: list[float], now: float
    ) -> EnvResponse:
        e = request.envelope
        env = machine.env
        since = now - machine.plant.applied_at
        reference = self._reference(machine)
        if kind == RequestKind.RESET:
            access = self._state_access(env)
            # A random start is known only once applied, so under a change or rate limit it
            # cannot be checked: refused, as any move that may be too far.
            if (
                self.protection.limits_moves
                and reference is not None
                and getattr(access, "setting_of_state", None) is not None
            ):
                return self._refuse(
                    e,
                    Status.CHANGE_LIMITED,
                    "a reset to a random start cannot be checked against the change and rate "
                    "limits before it is applied; nothing applied (read the machine and "
                    "reset_to its setting, then step within the limits)",
                )
            if request.has_seed:
                seed: Optional[int] = int(request.seed)
            elif machine.first_seed is not None:
                # The first reset of an actor draws from its own reproducible stream.
                seed = machine.first_seed
            else:
                seed = None
            machine.first_seed = None
            try:
                obs, _info = env.reset(seed=seed)
            except EnvRefusal as err:
                return self._refused_by_machine(e, machine, err, now)
        else:
            access = self._state_access(env)
            if access is None:
                return self._refuse(
                    e,
                    Status.INVALID_STATE,
                    "this server has no state access (--state) so it cannot reset to a state; "
                    "nothing applied",
                )
            if len(values) != self.spec.state_dim:
                return self._refuse(
                    e,
                    Status.WRONG_DIMENSION,
                    f"the state has {len(values)} components, this machine's has {self.spec.state_dim}",
                )
            if not all(math.isfinite(v) for v in values):
                return self._refuse(e, Status.INVALID_STATE, "the state is not finite; nothing applied")
            setting_of_state = getattr(access, "setting_of_state", None)
            if setting_of_state is not None:
                refused = self.protection.check_move(
                    _floats(setting_of_state(env, values)), reference, since
                )
                if refused is not None:
                    return self._refuse(e, refused.status, f"reset_to: {refused.message}")
            try:
                obs = access.set_state(env, values)
            except EnvRefusal as err:
                return self._refused_by_machine(e, machine, err, now)
            except ValueError as err:
                return self._refuse(e, Status.INVALID_STATE, f"{err}; nothing applied")
        flat = self.flatten_obs(obs)
        machine.obs = obs
        machine.plant.setting = self._setting_after_reset(env, obs)
        machine.plant.applied_at = now
        self._moved(reference, machine.plant.setting)
        access = self._state_access(env)
        # A reset is a move like any other: measured, interlocked, and safe only in band.
        try:
            observables = self._measure(env)
        except EnvRefusal as err:
            return self._refused_by_machine(e, machine, err, now)
        if observables is not None:
            faulted = self._interlocked(e, machine, "reset: ", [("observables", observables)], now)
            if faulted is not None:
                return faulted
            if self.spec.band.contains(observables) and access is not None:
                machine.plant.safe_state = _floats(access.get_state(env))
        elif access is not None:
            # Nothing to measure before a step: the start is what the watchdog can return to.
            machine.plant.safe_state = _floats(access.get_state(env))
        machine.episode = e.episode_id
        machine.done = False
        machine.voided = False
        response = L.answer(e, Status.OK)
        response.obs_len = L.fill(response.obs, flat)
        return response

    def _step(self, request: EnvRequest, machine: Machine, values: list[float], now: float) -> EnvResponse:
        e = request.envelope
        if machine.voided:
            return self._refuse(
                e,
                Status.WATCHDOG_RESTORED,
                "the watchdog returned this machine to its last safe settings after a silence; "
                "reset to start a new episode",
            )
        if machine.episode is None:
            return self._refuse(e, Status.NOT_RESET, "no episode running; reset first")
        if e.episode_id != machine.episode:
            return self._refuse(
                e,
                Status.WRONG_EPISODE,
                f"step for episode {e.episode_id}, the actor's current episode is {machine.episode}",
            )
        reference = self._reference(machine)
        checked = self.protection.check(values, reference, now - machine.plant.applied_at)
        if not isinstance(checked, list):
            return self._refuse(e, checked.status, checked.message)
        # An environment with ``steps_after_end`` (a linac: the next one-step episode starts
        # from the gradients now set, as lcrl's CEBAF env) takes a step after the end too.
        if machine.done and not getattr(machine.env, "steps_after_end", False):
            return self._refuse(e, Status.NOT_RESET, "the episode is over; reset first")
        # Protection passed: only now does the machine move.
        action = np.asarray(checked, dtype=self.action_dtype)
        try:
            next_obs, reward, terminated, truncated, info = machine.env.step(action)
        except EnvRefusal as err:
            return self._refused_by_machine(e, machine, err, now)
        machine.plant.setting = checked
        machine.plant.applied_at = now
        self._moved(reference, checked)
        machine.done = bool(terminated or truncated)
        observables = [float(o) for o in self.observables(machine.obs, action, next_obs, info)]
        machine.obs = next_obs
        if len(observables) != len(self.spec.observable_names):
            machine.done = True
            return self._refuse(
                e,
                Status.MACHINE_FAULT,
                f"the step was applied but the observables function returned {len(observables)} "
                f"values for {len(self.spec.observable_names)} names; reset first",
            )
        rewards = _floats(reward)
        if len(rewards) != len(self.spec.objective_names):
            machine.done = True
            return self._refuse(
                e,
                Status.MACHINE_FAULT,
                f"the step was applied but the environment returned {len(rewards)} rewards for "
                f"the objectives {self.spec.objective_names}; reset first",
            )
        flat = self.flatten_obs(next_obs)
        band = self.spec.band
        constraint = band.penalty(observables)
        measured = [("next_obs", flat), ("reward", rewards), ("observables", observables), ("constraint", [constraint])]
        faulted = self._interlocked(e, machine, "", measured, now)
        if faulted is not None:
            return faulted
        if self.spec.band.contains(observables):
            access = self._state_access(machine.env)
            if access is not None:
                machine.plant.safe_state = _floats(access.get_state(machine.env))
        response = L.answer(e, Status.OK)
        response.obs_len = L.fill(response.obs, flat)
        response.reward_len = L.fill(response.reward, rewards)
        response.observables_len = L.fill(response.observables, observables)
        response.constraint = constraint
        response.terminated = int(bool(terminated))
        response.truncated = int(bool(truncated))
        return response

    def _refused_by_machine(
        self, e: Envelope, machine: Machine, err: EnvRefusal, now: float
    ) -> EnvResponse:
        """The machine itself refused or failed a request (a real machine's adapter raises
        :class:`EnvRefusal`). A fault may have left part of the request applied: the last
        safe settings go back and the episode ends; any other refusal applied nothing."""
        if err.status != Status.MACHINE_FAULT:
            return self._refuse(e, err.status, str(err))
        restored = self._restore_safe(machine, now)
        machine.done = True
        machine.episode = None
        return self._refuse(e, Status.MACHINE_FAULT, f"{err}; {restored}; reset to start a new episode")

    def _put_back(self, machine: Machine, state: list[float], now: float) -> None:
        """Put the machine at ``state``: a restore by the protection itself (the watchdog, or a
        faulty step), not subject to the change and rate limits."""
        access = self._state_access(machine.env)
        if access is None:
            raise RuntimeError("no state access (--state) to restore a machine with")
        obs = access.set_state(machine.env, state)
        machine.obs = obs
        machine.plant.setting = self._setting_after_reset(machine.env, obs)
        machine.plant.applied_at = now

    def _restore_safe(self, machine: Machine, now: float) -> str:
        if machine.plant.safe_state is None:
            return "no safe settings are known to restore"
        try:
            self._put_back(machine, machine.plant.safe_state, now)
        except Exception as err:  # a real machine may refuse; say so loudly
            log.error("restoring the last safe settings failed: %s", err)
            return f"restoring the last safe settings failed: {err}"
        return "the last safe settings are restored"

    def watchdog(self, now: float) -> int:
        """Return every machine silent for the watchdog's time to its last safe settings."""
        silence = self.spec.watchdog_s
        if silence is None:
            return 0
        restored = 0
        # A shared machine is silent when every actor driving it is: restored once, and
        # every episode on it void.
        plants: dict[int, tuple[Plant, list[tuple[int, Machine]]]] = {}
        for actor, machine in self.machines.items():
            plants.setdefault(id(machine.plant), (machine.plant, []))[1].append((actor, machine))
        for plant, members in plants.values():
            if not (plant.armed and now - plant.last_activity >= silence):
                continue
            plant.armed = False
            # Never reset: these actors never moved the machine.
            driving = [(a, m) for a, m in members if m.episode is not None]
            if plant.safe_state is None or not driving:
                continue
            actor, machine = driving[0]
            if self._state_access(machine.env) is None:
                continue
            try:
                self._put_back(machine, plant.safe_state, now)
            except Exception as err:  # a real machine may refuse; say so loudly
                log.error(
                    "watchdog: restoring the last safe settings failed: %s", err, extra={"actor": actor}
                )
                continue
            for _, m in driving:
                m.voided = True
                m.done = False
            restored += 1
            self.counters.watchdog_restores += 1
            log.warning(
                "watchdog: actor silent; its machine is back at its last safe settings",
                extra={
                    "actor": actor,
                    "idle_s": round(now - machine.last_activity, 3),
                    "restores": self.counters.watchdog_restores,
                },
            )
        return restored

    def close(self) -> None:
        for machine in self.machines.values():
            self._close(machine)
        self.machines.clear()

    def record(self) -> dict[str, Any]:
        """What ``--stats-file`` writes: the keys of ``env-server serve --stats-file``."""
        return {
            "steps_applied": self.counters.steps_served,
            "resets_applied": self.counters.resets_served,
            "refused": {
                Status(i).label: n for i, n in enumerate(self.counters.responses) if i != 0 and n > 0
            },
            "interlock_trips": self.interlock_trips,
            "max_step_change_applied": self.max_step_change_applied,
        }

    def summary(self) -> dict[str, Any]:
        refusals = {Status(i).label: n for i, n in enumerate(self.counters.responses) if i != 0 and n > 0}
        return {
            "steps": self.counters.steps_served,
            "resets": self.counters.resets_served,
            "actors": len(self.machines),
            "watchdog_restores": self.counters.watchdog_restores,
            "refusals": sum(refusals.values()),
            "by_kind": refusals,
        }
