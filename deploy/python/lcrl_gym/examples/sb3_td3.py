"""Stable-Baselines3's TD3 on lcrl's 8-cavity heat problem, scored as lcrl scores its agents.

    pip install stable-baselines3==2.9.2 target/gym-wheels/lcrl_gym-*.whl   # torch comes with it
    python deploy/python/lcrl_gym/examples/sb3_td3.py [--steps 15000] [--seed 0] \
        [--learner target/release/learner]

It trains on `lcrl/CEBAF-8d-heat-v0` with the reward lcrl's TD3 gets on 8d (`r + C'(E)`, the
band narrowed by 0.05 MeV, κ = 1) and the paper authors' toolkit settings that lcrl's TD3 uses
there (256-256 networks, batch 256, learning rate 3e-4 decayed by 0.95 every 1,000 steps,
exploration σ 0.01 decayed likewise, 500 warm-up steps, policy delay 2, target noise 0.2
clipped at 0.5). It then evaluates the deterministic policy on lcrl's 32 evaluation start
states (reset seeds 12345 + i: the very states `learner train` scores on) and prints the mean
heat, the share in band and the gap to the reference optimum's minimum heat.

With `--learner`, it also runs `learner train --serial --agent td3` with the same budget and
seed and prints its summary beside it.
"""

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import lcrl_gym
import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

PROBLEM = "8d"
EVAL_SEED, EVAL_STATES = 12345, 32
DECAY, DECAY_EVERY = 0.95, 1000
LR, SIGMA = 3e-4, 0.01


class DecayExploration(BaseCallback):
    """lcrl's step-wise exploration decay: σ × 0.95 every 1,000 environment steps."""

    def _on_step(self) -> bool:
        if self.num_timesteps % DECAY_EVERY == 0:
            noise = self.model.action_noise
            noise._sigma = noise._sigma * DECAY
        return True


def evaluate(model, env) -> dict:
    heat, inside = [], 0
    for i in range(EVAL_STATES):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        action, _ = model.predict(obs, deterministic=True)
        info = env.step(action)[4]
        heat.append(info["heat"])
        inside += info["in_band"]
    return {"heat": float(np.mean(heat)), "in_band": inside / EVAL_STATES}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--steps", type=int, default=15000, help="environment steps (lcrl's default on CEBAF)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--learner", type=Path, help="lcrl's learner binary, to run its TD3 on the same budget"
    )
    args = parser.parse_args()

    env = gym.make(f"lcrl/CEBAF-{PROBLEM}-heat-v0", margin=0.05, penalty_weight=1.0)
    dim = env.action_space.shape[0]
    steps_total = args.steps

    def lr(progress_remaining: float) -> float:
        done = (1.0 - progress_remaining) * steps_total
        return LR * DECAY ** (done // DECAY_EVERY)

    model = TD3(
        "MlpPolicy",
        env,
        learning_rate=lr,
        buffer_size=1_000_000,
        learning_starts=500,
        batch_size=256,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        action_noise=NormalActionNoise(np.zeros(dim), SIGMA * np.ones(dim)),
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        policy_kwargs={"net_arch": [256, 256]},
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    env.reset(seed=args.seed)
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=DecayExploration())
    wall = time.perf_counter() - start

    best = lcrl_gym.optimum(PROBLEM, front=1).min_heat.heat
    sb3 = evaluate(model, gym.make(f"lcrl/CEBAF-{PROBLEM}-heat-v0"))
    print(f"reference optimum: minimum heat {best:.4f} W in band")
    gap = lcrl_gym.gap(sb3["heat"], best)
    print(
        f"SB3 TD3, {args.steps} steps, seed {args.seed}: heat {sb3['heat']:.4f} W, "
        f"{100 * sb3['in_band']:.0f} % of {EVAL_STATES} in band, gap {gap:.2f} %, {wall:.0f} s"
    )

    if args.learner is not None:
        with tempfile.TemporaryDirectory() as out:
            run = Path(out) / "td3"
            start = time.perf_counter()
            subprocess.run(
                [
                    str(args.learner),
                    "train",
                    "--serial",
                    "--problem",
                    PROBLEM,
                    "--agent",
                    "td3",
                    "--objective",
                    "heat",
                    "--steps",
                    str(args.steps),
                    "--seed",
                    str(args.seed),
                    "--out",
                    str(run),
                ],
                check=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            wall = time.perf_counter() - start
            summary = json.loads((run / "summary.json").read_text())
        final = summary["final_eval"]
        print(
            f"lcrl TD3, {args.steps} steps, seed {args.seed}: heat {final['heat']:.4f} W, "
            f"{100 * final['in_band']:.0f} % of {EVAL_STATES} in band, gap {summary['gap_pct']:.2f} %, "
            f"{wall:.0f} s"
        )


if __name__ == "__main__":
    main()
