"""A toy machine for the Python env-server's tests (``tests/tests/python_env.rs``): two knobs
``a ∈ [-1, 1]²`` whose settings are the observation (as CEBAF's gradients are), an "energy"
``E = 10 + a0 + 2 a1`` that should stay in [9.5, 10.5], reward ``-(a0² + a1²)``, episodes
of 5 steps. With ``nan_above=X`` (``--env-kwargs '{"nan_above": X}'``) the energy reads NaN
once ``a0 > X``: a broken sensor.

``python -m lcrl_env lcrl_knobs:Knobs-v0 --observables lcrl_knobs:observables --state
lcrl_knobs:state --constraint-lower 9.5 --constraint-upper 10.5 …`` with this directory on
``PYTHONPATH``.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import gymnasium as gym
import numpy as np


class Knobs(gym.Env):
    def __init__(self, nan_above: Optional[float] = None) -> None:
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self.knobs = np.zeros(2)
        self.nan_above = nan_above

    def energy(self) -> float:
        if self.nan_above is not None and self.knobs[0] > self.nan_above:
            return math.nan
        return 10.0 + self.knobs[0] + 2.0 * self.knobs[1]

    def reset(self, *, seed: Optional[int] = None, options: Any = None) -> tuple:
        super().reset(seed=seed)
        self.knobs = self.np_random.uniform(-0.1, 0.1, size=2)
        return self.knobs.copy(), {}

    def step(self, action: Any) -> tuple:
        self.knobs = np.asarray(action, dtype=np.float64).copy()
        reward = -float(np.sum(self.knobs**2))
        return self.knobs.copy(), reward, False, False, {"energy": self.energy()}


gym.register("Knobs-v0", entry_point=Knobs, max_episode_steps=5)


def observables(obs: Any, action: Any, next_obs: Any, info: dict) -> list:
    return [info["energy"]]


observables.names = ["energy"]  # type: ignore[attr-defined]


class KnobsState:
    """State access: the state is the knobs' settings."""

    state_dim = 2

    def get_state(self, env: Any) -> list:
        return [float(x) for x in env.unwrapped.knobs]

    def set_state(self, env: Any, state: Sequence[float]) -> Any:
        if any(not -1.0 <= s <= 1.0 for s in state):
            raise ValueError("knob settings must lie in [-1, 1]")
        # Through reset, so that Gymnasium's wrappers (time limit, order) start an episode.
        env.reset()
        env.unwrapped.knobs = np.asarray(state, dtype=np.float64).copy()
        return env.unwrapped.knobs.copy()

    def setting_after_reset(self, env: Any, obs: Any) -> list:
        return [float(x) for x in obs]

    def setting_of_state(self, env: Any, state: Sequence[float]) -> list:
        return [float(x) for x in state]


def state(env: Any) -> KnobsState:
    return KnobsState()
