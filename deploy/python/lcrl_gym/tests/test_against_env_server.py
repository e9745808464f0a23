"""The package steps the same physics as lcrl: the same resets and actions through lcrl_gym and
through `env-server step` give bit-identical observations, observables, constraint and rewards,
on every problem (north-linac too) and objective, for the single and the vector environment."""

import csv
import io
import os
import subprocess
import tempfile
import unittest
import zlib

import lcrl_gym
import numpy as np
from lcrl_gym import CebafEnv, CebafVectorEnv
from support import as_list, bits, env_server, step_tool


def actions_for(problem, n, rng):
    """In-range and clipped random actions, both ends of the range, and the minimum-heat
    setting (in band, so C(E) = 0 there) and its mirror (far out of band)."""
    best = lcrl_gym.optimum(problem, front=1).min_heat.actions
    return [
        rng.uniform(-1.0, 1.0, n),
        rng.uniform(-1.3, 1.3, n),
        -np.ones(n),
        np.ones(n),
        best,
        -best,
        rng.uniform(-0.2, 0.2, n),
    ]


class AgainstEnvServer(unittest.TestCase):
    def compare_session(self, problem, objective, table=None):
        dim = dict((p[0], p[1]) for p in lcrl_gym.problems())[problem]
        rng = np.random.default_rng(zlib.crc32(f"{problem} {objective}".encode()))
        actions = actions_for(problem, dim, rng)
        state = rng.uniform(-1.0, 1.0, dim)
        # Seeded and unseeded resets, a reset to a state, and a step without a reset (the
        # next one-step episode from the gradients the last one set).
        resets = [{"seed": 11}, {}, {"state": state.tolist()}, None, {"seed": 2**63 + 5}, {}, {}]
        commands = []
        for reset, action in zip(resets, actions):
            if reset is not None:
                commands.append({"reset": reset})
            commands.append({"action": action.tolist()})
        answers = iter(step_tool(problem, objective, commands, table))

        penalised = CebafEnv(problem, objective, table=table)  # margin 0, κ = 1: r + C(E)
        plain = CebafEnv(problem, objective, table=table, penalty_weight=0.0)
        margin, kappa = 0.05, 0.5
        narrowed = CebafEnv(problem, objective, table=table, margin=margin, penalty_weight=kappa)
        envs = (penalised, plain, narrowed)
        lower, upper = penalised.band
        for reset, action in zip(resets, actions):
            if reset is not None:
                want = next(answers)["obs"]
                for env in envs:
                    if "state" in reset:
                        obs, _ = env.reset(options={"state": reset["state"]})
                    else:
                        obs, _ = env.reset(seed=reset.get("seed"))
                    self.assertEqual(bits(obs), bits(want), (problem, objective, reset))
            want = next(answers)
            reward = as_list(want["reward"])
            energy = want["observables"][0]
            for env in envs:
                obs, r, terminated, truncated, info = env.step(action)
                where = (problem, objective, env)
                self.assertEqual(bits(obs), bits(want["next_obs"]), where)
                self.assertEqual(bits(info["observables"]), bits(want["observables"]), where)
                self.assertEqual(
                    bits([info["energy"], info["heat"], info["trip"]]), bits(want["observables"])
                )
                self.assertEqual(bits(info["constraint"]), bits(want["constraint"]), where)
                self.assertEqual(bits(info["objective_reward"]), bits(reward), where)
                self.assertEqual(info["in_band"], lower <= energy <= upper, where)
                self.assertEqual((terminated, truncated), (want["terminated"], want["truncated"]))
                self.assertEqual(np.ndim(r), 0 if objective != "vector" else 1)
            # The penalties, from env-server's numbers: C on the band, C' on the narrowed one.
            c = want["constraint"]
            lo, hi, w = lower + margin, upper - margin, 5.0 * kappa
            c_narrow = -w * (energy - hi) if energy > hi else (-w * (lo - energy) if energy < lo else 0.0)
            for env, extra in ((penalised, c), (plain, None), (narrowed, c_narrow)):
                got = env.step(action)[1]  # the same action again: the same measurement
                expected = reward if extra is None else [x + extra for x in reward]
                self.assertEqual(bits(got), bits(expected), (problem, objective, extra))
        if table is None:
            self.assertEqual(sum(1 for _ in answers), 0)

    def test_every_problem_and_objective_is_bit_identical(self):
        for problem, *_ in lcrl_gym.problems():
            for objective in lcrl_gym.objectives():
                with self.subTest(problem=problem, objective=objective):
                    self.compare_session(problem, objective)

    def test_a_table_of_ones_own_is_used_as_env_server_uses_it(self):
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "8d-edited.csv")
            shipped = subprocess.run(
                [env_server(), "table", "--problem", "8d"], capture_output=True, text=True, check=True
            ).stdout
            rows = list(csv.DictReader(io.StringIO(shipped)))
            rows[0]["length"] = str(float(rows[0]["length"]) * 1.5)
            with open(path, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
                writer.writeheader()
                writer.writerows(rows)
            self.assertNotEqual(CebafEnv("8d", table=path).table_hash, CebafEnv("8d").table_hash)
            for objective in ("heat", "vector"):
                self.compare_session("8d", objective, table=path)

    def test_the_vector_env_steps_each_copy_as_env_server_does(self):
        for problem, dim, *_ in lcrl_gym.problems():
            for objective in ("multi", "vector"):
                num_envs, steps, seed = 3, 3, 40
                rng = np.random.default_rng(7)
                batches = [rng.uniform(-1.2, 1.2, (num_envs, dim)) for _ in range(steps)]
                venv = CebafVectorEnv(num_envs, problem, objective)
                obs, _ = venv.reset(seed=seed)
                # Each copy i: reset(seed + i), then step and reset in the same call.
                answers = []
                for i in range(num_envs):
                    commands = [{"reset": {"seed": seed + i}}]
                    for batch in batches:
                        commands += [{"action": batch[i].tolist()}, {"reset": {}}]
                    answers.append(step_tool(problem, objective, commands))
                self.assertEqual(bits(obs), bits([a[0]["obs"] for a in answers]))
                for t, batch in enumerate(batches):
                    obs, reward, terminated, truncated, info = venv.step(batch)
                    want = [a[1 + 2 * t] for a in answers]
                    after = [a[2 + 2 * t]["obs"] for a in answers]
                    self.assertEqual(bits(info["final_obs"]), bits([w["next_obs"] for w in want]))
                    self.assertEqual(bits(obs), bits(after))
                    self.assertEqual(bits(info["observables"]), bits([w["observables"] for w in want]))
                    self.assertEqual(bits(info["constraint"]), bits([w["constraint"] for w in want]))
                    raw = [as_list(w["reward"]) for w in want]
                    self.assertEqual(bits(info["objective_reward"]), bits(raw))
                    self.assertEqual(
                        bits(reward), bits([[x + w["constraint"] for x in r] for r, w in zip(raw, want)])
                    )
                    self.assertEqual(reward.shape, (num_envs, 2) if objective == "vector" else (num_envs,))
                    self.assertTrue(terminated.all() and not truncated.any())


if __name__ == "__main__":
    unittest.main()
