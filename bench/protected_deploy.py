#!/usr/bin/env python3
"""Deploy a trained CEBAF policy on a protected simulator from N in-band starts and print
one row per start: the ramp steps it took, whether every applied step was in band, what
the server refused, the largest change it applied, and the wall time.

Each start is its own `env-server serve --seed K` (a protected simulator starts at an
in-band setting drawn from its seed), with `--max-step-change LIMIT --energy-interlock`,
and one episode of `actor --policy`. Standard library only; run from the repository root
after `cargo build --release`:

    python3 bench/protected_deploy.py RUN_DIR [--problem 8d] [--starts 32] [--limit 0.05]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path("target/release")


def one_start(policy: Path, problem: str, seed: int, limit: float, tmp: Path) -> dict:
    run = f"pd{os.getpid() % 100000}-{seed}"
    stats, log = tmp / f"stats-{seed}.json", tmp / f"deploy-{seed}.csv"
    server = subprocess.Popen(
        [str(BIN / "env-server"), "serve", "--problem", problem, "--run-id", run]
        + ["--seed", str(seed), "--max-step-change", str(limit), "--energy-interlock"]
        + ["--stats-file", str(stats)],
        stderr=subprocess.DEVNULL,
    )
    try:
        began = time.monotonic()
        out = subprocess.run(
            [str(BIN / "actor"), "--policy", str(policy), "--run-id", run, "--problem", problem]
            + ["--episodes", "1", "--log", str(log), "--timeout-s", "20"],
            capture_output=True,
            text=True,
            timeout=600,
        )
        wall = time.monotonic() - began
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=20)
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    record = json.loads(stats.read_text())
    applied = [r for r in rows if r["status"] in ("ramp", "applied")]
    return {
        "seed": seed,
        "exit": out.returncode,
        "reached": sum(r["status"] == "applied" for r in rows),
        "ramp_steps": sum(r["status"] == "ramp" for r in rows),
        "all_in_band": all(r["in_band"] == "1" for r in applied),
        "refused": sum(record["refused"].values()),
        "interlock_trips": record["interlock_trips"],
        "max_change": record["max_step_change_applied"],
        "wall_s": wall,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policy", type=Path, help="a trained run directory (its checkpoint.safetensors)")
    p.add_argument("--problem", default="8d")
    p.add_argument("--starts", type=int, default=32)
    p.add_argument("--limit", type=float, default=0.05, help="--max-step-change of the server")
    a = p.parse_args()
    if not (a.policy / "checkpoint.safetensors").exists():
        print(f"protected_deploy.py: no checkpoint.safetensors in {a.policy}", file=sys.stderr)
        return 2
    print(f"{a.problem}, --max-step-change {a.limit} --energy-interlock, policy {a.policy}")
    print("| start seed | reached | ramp steps | every applied step in band | refused | interlock trips | largest change | wall (s) |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(1, a.starts + 1):
            r = one_start(a.policy, a.problem, seed, a.limit, Path(tmp))
            rows.append(r)
            print(
                f"| {r['seed']} | {r['reached']} | {r['ramp_steps']} | {'yes' if r['all_in_band'] else 'NO'} "
                f"| {r['refused']} | {r['interlock_trips']} | {r['max_change']:.4f} | {r['wall_s']:.2f} |",
                flush=True,
            )
    reached = sum(r["reached"] == 1 and r["exit"] == 0 for r in rows)
    print(
        f"\n{reached} of {len(rows)} starts reached the policy's setting; "
        f"{sum(r['refused'] for r in rows)} refusals; every applied step in band in "
        f"{sum(r['all_in_band'] for r in rows)} of {len(rows)}; ramp steps per start "
        f"{min(r['ramp_steps'] for r in rows)}-{max(r['ramp_steps'] for r in rows)}; "
        f"largest change applied {max(r['max_change'] for r in rows):.4f}"
    )
    return 0 if reached == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
