#!/usr/bin/env python3
"""The protected-machine grid's table (bench/protected_grid.sh OUT): one row per mode and
problem, the mean over its seeds, with each seed's gap.

    python3 bench/protected_grid_table.py OUT
"""
import json
import re
import sys
from pathlib import Path

MODES = ["unprotected", "protected", "targets-only", "no-filter"]
STATUS = re.compile(r"(\d+) interlock trips \((\d+) after the warm-up\), (\d+) targets moved")


ACTORS = 2


def warmup(config: Path) -> int:
    m = re.search(r"^warmup = (\d+)$", config.read_text(), re.MULTILINE)
    return int(m[1]) if m else 0


def cell(path: Path):
    summary = json.loads((path / "summary.json").read_text())
    trips = after = moved = 0
    actors = path / "actors.log"
    if actors.exists():
        for line in actors.read_text().splitlines():
            m = STATUS.search(line)
            if m:
                trips += int(m[1])
                after += int(m[2])
                moved += int(m[3])
    steps = summary["steps"]
    return {
        "gap": summary["gap_pct"],
        "converged": summary["converged"],
        "machine_steps": summary.get("machine_steps", steps),
        "steps": steps,
        "trips": summary.get("interlock_trips", 0),
        "after": after,
        "moved": moved,
        # Each of run_local.sh's 2 actors draws its own warm-up.
        "warmup": ACTORS * warmup(path / "config.toml"),
    }


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(sys.argv[1])
    print("| mode | problem | seeds | converged | gap to the optimum, % (each seed) | "
          "machine steps per transition | interlock trips per 1,000 transitions "
          "(after the warm-up) | targets moved by the filter, per transition |")
    print("|---|---|---|---|---|---|---|---|")
    for mode in MODES:
        for problem in ["8d", "32d"]:
            cells = sorted((out / mode / problem).glob("seed-*"))
            rows = [cell(c) for c in cells if (c / "summary.json").exists()]
            if not rows:
                continue
            n = len(rows)
            gaps = ", ".join(f"{r['gap']:.2f}" for r in rows)
            mean_gap = sum(r["gap"] for r in rows) / n
            conv = sum(r["converged"] for r in rows)
            per = sum(r["machine_steps"] / r["steps"] for r in rows) / n
            trips = sum(1000 * r["trips"] / r["steps"] for r in rows) / n
            after = sum(1000 * r["after"] / (r["steps"] - r["warmup"]) for r in rows) / n
            moved = sum(r["moved"] / r["steps"] for r in rows) / n
            protected = mode != "unprotected"
            print(
                f"| {mode} | {problem} | {n} | {conv}/{n} | {mean_gap:.2f} ({gaps}) | "
                f"{per:.2f} | "
                + (f"{trips:.1f} ({after:.2f}) | " if protected else "– | ")
                + (f"{100 * moved:.0f} %" if mode in ("protected", "targets-only") else "–")
                + " |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
