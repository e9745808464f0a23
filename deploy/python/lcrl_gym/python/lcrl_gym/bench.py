"""Steps per second of the package beside lcrl's own in-process step:

    python -m lcrl_gym.bench [--steps N] [--num-envs K] [--problems 8d,north-linac]

Each row times one-step episodes (a reset, then a step with a uniform random action drawn
beforehand): the Rust simulator in-process (`CebafEnv::reset` + `Env::step`, no Python), the
Python `CebafEnv`, the same through `gymnasium.make`'s wrappers, and `CebafVectorEnv` with K
copies (one Rust call per K steps; its steps/s counts every copy's). Each cell is the best of
R runs (`--repeat`), so that other work on the machine shows less. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np

import lcrl_gym
from lcrl_gym import CebafEnv, CebafVectorEnv, _core


def time_single(env, actions) -> float:
    start = time.perf_counter()
    for a in actions:
        env.reset()
        env.step(a)
    return time.perf_counter() - start


def time_vector(venv, batches) -> float:
    venv.reset(seed=0)
    start = time.perf_counter()
    for batch in batches:
        venv.step(batch)  # resets every copy in the same call
    return time.perf_counter() - start


def best(repeat: int, timed, *args) -> float:
    """The shortest of `repeat` timings `timed(*args)`, seconds."""
    return min(timed(*args) for _ in range(repeat))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=50_000, help="steps per single-environment row")
    parser.add_argument("--num-envs", type=int, default=256, help="copies in the vector environment")
    parser.add_argument("--problems", default="8d,north-linac")
    parser.add_argument("--repeat", type=int, default=3, help="runs per cell; the best is printed")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print(
        f"lcrl_gym steps/s, Python {platform.python_version()}, {args.steps} steps per row, "
        f"vector: {args.num_envs} copies, best of {args.repeat}"
    )
    print()
    print("| problem | Rust in-process | CebafEnv | gymnasium.make | CebafVectorEnv |")
    print("|---|---|---|---|---|")
    for problem in args.problems.split(","):
        dim = dict((p[0], p[1]) for p in lcrl_gym.problems())[problem]
        actions = rng.uniform(-1.0, 1.0, (args.steps, dim))
        iters = max(1, args.steps // args.num_envs)
        batches = rng.uniform(-1.0, 1.0, (iters, args.num_envs, dim))
        env = CebafEnv(problem)
        env.reset(seed=0)
        made = gym.make(f"lcrl/CEBAF-{problem}-heat-v0")
        made.reset(seed=0)
        venv = CebafVectorEnv(args.num_envs, problem)

        rust = args.steps / best(args.repeat, _core.time_rust_steps, problem, "heat", args.steps)
        single = args.steps / best(args.repeat, time_single, env, actions)
        wrapped = args.steps / best(args.repeat, time_single, made, actions)
        vector = iters * args.num_envs / best(args.repeat, time_vector, venv, batches)
        print(f"| {problem} | {rust:,.0f} | {single:,.0f} | {wrapped:,.0f} | {vector:,.0f} |")


if __name__ == "__main__":
    main()
