"""Shared by the tests: the Rust tools to compare with, and bit-level comparison of floats."""

import json
import os
import subprocess
import unittest

import numpy as np


def env_server() -> str:
    """The `env-server` binary (tests/tests/python_gym.rs passes target/release's)."""
    path = os.environ.get("LCRL_ENV_SERVER")
    if not path:
        raise unittest.SkipTest(
            "LCRL_ENV_SERVER is not set (run through cargo test -p lcrl-tests --test python_gym)"
        )
    return path


def step_tool(problem, objective, commands, table=None):
    """Run `env-server step` on `commands` (dicts, one JSON line each); its answers."""
    args = [env_server(), "step", "--problem", problem, "--objective", objective]
    if table is not None:
        args += ["--table", str(table)]
    lines = "".join(json.dumps(c) + "\n" for c in commands)
    out = subprocess.run(args, input=lines, capture_output=True, text=True, timeout=60, check=True)
    answers = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(answers) == len(commands), out.stdout + out.stderr
    for answer in answers:
        assert "error" not in answer, answer
    return answers


def bits(values):
    """Floats as their exact bit patterns (so -0.0 differs from 0.0 and nothing is rounded)."""
    return [float(v).hex() for v in np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()]


def as_list(x):
    return x if isinstance(x, list) else [x]
