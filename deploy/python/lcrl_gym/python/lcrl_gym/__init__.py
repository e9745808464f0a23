"""lcrl's CEBAF linac problems as Gymnasium environments, simulated by lcrl's Rust physics.

Importing the package registers one id per problem and objective,
``lcrl/CEBAF-{problem}-{objective}-v0`` (problem ``8d``, ``16d``, ``32d``, ``north-linac``;
objective ``heat``, ``trip``, ``multi``, ``vector``), each with a single-environment entry
point (:class:`CebafEnv`) and a vector one (:class:`CebafVectorEnv`, for
``gymnasium.make_vec``). :func:`optimum` and :func:`energy_equation` give the yardsticks lcrl
reports against, and :func:`gap` lcrl's gap to the optimum.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Union

import gymnasium as gym
import numpy as np

from lcrl_gym import _core
from lcrl_gym.env import CebafEnv
from lcrl_gym.vector import CebafVectorEnv

__all__ = [
    "CebafEnv",
    "CebafVectorEnv",
    "Configuration",
    "ReferenceOptimum",
    "energy_equation",
    "env_ids",
    "gap",
    "objectives",
    "optimum",
    "problems",
]

PathLike = Union[str, os.PathLike, None]


def problems() -> list:
    """The CEBAF problems: ``[(name, cavities, energy target MeV, band half-width MeV)]``."""
    return list(_core.problems())


def objectives() -> list:
    """The objectives: ``heat``, ``trip``, ``multi``, ``vector``."""
    return list(_core.objectives())


def env_id(problem: str, objective: str) -> str:
    return f"lcrl/CEBAF-{problem}-{objective}-v0"


def env_ids() -> list:
    """Every registered id, problem by problem."""
    return [env_id(p[0], o) for p in problems() for o in objectives()]


@dataclass(frozen=True)
class Configuration:
    """One setting of the linac: heat W, trip /h, energy MeV, gradients MV/m, actions."""

    heat: float
    trip: float
    energy: float
    gradients: np.ndarray
    actions: np.ndarray


@dataclass(frozen=True)
class ReferenceOptimum:
    """What the analytic model allows in the band: as ``env-server optimum`` prints it."""

    problem: str
    band: tuple
    min_heat: Configuration
    min_trip: Configuration
    min_multi: Configuration
    front: np.ndarray  # (points, 2): heat, trip; sorted by heat


def _configuration(c) -> Configuration:
    heat, trip, energy, gradients, actions = c
    return Configuration(heat, trip, energy, np.asarray(gradients), np.asarray(actions))


def optimum(problem: str, table: PathLike = None, front: int = 16) -> ReferenceOptimum:
    """The reference optimum of ``problem`` (its shipped table, or ``table``): minimum heat,
    minimum trip, the multi objective's optimum and a heat-trip front of up to ``front``
    points. It needs the analytic model, which a real machine does not give."""
    band, min_heat, min_trip, min_multi, points = _core.optimum(
        problem, None if table is None else os.fspath(table), int(front)
    )
    return ReferenceOptimum(
        problem,
        band,
        _configuration(min_heat),
        _configuration(min_trip),
        _configuration(min_multi),
        np.asarray(points, dtype=np.float64).reshape(-1, 2),
    )


def energy_equation(problem: str, table: PathLike = None) -> tuple:
    """The exact energy equation ``E = intercept + Σ c_i a_i`` in normalised actions:
    ``(intercept, coefficients)``, the equation Sparse-LC-TD3's learned one is checked
    against."""
    intercept, coefficients = _core.energy_equation(problem, None if table is None else os.fspath(table))
    return intercept, np.asarray(coefficients)


def gap(value: float, best: float) -> float:
    """lcrl's gap to the optimum, %: ``100 (value - best) / |best|``."""
    return 100.0 * (value - best) / max(abs(best), 1e-12)


def _register() -> None:
    for name, *_ in _core.problems():
        for objective in _core.objectives():
            gym.register(
                id=env_id(name, objective),
                entry_point="lcrl_gym.env:CebafEnv",
                vector_entry_point="lcrl_gym.vector:CebafVectorEnv",
                kwargs={"problem": name, "objective": objective},
            )


_register()
