"""The CEBAF linac as a Gymnasium environment, stepped by lcrl's Rust simulator.

An action sets every cavity's gradient at once (normalised to [-1, 1], clipped), the step
measures energy E, heat H and trip rate T, and the episode ends: ``terminated`` is always
True. ``reset`` draws the gradients uniformly from the unit ball, as lcrl does.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Union

import gymnasium as gym
import numpy as np

from lcrl_gym import _core

# Gymnasium seeds are non-negative ints; the simulator's generator takes 64 bits.
_SEED_LIMIT = 2**64


def check_render_mode(render_mode: Optional[str]) -> None:
    """The CEBAF environments draw nothing: only ``render_mode=None`` is accepted."""
    if render_mode is not None:
        raise ValueError(
            f"render_mode must be None (the CEBAF environments do not render), got {render_mode!r}"
        )


def check_seed(seed: Optional[int]) -> Optional[int]:
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if not 0 <= int(seed) < _SEED_LIMIT:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return int(seed)


def make_simulators(
    problem: str,
    objective: str,
    num_envs: int,
    table: Union[str, os.PathLike, None],
    margin: float,
    penalty_weight: float,
) -> _core.Simulators:
    # Construction seeds are placeholders: the first reset seeds every generator.
    return _core.Simulators(
        problem,
        objective,
        [0] * num_envs,
        table=None if table is None else os.fspath(table),
        margin=float(margin),
        penalty_weight=float(penalty_weight),
    )


def reward_space(sim: _core.Simulators) -> gym.spaces.Box:
    """mo-gymnasium's ``reward_space``: one component per objective (vector: heat, trip)."""
    return gym.spaces.Box(-np.inf, np.inf, shape=(sim.reward_dim,), dtype=np.float64)


class CebafEnv(gym.Env):
    """One CEBAF problem under one objective.

    Args:
        problem: ``8d``, ``16d``, ``32d`` or ``north-linac``.
        objective: ``heat`` (``-Ĥ``), ``trip`` (``-T̂``), ``multi`` (``-(Ĥ + T̂)/2``) or
            ``vector`` (``[-Ĥ, -T̂]``, an array: mo-gymnasium's convention, with
            ``reward_space``).
        table: a cavity table CSV of the problem's size instead of the shipped one.
        margin: MeV by which the band is narrowed on each side in the reward's penalty.
        penalty_weight: κ in the reward ``r + κ C'(E)`` (lcrl's TD3 reward); 0 leaves the
            objective reward alone (for constrained-RL methods that read ``info``).
        render_mode: only ``None``: the linac has nothing to draw.

    ``info`` of a step: ``observables`` ``[E, H, T]``, ``energy``, ``heat``, ``trip``,
    ``constraint`` (C(E) on the true band, weight 5, never positive), ``in_band`` and
    ``objective_reward`` (the reward without the penalty).
    ``reset(options={"state": gradients})`` starts from given normalised gradients.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        problem: str = "8d",
        objective: str = "heat",
        table: Union[str, os.PathLike, None] = None,
        margin: float = 0.0,
        penalty_weight: float = 1.0,
        render_mode: Optional[str] = None,
    ):
        check_render_mode(render_mode)
        self.render_mode = None
        self.problem = problem
        self.objective = objective
        self._sim = make_simulators(problem, objective, 1, table, margin, penalty_weight)
        n = self._sim.dim
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float64)
        self.reward_space = reward_space(self._sim)
        self.reward_dim = self._sim.reward_dim
        self._vector = objective == "vector"
        self._seeded = False

    @property
    def band(self) -> tuple:
        """The energy band ``(E_min, E_max)``, MeV."""
        return self._sim.band

    @property
    def table_hash(self) -> int:
        """Hash of the cavity table (as in an lcrl run's spec)."""
        return self._sim.table_hash

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None) -> tuple[np.ndarray, dict]:
        rust_seed = check_seed(seed)
        super().reset(seed=seed)
        state = None if options is None else options.get("state")
        if state is not None:
            state = np.ascontiguousarray(state, dtype=np.float64)
            return self._sim.reset_to(0, state), {}
        if rust_seed is None and not self._seeded:
            # Never seeded: draw the simulator's seed from Gymnasium's (entropy-seeded) generator.
            rust_seed = int(self.np_random.integers(0, 2**63))
        self._seeded = True
        return self._sim.reset([rust_seed])[0], {}

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action: expected shape {self.action_space.shape}, got {action.shape}")
        next_obs, reward, objective_reward, observables, constraint, in_band, _ = self._sim.step(
            action.reshape(1, -1), False
        )
        o = observables[0]
        info = {
            "observables": o,
            "energy": float(o[0]),
            "heat": float(o[1]),
            "trip": float(o[2]),
            "constraint": float(constraint[0]),
            "in_band": bool(in_band[0]),
            "objective_reward": objective_reward[0] if self._vector else float(objective_reward[0, 0]),
        }
        r = reward[0] if self._vector else float(reward[0, 0])
        return next_obs[0], r, True, False, info
