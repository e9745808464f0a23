#!/usr/bin/env python3
"""Deploy a trained CEBAF policy on a protected simulator from N in-band starts and print
one row per start: the ramp steps it took, whether every applied step was in band, what
the server refused, the largest change it applied, and the wall time.

Each start is its own `env-server serve --seed K` (a protected simulator starts at an
in-band setting drawn from its seed), with `--max-step-change LIMIT --energy-interlock`,
and one episode of `actor --policy`. With `--epics PYTHON` (8d only) the machine is instead
the caproto IOC (`deploy/epics/ioc.py --start T`, every cavity at T, T drawn uniformly
from the in-band range [-0.04, 0.05]) behind `python -m lcrl_env.epics` with the same
protection, on loopback ports of its own. Standard library only (the IOC needs the venv of
`deploy/python/setup_venv.sh`); run from the repository root after `cargo build --release`:

    python3 bench/protected_deploy.py RUN_DIR [--problem 8d] [--starts 32] [--limit 0.05]
    python3 bench/protected_deploy.py RUN_DIR --epics target/python-venv/bin/python
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path("target/release")


def free_port() -> int:
    """A port free for TCP and UDP on 127.0.0.1 (Channel Access uses both)."""
    while True:
        with socket.socket() as tcp:
            tcp.bind(("127.0.0.1", 0))
            port = tcp.getsockname()[1]
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
                    udp.bind(("127.0.0.1", port))
                return port
            except OSError:
                continue


def epics_env() -> dict:
    """Loopback-only Channel Access on ports of this run's own."""
    server, beacon = str(free_port()), str(free_port())
    env = dict(os.environ)
    env.update(
        EPICS_CA_SERVER_PORT=server,
        EPICS_CAS_INTF_ADDR_LIST="127.0.0.1",
        EPICS_CAS_BEACON_ADDR_LIST="127.0.0.1",
        EPICS_CAS_AUTO_BEACON_ADDR_LIST="NO",
        EPICS_CAS_BEACON_PORT=beacon,
        EPICS_CA_REPEATER_PORT=beacon,
        EPICS_CA_ADDR_LIST="127.0.0.1",
        EPICS_CA_AUTO_ADDR_LIST="NO",
        PYTHONPATH="deploy/python",
        LCRL_ENV_SERVER=str(BIN / "env-server"),
    )
    return env


def start_ioc(python: str, start: float, env: dict) -> subprocess.Popen:
    ioc = subprocess.Popen(
        [python, "deploy/epics/ioc.py", "--problem", "8d", "--settle-ms", "2", "--start", str(start)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    assert ioc.stdout is not None
    for line in ioc.stdout:
        if line.startswith("ioc ready"):
            return ioc
    raise RuntimeError("the IOC did not come up")


def stop(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=20)


def one_start(
    policy: Path, problem: str, seed: int, limit: float, tmp: Path, epics: str | None
) -> dict:
    run = f"pd{os.getpid() % 100000}-{seed}"
    stats, log = tmp / f"stats-{seed}.json", tmp / f"deploy-{seed}.csv"
    protection = ["--max-step-change", str(limit), "--energy-interlock", "--stats-file", str(stats)]
    ioc, env = None, None
    if epics is None:
        server = subprocess.Popen(
            [str(BIN / "env-server"), "serve", "--problem", problem, "--run-id", run]
            + ["--seed", str(seed)]
            + protection,
            stderr=subprocess.DEVNULL,
        )
    else:
        env = epics_env()
        ioc = start_ioc(epics, random.Random(seed).uniform(-0.04, 0.05), env)
        server = subprocess.Popen(
            [epics, "-m", "lcrl_env.epics", "--run-id", run, "--problem", problem] + protection,
            stderr=subprocess.DEVNULL,
            env=env,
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
        stop(server)
        if ioc is not None:
            stop(ioc)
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
    p.add_argument("--epics", metavar="PYTHON", help="deploy through the caproto IOC with this interpreter")
    a = p.parse_args()
    if a.epics is not None and a.problem != "8d":
        print("protected_deploy.py: --epics runs the 8d IOC only", file=sys.stderr)
        return 2
    if not (a.policy / "checkpoint.safetensors").exists():
        print(f"protected_deploy.py: no checkpoint.safetensors in {a.policy}", file=sys.stderr)
        return 2
    machine = "the caproto IOC over Channel Access" if a.epics else "env-server serve"
    print(f"{a.problem} on {machine}, --max-step-change {a.limit} --energy-interlock, policy {a.policy}")
    print("| start seed | reached | ramp steps | every applied step in band | refused | interlock trips | largest change | wall (s) |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(1, a.starts + 1):
            r = one_start(a.policy, a.problem, seed, a.limit, Path(tmp), a.epics)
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
        f"largest change applied {max(r['max_change'] for r in rows):.4f}; wall time of the "
        f"deployment (the actor's run, server and machine already up) "
        f"{min(r['wall_s'] for r in rows):.2f}-{max(r['wall_s'] for r in rows):.2f} s"
    )
    return 0 if reached == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
