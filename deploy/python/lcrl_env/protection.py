"""Machine protection, as ``env-server/src/protection.rs``: the checks every action passes
before it reaches the environment (or a real machine), and the watchdog's memory of the
last safe settings.

- a non-finite component is refused (checked over the whole vector first);
- a component outside ``[low, high]`` by more than the tolerance is refused; within the
  tolerance it is clamped onto the bound, so every applied action lies in its bounds;
- with a change limit, a component further than the limit from the current setting is
  refused (an interlock: nothing is applied, not even a shortened step);
- after a silence the watchdog returns the machine to its last safe settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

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

    @property
    def dim(self) -> int:
        return len(self.low)

    def check(
        self, action: Sequence[float], current: Optional[Sequence[float]] = None
    ) -> "list[float] | Refusal":
        """The action to apply (clamped within the tolerance), or why it is refused.

        ``current`` is the machine's setting now in action units, when it has one.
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
        if self.max_step_change is not None and current is not None:
            limit = self.max_step_change
            for i, (to, frm) in enumerate(zip(applied, current)):
                change = abs(to - frm)
                # A NaN setting refuses rather than passes.
                if math.isnan(change) or change > limit:
                    return Refusal(
                        Status.CHANGE_LIMITED,
                        f"action[{i}] would move from {frm!r} to {to!r}, more than the "
                        f"per-step limit {limit!r}; nothing applied",
                    )
        return applied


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
