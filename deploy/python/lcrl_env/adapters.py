"""What the server needs to know about an environment beyond its Gymnasium spaces.

- **Observables** ``(obs, action, next_obs, info) -> sequence of floats``: the quantities the
  constraint ``C(o)`` is computed from (CEBAF: energy, heat, trips; Pendulum: kinetic
  energy). The callable carries its names in a ``names`` attribute, or they are given
  with ``--observable-names``.
- **State access** (optional): ``state_dim``, ``get_state(env)`` and
  ``set_state(env, state) -> obs``, for ``ResetTo`` requests and for the watchdog, which
  puts the machine back at its last safe state. Optionally ``setting_after_reset(env, obs)``:
  the machine's setting in action units right after a reset (the change limit's
  reference); ``None`` when it has none (a pendulum applies no torque before its first step).
- **Presets**: everything above, plus the problem name, constraint band and physics hash,
  for environments lcrl models itself (Gymnasium's ``Pendulum-v1`` = lcrl's ``pendulum``).
"""

from __future__ import annotations

import importlib
import math
import struct
from dataclasses import dataclass
from typing import Any, Callable, Optional, Protocol, Sequence

import numpy as np

ObservablesFn = Callable[[Any, Any, Any, dict], Sequence[float]]


class AdapterError(ValueError):
    """An adapter that cannot be loaded or does not fit the environment."""


class EnvRefusal(Exception):
    """Raised by an environment's ``reset``/``step`` or a state access's ``set_state`` to
    answer the request with ``status`` (a :class:`lcrl_env.layout.Status`) rather than as
    a crash. With ``MACHINE_FAULT`` the server restores the last safe settings (the request
    may have been partly applied); any other status promises nothing was applied."""

    def __init__(self, status: Any, message: str) -> None:
        super().__init__(message)
        self.status = status


class StateAccess(Protocol):
    """Reads and sets an environment's restorable state."""

    state_dim: int

    def get_state(self, env: Any) -> Sequence[float]: ...

    def set_state(self, env: Any, state: Sequence[float]) -> Any: ...


@dataclass(frozen=True)
class Band:
    """``C(o) = 0`` for ``lower <= o[observable] <= upper``, slope ``-weight`` outside."""

    observable: int
    lower: float
    upper: float
    weight: float

    def penalty(self, observables: Sequence[float]) -> float:
        o = observables[self.observable]
        if o > self.upper:
            return -self.weight * (o - self.upper)
        if o < self.lower:
            return -self.weight * (self.lower - o)
        return 0.0

    def contains(self, observables: Sequence[float]) -> bool:
        o = observables[self.observable]
        return math.isfinite(o) and self.lower <= o <= self.upper


def fnv1a(data: bytes, h: int = 0xCBF29CE484222325) -> int:
    """64-bit FNV-1a, the hash lcrl uses for physics parameters."""
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def load(spec: str, what: str) -> Any:
    """Import ``module:attribute`` (``attribute`` may be dotted)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise AdapterError(f"{what} {spec!r}: expected MODULE:NAME, e.g. my_lab.observables:linac")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise AdapterError(f"{what} {spec!r}: cannot import {module_name}: {e}") from e
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as e:
            raise AdapterError(f"{what} {spec!r}: {module_name} has no {attr}") from e
    return obj


def no_observables(obs: Any, action: Any, next_obs: Any, info: dict) -> list[float]:
    """The default without ``--observables``: one observable, always 0, an open band."""
    return [0.0]


no_observables.names = ["none"]  # type: ignore[attr-defined]


class UnwrappedState:
    """State access through ``env.unwrapped.state`` (Gymnasium's classic-control envs).

    ``set_state`` resets the environment first (so its time limit restarts), then writes
    the state and returns ``env.unwrapped._get_obs()`` when it exists, else the state.
    """

    def __init__(self, state_dim: int) -> None:
        self.state_dim = state_dim

    def get_state(self, env: Any) -> list[float]:
        return [float(x) for x in np.ravel(env.unwrapped.state)]

    def set_state(self, env: Any, state: Sequence[float]) -> Any:
        values = np.asarray(state, dtype=np.float64)
        if values.shape != (self.state_dim,) or not np.all(np.isfinite(values)):
            raise ValueError(f"a state of {self.state_dim} finite values is needed")
        env.reset()
        env.unwrapped.state = values
        get_obs = getattr(env.unwrapped, "_get_obs", None)
        return get_obs() if callable(get_obs) else values.copy()

    def setting_after_reset(self, env: Any, obs: Any) -> Optional[list[float]]:
        return None


def unwrapped_state(env: Any) -> UnwrappedState:
    """``--state lcrl_env.adapters:unwrapped_state``: factory taking the (reset) env."""
    state = getattr(env.unwrapped, "state", None)
    if state is None:
        raise AdapterError("the environment has no unwrapped.state to read and set")
    return UnwrappedState(int(np.size(state)))


@dataclass
class Preset:
    """What lcrl knows about an environment it also models itself."""

    problem: str
    objective: str
    observables: ObservablesFn
    observable_names: list[str]
    band: Band
    table_hash: Callable[[Any], int]
    state: Callable[[Any], StateAccess]


# --- Pendulum-v1 = lcrl's `pendulum` (physics/src/pendulum.rs) -------------------------

PENDULUM_T_MAX = 2.0
PENDULUM_WEIGHT = 5.0


def pendulum_observables(obs: Any, action: Any, next_obs: Any, info: dict) -> list[float]:
    """Kinetic energy ``½ I θ̇²`` after the step, ``I = m l² / 3`` (a uniform rod, m = l = 1).

    ``next_obs = [cos θ, sin θ, θ̇]``; Gymnasium returns float32 observations, so this
    agrees with lcrl's own pendulum to float32 rounding (about 1e-7 relative).
    """
    theta_dot = float(next_obs[2])
    return [0.5 * (1.0 / 3.0) * theta_dot * theta_dot]


pendulum_observables.names = ["kinetic_energy"]  # type: ignore[attr-defined]


def pendulum_hash(env: Any) -> int:
    """lcrl's pendulum physics hash, from this environment's own constants: FNV-1a over the
    f64 bits of g, m, l, dt, max_speed, max_torque, T_max and the penalty slope, xor the
    episode length. A Pendulum with other constants gets another hash, and lcrl's learner
    refuses it."""
    u = env.unwrapped
    constants = [u.g, u.m, u.l, u.dt, u.max_speed, u.max_torque, PENDULUM_T_MAX, PENDULUM_WEIGHT]
    h = 0xCBF29CE484222325
    for x in constants:
        h = fnv1a(struct.pack("<d", float(x)), h)
    steps = env.spec.max_episode_steps if env.spec is not None else None
    return h ^ int(steps or 0)


class PendulumState(UnwrappedState):
    """``[θ, θ̇]``; ``set_state`` writes it as Gymnasium's ``reset`` would."""

    def __init__(self) -> None:
        super().__init__(2)


PRESETS: dict[str, Preset] = {
    "Pendulum-v1": Preset(
        problem="pendulum",
        objective="reward",
        observables=pendulum_observables,
        observable_names=["kinetic_energy"],
        band=Band(observable=0, lower=-math.inf, upper=PENDULUM_T_MAX, weight=PENDULUM_WEIGHT),
        table_hash=pendulum_hash,
        state=lambda env: PendulumState(),
    ),
}
