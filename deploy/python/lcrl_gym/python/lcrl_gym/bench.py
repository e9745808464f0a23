"""Steps per second of the package beside lcrl's own in-process step:

    python -m lcrl_gym.bench [--steps N] [--num-envs K] [--problems 8d,north-linac]

Each row times one-step episodes (a reset, then a step with a uniform random action drawn
beforehand): the Rust simulator in-process (`CebafEnv::reset` + `Env::step`, no Python), the
Python `CebafEnv`, the same through `gymnasium.make`'s wrappers, and `CebafVectorEnv` with K
copies (one Rust call per K steps; its steps/s counts every copy's). Prints a Markdown table.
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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50_000, help="steps per single-environment row")
    parser.add_argument("--num-envs", type=int, default=256, help="copies in the vector environment")
    parser.add_argument("--problems", default="8d,north-linac")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"lcrl_gym steps/s, Python {platform.python_version()}, {args.steps} steps per row, "
          f"vector: {args.num_envs} copies")
    print()
    print("| problem | Rust in-process | CebafEnv | gymnasium.make | CebafVectorEnv |")
    print("|---|---|---|---|---|")
    for problem in args.problems.split(","):
        dim = dict((p[0], p[1]) for p in lcrl_gym.problems())[problem]
        actions = rng.uniform(-1.0, 1.0, (args.steps, dim))
        rust = args.steps / _core.time_rust_steps(problem, "heat", args.steps)
        env = CebafEnv(problem)
        env.reset(seed=0)
        single = args.steps / time_single(env, actions)
        made = gym.make(f"lcrl/CEBAF-{problem}-heat-v0")
        made.reset(seed=0)
        wrapped = args.steps / time_single(made, actions)
        iters = max(1, args.steps // args.num_envs)
        batches = rng.uniform(-1.0, 1.0, (iters, args.num_envs, dim))
        venv = CebafVectorEnv(args.num_envs, problem)
        vector = iters * args.num_envs / time_vector(venv, batches)
        print(f"| {problem} | {rust:,.0f} | {single:,.0f} | {wrapped:,.0f} | {vector:,.0f} |")


if __name__ == "__main__":
    main()
