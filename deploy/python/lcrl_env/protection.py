"""Machine protection, as ``env-server/src/protection.rs``: the checks every action passes
before it reaches the environment (or a real machine), and the watchdog's memory of the
last safe settings.

- a non-finite component is refused (checked over the whole vector first);
- a component outside ``[low, high]`` by more than the tolerance is refused; within the
  tolerance it is clamped onto the bound, so every applied action lies in its bounds;
- with a change limit, a component further than the limit from the current setting is
  refused (an interlock: nothing is applied, not even a shortened step);
- with a rate limit, a component changing faster than the limit per second, counted from
  when the current setting was applied, is refused the same way;
- resets obey both limits: a reset whose start setting is too far is refused, never ramped
  (see :meth:`Protection.check_move`);
- after a step, a measurement that is not finite, or (with the energy interlock) a
  constrained observable further outside the band than the margin, is a fault
  (:func:`check_measurement`): the server restores the last safe settings;
- after a silence the watchdog returns the machine to its last safe settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

from .layout import Status

DEFAULT_TOLERANCE = 1e-9


class ProtectionError(ValueError):
    """A protection setting that cannot be enforced."""


@dataclass(frozen=True)
class Refusal:
    """Why an action was refused: its status and a message naming the component."""

    status: Status
    message: str


class Protection:
    """The action checks of one machine."""

    def __init__(
        self,
        low: Sequence[float],
        high: Sequence[float],
        tolerance: float = DEFAULT_TOLERANCE,
        max_step_change: Optional[float] = None,
    ) -> None:
        if len(low) != len(high):
            raise ProtectionError(f"action bounds: {len(low)} low and {len(high)} high bounds given")
        for i, (lo, hi) in enumerate(zip(low, high)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ProtectionError(f"action bound {i}: [{lo}, {hi}] is not a finite, non-empty interval")
        if not (math.isfinite(tolerance) and tolerance >= 0.0):
            raise ProtectionError(f"tolerance {tolerance} must be finite and non-negative")
        if max_step_change is not None and not (math.isfinite(max_step_change) and max_step_change > 0.0):
            raise ProtectionError(f"per-step change limit {max_step_change} must be finite and positive")
        self.low = [float(x) for x in low]
        self.high = [float(x) for x in high]
        self.tolerance = float(tolerance)
        self.max_step_change = max_step_change
        self.max_change_per_s: Optional[float] = None

    def with_rate_limit(self, per_s: Optional[float]) -> "Protection":
        """Add a rate limit: no component may change by more than ``per_s × t``, ``t`` the
        seconds since the current setting was applied."""
        if per_s is not None and not (math.isfinite(per_s) and per_s > 0.0):
            raise ProtectionError(f"rate limit {per_s} per second must be finite and positive")
        self.max_change_per_s = per_s
        return self

    @property
    def limits_moves(self) -> bool:
        """Whether a setting may not jump: a change or a rate limit is on."""
        return self.max_step_change is not None or self.max_change_per_s is not None

    def check_move(
        self, to: Sequence[float], current: Optional[Sequence[float]], since: Optional[float]
    ) -> Optional[Refusal]:
        """Why a move of the setting from ``current`` (applied ``since`` seconds ago) to
        ``to`` is refused, or None. Steps and resets both pass here. A move too far is
        refused, not ramped: a ramp would pass through settings nobody asked for, unmeasured
        by the interlock, and under a rate limit would hold the server for seconds; a client
        that wants a far start steps there, every step checked."""
        if current is None:
            return None
        for i, (dst, frm) in enumerate(zip(to, current)):
            change = abs(dst - frm)
            # A NaN setting refuses rather than passes.
            limit = self.max_step_change
            if limit is not None and (math.isnan(change) or change > limit):
                return Refusal(
                    Status.CHANGE_LIMITED,
                    f"action[{i}] would move from {frm!r} to {dst!r}, more than the "
                    f"per-step limit {limit!r}; nothing applied",
                )
            rate = self.max_change_per_s
            if rate is not None and since is not None and (math.isnan(change) or change > rate * since):
                return Refusal(
                    Status.CHANGE_LIMITED,
                    f"action[{i}] would move from {frm!r} to {dst!r} {since * 1000:.1f} ms after "
                    f"the last applied setting, faster than the rate limit {rate!r} per second; "
                    "nothing applied",
                )
        return None

    @property
    def dim(self) -> int:
        return len(self.low)

    def check(
        self,
        action: Sequence[float],
        current: Optional[Sequence[float]] = None,
        since: Optional[float] = None,
    ) -> "list[float] | Refusal":
        """The action to apply (clamped within the tolerance), or why it is refused.

        ``current`` is the machine's setting now in action units, when it has one, applied
        ``since`` seconds ago (no rate limit applies without it).
        """
        if len(action) != self.dim:
            return Refusal(
                Status.WRONG_DIMENSION,
                f"the action has {len(action)} components, this machine takes {self.dim}",
            )
        # Non-finite first, over the whole vector: the most dangerous refusal is the one named.
        for i, value in enumerate(action):
            if not math.isfinite(value):
                return Refusal(
                    Status.NON_FINITE_ACTION,
                    f"action[{i}] = {value!r} is not finite; nothing applied",
                )
        applied = []
        for i, (value, lo, hi) in enumerate(zip(action, self.low, self.high)):
            if value < lo - self.tolerance or value > hi + self.tolerance:
                return Refusal(
                    Status.OUT_OF_RANGE_ACTION,
                    f"action[{i}] = {value!r} is outside [{lo!r}, {hi!r}]; nothing applied",
                )
            applied.append(min(max(value, lo), hi))
        refused = self.check_move(applied, current, since)
        return applied if refused is None else refused


def check_measurement(
    measured: Sequence[Tuple[str, Sequence[float]]],
    observable: int,
    lower: float,
    upper: float,
    interlock_margin: Optional[float],
) -> Optional[str]:
    """Why what a step measured is a fault (a non-finite number; with an interlock margin,
    the band's observable outside ``[lower - margin, upper + margin]``), or None."""
    for what, values in measured:
        for i, value in enumerate(values):
            if not math.isfinite(value):
                return f"the machine measured {what}[{i}] = {value!r}"
    if interlock_margin is not None:
        observables = dict(measured).get("observables", [])
        value = observables[observable] if observable < len(observables) else math.nan
        # A missing observable trips too (NaN fails both comparisons).
        if not (lower - interlock_margin <= value <= upper + interlock_margin):
            return (
                f"energy interlock: the constrained observable is {value!r}, outside the band "
                f"[{lower!r}, {upper!r}] by more than the margin {interlock_margin!r}"
            )
    return None


class SafeSettings:
    """The watchdog's memory of one machine: last activity and the last safe state."""

    def __init__(self, now: float) -> None:
        self.safe_state: Optional[list[float]] = None
        self.last_activity = now
        # Activity since the last restore: a silent machine is restored once, not every tick.
        self.armed = False

    def note_activity(self, now: float) -> None:
        self.last_activity = now
        self.armed = True

    def record_safe(self, state: Sequence[float]) -> None:
        """The machine sits in a safe state now (an episode start, or an in-band step)."""
        self.safe_state = [float(x) for x in state]

    def due(self, silence: float, now: float) -> bool:
        return self.armed and now - self.last_activity >= silence

    def take_restore(self) -> Optional[list[float]]:
        """Disarm; the state to restore (None when no safe state is known)."""
        self.armed = False
        return self.safe_state
