"""Gymnasium's own checks pass for every registered id, the vector form agrees with Gymnasium's
SyncVectorEnv over single environments, and bad options are refused by name."""

import unittest
import warnings

import gymnasium as gym
import lcrl_gym
import numpy as np
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from lcrl_gym import CebafEnv, CebafVectorEnv
from support import bits

# Gymnasium's passive checker expects a scalar reward; mo-gymnasium's convention (an array,
# with `reward_space`) is what the vector objective asks for.
VECTOR_REWARD_WARNING = "The reward returned by `step()` must be a float"


class GymnasiumChecks(unittest.TestCase):
    def test_every_id_is_registered_and_passes_check_env(self):
        ids = lcrl_gym.env_ids()
        self.assertEqual(len(ids), 16)
        self.assertIn("lcrl/CEBAF-8d-heat-v0", ids)
        self.assertIn("lcrl/CEBAF-north-linac-multi-v0", ids)
        registered = set(gym.registry)
        for env_id in ids:
            with self.subTest(env_id=env_id):
                self.assertIn(env_id, registered)
                env = gym.make(env_id)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    check_env(env.unwrapped)
                messages = [str(w.message) for w in caught]
                if env_id.endswith("-vector-v0"):
                    messages = [m for m in messages if VECTOR_REWARD_WARNING not in m]
                self.assertEqual(messages, [], env_id)
                # Through make's wrappers (the passive checker, order enforcing) as a user has it.
                obs, info = env.reset(seed=0)
                self.assertIn(obs, env.observation_space)
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=".*" + VECTOR_REWARD_WARNING)
                    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
                self.assertIn(obs, env.observation_space)
                self.assertTrue(terminated and not truncated)
                for key in (
                    "observables",
                    "energy",
                    "heat",
                    "trip",
                    "constraint",
                    "in_band",
                    "objective_reward",
                ):
                    self.assertIn(key, info)
                self.assertLessEqual(info["constraint"], 0.0)
                self.assertEqual(info["in_band"], info["constraint"] == 0.0)
                shape = (2,) if env_id.endswith("-vector-v0") else ()
                self.assertEqual(np.shape(reward), shape)
                self.assertEqual(env.unwrapped.reward_space.shape, shape or (1,))
                env.close()

    def test_the_module_prefix_form_of_make_imports_the_package(self):
        env = gym.make("lcrl_gym:lcrl/CEBAF-16d-trip-v0")
        self.assertEqual(env.observation_space.shape, (16,))

    def test_make_vec_matches_gymnasiums_sync_vector_env_bit_for_bit(self):
        # SyncVectorEnv stores scalar rewards only: vector rewards are checked against env-server.
        for env_id in ("lcrl/CEBAF-8d-heat-v0", "lcrl/CEBAF-32d-multi-v0"):
            ours = gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point")
            self.assertIsInstance(ours.unwrapped, CebafVectorEnv)
            sync = gym.make_vec(
                env_id,
                num_envs=4,
                vectorization_mode="sync",
                vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
            )
            a, _ = ours.reset(seed=9)
            b, _ = sync.reset(seed=9)
            self.assertEqual(bits(a), bits(b))
            self.assertIn(a, ours.observation_space)
            ours.action_space.seed(3)
            for _ in range(3):
                actions = ours.action_space.sample()
                oa, ra, ta, tra, ia = ours.step(actions)
                ob, rb, tb, trb, ib = sync.step(actions)
                self.assertEqual(bits(oa), bits(ob))
                self.assertEqual(bits(ra), bits(np.asarray(rb)))
                self.assertEqual(bits(ia["final_obs"]), bits(np.stack(ib["final_obs"])))
                self.assertTrue(ia["_final_obs"].all() and ib["_final_obs"].all())
                self.assertEqual(bits(ia["observables"]), bits(np.stack(ib["final_info"]["observables"])))
                self.assertEqual(list(ia["in_band"]), list(ib["final_info"]["in_band"]))
                self.assertEqual((list(ta), list(tra)), (list(tb), list(trb)))
            # Unseeded resets go on with each copy's generator, as a single env's do.
            self.assertEqual(bits(ours.reset()[0]), bits(sync.reset()[0]))
            ours.close()
            sync.close()

    def test_vector_env_seeds_and_shapes(self):
        venv = CebafVectorEnv(5, "north-linac", "heat")
        self.assertEqual(venv.observation_space.shape, (5, 197))
        obs, _ = venv.reset(seed=[1, 2, 3, 4, 5])
        again, _ = venv.reset(seed=1)
        self.assertEqual(bits(obs), bits(again))
        self.assertNotEqual(bits(obs[0]), bits(obs[1]))
        # Two unseeded vector envs draw their seeds from entropy: different starts.
        first = CebafVectorEnv(2, "8d").reset()[0]
        second = CebafVectorEnv(2, "8d").reset()[0]
        self.assertNotEqual(bits(first), bits(second))
        with self.assertRaisesRegex(ValueError, "expected shape"):
            venv.step(np.zeros((4, 197)))
        with self.assertRaisesRegex(ValueError, r"actions\[2\]\[7\] is not finite"):
            bad = np.zeros((5, 197))
            bad[2, 7] = np.nan
            venv.step(bad)
        with self.assertRaisesRegex(ValueError, "expected 5 seeds"):
            venv.reset(seed=[1, 2])

    def test_bad_options_are_refused_by_name(self):
        cases = [
            (dict(problem="9d"), "unknown problem '9d'"),
            (dict(problem="pendulum"), "pendulum"),
            (dict(objective="reward"), 'unknown objective "reward"'),
            (dict(render_mode="human"), "render_mode must be None"),
            (dict(margin=0.5), "margin 0.5 leaves no band"),
            (dict(margin=-0.1), "margin must be a finite, non-negative"),
            (dict(margin=float("nan")), "margin must be a finite, non-negative"),
            (dict(penalty_weight=-1.0), "penalty_weight must be"),
            (dict(table="/nonexistent/table.csv"), "/nonexistent/table.csv"),
        ]
        for kwargs, message in cases:
            with self.subTest(kwargs=kwargs):
                with self.assertRaisesRegex(ValueError, message):
                    CebafEnv(**kwargs)

    def test_bad_steps_and_resets_are_refused_without_stepping(self):
        env = CebafEnv("8d")
        with self.assertRaisesRegex(RuntimeError, "step before reset"):
            env.step(np.zeros(8))
        env.reset(seed=1)
        with self.assertRaisesRegex(ValueError, r"actions\[0\]\[3\] is not finite"):
            env.step([0, 0, 0, np.inf, 0, 0, 0, 0])
        with self.assertRaisesRegex(ValueError, "expected shape"):
            env.step(np.zeros(7))
        with self.assertRaisesRegex(ValueError, r"state\[1\] = 1.5 is outside"):
            env.reset(options={"state": [0, 1.5, 0, 0, 0, 0, 0, 0]})
        with self.assertRaisesRegex(ValueError, "seed must be in"):
            env.reset(seed=-1)
        # The refusals changed nothing: the episode from reset(seed=1) goes on as a fresh one.
        fresh = CebafEnv("8d")
        self.assertEqual(bits(env.reset(seed=1)[0]), bits(fresh.reset(seed=1)[0]))

    def test_a_table_of_the_wrong_size_is_refused(self):
        import subprocess
        import tempfile

        from support import env_server

        with tempfile.NamedTemporaryFile("w", suffix=".csv") as f:
            f.write(
                subprocess.run(
                    [env_server(), "table", "--problem", "16d"], capture_output=True, text=True, check=True
                ).stdout
            )
            f.flush()
            with self.assertRaisesRegex(ValueError, "has 16 cavities, problem 8d has 8"):
                CebafEnv("8d", table=f.name)
            self.assertEqual(CebafEnv("16d", table=f.name).table_hash, CebafEnv("16d").table_hash)


if __name__ == "__main__":
    unittest.main()
