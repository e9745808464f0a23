"""Many CEBAF environments stepped in one call to Rust: a ``gymnasium.vector.VectorEnv``.

Every CEBAF step ends its episode, so each sub-environment is reset in the same step
(``AutoresetMode.SAME_STEP``): the returned observations are the new episodes' starts, and
``info["final_obs"]`` holds the gradients the step set (what ``CebafEnv.step`` returns).
"""

from __future__ import annotations

import os
from typing import Optional, Sequence, Union

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from lcrl_gym.env import check_render_mode, check_seed, make_simulators, reward_space


class CebafVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of one CEBAF problem; the arguments are :class:`lcrl_gym.CebafEnv`'s.

    ``reset(seed=s)`` seeds sub-environment i with ``s + i`` (a list gives one seed each).
    Step ``info`` holds, for the step just taken, arrays with one row per sub-environment:
    ``observables`` ``(num_envs, 3)``, ``constraint``, ``in_band``, ``objective_reward``, and
    ``final_obs`` ``(num_envs, dim)``; ``final_info`` repeats the measurements, and every key
    has its ``_key`` mask (all True: every sub-environment ends its episode each step).
    Rewards: ``(num_envs,)``, or ``(num_envs, 2)`` for the vector objective.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        problem: str = "8d",
        objective: str = "heat",
        table: Union[str, os.PathLike, None] = None,
        margin: float = 0.0,
        penalty_weight: float = 1.0,
        render_mode: Optional[str] = None,
    ):
        check_render_mode(render_mode)
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.render_mode = None
        self.problem = problem
        self.objective = objective
        self._sim = make_simulators(problem, objective, self.num_envs, table, margin, penalty_weight)
        n = self._sim.dim
        self.single_observation_space = gym.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float64)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float64)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_reward_space = reward_space(self._sim)
        self.reward_dim = self._sim.reward_dim
        self._vector = objective == "vector"
        self._seeded = False
        self._all = np.ones(self.num_envs, dtype=np.bool_)

    def reset(
        self,
        *,
        seed: Union[int, Sequence[Optional[int]], None] = None,
        options: Optional[dict] = None,
    ) -> tuple[np.ndarray, dict]:
        if seed is None or isinstance(seed, (int, np.integer)):
            first = check_seed(seed)
            super().reset(seed=first)
            if first is None and not self._seeded:
                first = int(self.np_random.integers(0, 2**63 - self.num_envs))
            seeds = (
                [None] * self.num_envs
                if first is None
                else [check_seed(first + i) for i in range(self.num_envs)]
            )
        else:
            seeds = [check_seed(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds, got {len(seeds)}")
            super().reset(seed=None)
        if options is not None and options.get("state") is not None:
            raise ValueError("options['state'] is for CebafEnv; a vector environment resets from the ball")
        self._seeded = True
        return self._sim.reset(seeds), {}

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions: expected shape {self.action_space.shape}, got {actions.shape}")
        final_obs, reward, objective_reward, observables, constraint, in_band, obs = self._sim.step(
            actions, True
        )
        measured = {
            "observables": observables,
            "constraint": constraint,
            "in_band": in_band,
            "objective_reward": objective_reward if self._vector else objective_reward[:, 0],
        }
        mask = self._all
        info = dict(measured)
        info.update({f"_{k}": mask for k in measured})
        info["final_obs"] = final_obs
        info["_final_obs"] = mask
        info["final_info"] = {**measured, **{f"_{k}": mask for k in measured}}
        info["_final_info"] = mask
        rewards = reward if self._vector else reward[:, 0]
        terminated = np.ones(self.num_envs, dtype=np.bool_)
        truncated = np.zeros(self.num_envs, dtype=np.bool_)
        return obs, rewards, terminated, truncated, info
