"""The reference optimum and the exact energy equation, as Python functions, are lcrl's: the
optimum is bit for bit `env-server optimum`'s, and the equation gives every step's energy."""

import json
import subprocess
import unittest

import lcrl_gym
import numpy as np
from lcrl_gym import CebafEnv
from support import bits, env_server


class Yardsticks(unittest.TestCase):
    def test_optimum_is_env_servers_bit_for_bit(self):
        for problem, *_ in lcrl_gym.problems():
            with self.subTest(problem=problem):
                out = subprocess.run(
                    [env_server(), "optimum", "--problem", problem, "--front", "8"],
                    capture_output=True,
                    text=True,
                    check=True,
                    timeout=60,
                ).stdout
                want = json.loads(out)
                got = lcrl_gym.optimum(problem, front=8)
                self.assertEqual(got.problem, problem)
                self.assertEqual(bits(got.band), bits(want["band"]))
                for key in ("min_heat", "min_trip", "min_multi"):
                    c, w = getattr(got, key), want[key]
                    self.assertEqual(
                        bits([c.heat, c.trip, c.energy]), bits([w["heat"], w["trip"], w["energy"]])
                    )
                    self.assertEqual(bits(c.gradients), bits(w["gradients"]))
                    self.assertEqual(bits(c.actions), bits(w["actions"]))
                self.assertEqual(bits(got.front), bits(want["front"]))
                self.assertEqual(got.front.shape[1], 2)
                # The minimum-heat setting, stepped, measures the optimum's heat, in band.
                env = CebafEnv(problem)
                env.reset(seed=0)
                info = env.step(got.min_heat.actions)[4]
                self.assertEqual(bits(info["heat"]), bits(got.min_heat.heat))
                self.assertTrue(info["in_band"])

    def test_energy_equation_gives_every_steps_energy(self):
        rng = np.random.default_rng(5)
        for problem, dim, target, _ in lcrl_gym.problems():
            with self.subTest(problem=problem):
                intercept, coefficients = lcrl_gym.energy_equation(problem)
                self.assertEqual(coefficients.shape, (dim,))
                self.assertTrue((coefficients > 0).all())
                env = CebafEnv(problem)
                env.reset(seed=1)
                for _ in range(20):
                    a = rng.uniform(-1.0, 1.0, dim)
                    energy = env.step(a)[4]["energy"]
                    self.assertAlmostEqual(intercept + coefficients @ a, energy, delta=1e-9 * target)
        # The paper's 8D equation: E = 20.03 + 0.69 a0 + 1.48 a1 + ... + 1.29 a7.
        intercept, coefficients = lcrl_gym.energy_equation("8d")
        self.assertAlmostEqual(intercept, 20.03, places=9)
        np.testing.assert_allclose(coefficients, [0.69, 1.48, 1.55, 0.74, 0.25, 1.13, 0.90, 1.29], atol=0.005)

    def test_gap_is_lcrls(self):
        best = lcrl_gym.optimum("8d", front=1).min_heat.heat
        self.assertEqual(lcrl_gym.gap(best, best), 0.0)
        self.assertAlmostEqual(lcrl_gym.gap(1.1 * best, best), 10.0, places=9)


if __name__ == "__main__":
    unittest.main()
