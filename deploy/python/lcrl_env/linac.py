"""What the EPICS IOC (``deploy/epics/ioc.py``) and the EPICS env-server
(:mod:`lcrl_env.epics`) both know of a CEBAF linac: the problems' constants, the cavity
table (as ``env-server table`` prints it), the per-cavity formulas, and the PV map.

The problem constants are those of ``physics/src/problem.rs``; ``tests/tests/epics.rs``
compares them with lcrl's own, so a change there that is not made here fails CI.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

from .adapters import fnv1a

# Per-cavity trip-rate constant A of exp(A + B (G - F)), per second (physics/src/cavity.rs).
TRIP_A = -10.268
SECONDS_PER_HOUR = 3600.0
# Penalty slope of the energy band, per MeV (physics/src/problem.rs).
CONSTRAINT_WEIGHT = 5.0
MIN_GRADIENT = {"C20": 3.0, "C50": 3.0, "C75": 5.0, "C100": 5.0}


class LinacError(ValueError):
    """A problem, table or map that cannot be used: the user's to fix (exit 2)."""


@dataclass(frozen=True)
class Problem:
    name: str
    cavities: int
    energy_target: float
    energy_half_width: float
    # (heat W, trip /h) corners of the box that normalises the objectives.
    hv_ref: tuple[float, float]
    hv_ideal: tuple[float, float]

    @property
    def band(self) -> tuple[float, float]:
        return (self.energy_target - self.energy_half_width, self.energy_target + self.energy_half_width)

    def rewards(self, objective: str, heat: float, trip: float) -> list[float]:
        """The objective reward(s) of a measured heat and trip rate, as lcrl's CEBAF env."""
        h = (heat - self.hv_ideal[0]) / (self.hv_ref[0] - self.hv_ideal[0])
        t = (trip - self.hv_ideal[1]) / (self.hv_ref[1] - self.hv_ideal[1])
        return {
            "heat": [-h],
            "trip": [-t],
            "multi": [-0.5 * (h + t)],
            "vector": [-h, -t],
        }[objective]


PROBLEMS = {
    p.name: p
    for p in [
        Problem("8d", 8, 20.08, 0.40, (22.4, 0.05), (20.9, 0.015)),
        Problem("16d", 16, 50.00, 0.60, (100.0, 0.40), (88.0, 0.015)),
        Problem("32d", 32, 120.00, 0.80, (290.0, 0.40), (262.0, 0.01)),
        Problem("north-linac", 197, 1050.00, 2.00, (2800.0, 5.5), (2380.0, 0.5)),
    ]
}
OBJECTIVES = {"heat": ["heat"], "trip": ["trip"], "multi": ["multi"], "vector": ["heat", "trip"]}
OBSERVABLE_NAMES = ["energy", "heat", "trip"]


@dataclass(frozen=True)
class Cavity:
    id: str
    kind: str
    length: float
    shunt_impedance: float
    q0: float
    q_curve: Optional[tuple[float, float, float]]
    trip: Optional[tuple[float, float]]
    max_gradient: float
    min_gradient: float

    def heat(self, g: float) -> float:
        """RF heat, W (physics/src/cavity.rs: Cavity::heat)."""
        q = (
            self.q0
            if self.q_curve is None
            else self.q_curve[0] * g * g + self.q_curve[1] * g + self.q_curve[2]
        )
        return g * g * self.length * 1e12 / (self.shunt_impedance * q)

    def trip_rate(self, g: float) -> float:
        """Trip rate, per hour."""
        if self.trip is None:
            return 0.0
        return SECONDS_PER_HOUR * math.exp(TRIP_A + self.trip[0] * (g - self.trip[1]))

    def gradient(self, a: float) -> float:
        """Normalised action (clipped to [-1, 1]) to gradient, MV/m."""
        a = min(max(a, -1.0), 1.0)
        return (a + 1.0) / 2.0 * (self.max_gradient - self.min_gradient) + self.min_gradient

    def action(self, g: float) -> float:
        return 2.0 * (g - self.min_gradient) / (self.max_gradient - self.min_gradient) - 1.0


@dataclass(frozen=True)
class Table:
    cavities: list[Cavity]
    # FNV-1a of the canonical text: the table hash lcrl's learner checks in its handshake.
    hash: int


def env_server_bin(given: Optional[str]) -> str:
    """lcrl's ``env-server`` binary: ``given``, ``$LCRL_ENV_SERVER``, the checkout's
    ``target/release/env-server``, or the one on PATH."""
    if given:
        return given
    if os.environ.get("LCRL_ENV_SERVER"):
        return os.environ["LCRL_ENV_SERVER"]
    here = Path(__file__).resolve().parents[3] / "target" / "release" / "env-server"
    if here.exists():
        return str(here)
    found = shutil.which("env-server")
    if found is None:
        raise LinacError("no env-server binary: build lcrl (cargo build --release) or give --env-server")
    return found


def load_table(env_server: str, problem: str, table: Optional[str]) -> Table:
    """The problem's cavity table as lcrl reads it: ``env-server table`` checks the file
    with lcrl's own parser and prints its canonical form, whose hash is lcrl's table hash."""
    if problem not in PROBLEMS:
        raise LinacError(f"unknown problem {problem!r}: the CEBAF problems are {', '.join(PROBLEMS)}")
    cmd = [env_server, "table", "--problem", problem] + (["--table", table] if table else [])
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    except OSError as e:
        raise LinacError(f"running {env_server}: {e}") from e
    if out.returncode != 0:
        raise LinacError(f"{' '.join(cmd)} failed: {out.stderr.strip()}")
    text = out.stdout
    cavities = []

    def opt(row: dict, key: str) -> Optional[float]:
        v = row[key].strip()
        return float(v) if v else None

    for row in csv.DictReader(io.StringIO(text)):
        c2, c1, c0 = opt(row, "c2"), opt(row, "c1"), opt(row, "c0")
        slope, offset = opt(row, "trip_slope"), opt(row, "trip_offset")
        ops = opt(row, "ops_gset_max")
        kind = row["type"].strip()
        cavities.append(
            Cavity(
                id=row["cavity_id"].strip(),
                kind=kind,
                length=float(row["length"]),
                shunt_impedance=float(row["shunt_impedance"]),
                q0=float(row["Q0"]),
                q_curve=None if None in (c2, c1, c0) else (c2, c1, c0),
                trip=None if slope is None or offset is None else (slope, offset),
                max_gradient=float(row["max_gset"]) if ops is None else ops,
                min_gradient=MIN_GRADIENT[kind],
            )
        )
    if len(cavities) != PROBLEMS[problem].cavities:
        raise LinacError(f"{problem} has {PROBLEMS[problem].cavities} cavities, the table {len(cavities)}")
    return Table(cavities, fnv1a(text.encode("utf-8")))


# --- the PV map ------------------------------------------------------------------------

CAVITY_FIELDS = ("gset", "gmes", "heat", "trip")
LINAC_FIELDS = ("energy", "mps", "stuck")


@dataclass(frozen=True)
class PvMap:
    """PV names: per cavity (in table order) ``gset``, ``gmes``, ``heat``, ``trip``; per
    linac ``energy``, ``mps`` and ``stuck`` (the IOC's fault switch, for tests)."""

    cavities: list[dict[str, str]]
    linac: dict[str, str]

    def all_names(self) -> list[str]:
        return [c[f] for c in self.cavities for f in CAVITY_FIELDS] + [self.linac[f] for f in LINAC_FIELDS]


def cebaf_name(cavity_id: str, index: int) -> str:
    """``1L10-1`` → ``R1A1``: R (RF), the linac digit, the zone as one character (02–09 as
    digits, 10 on as letters A, B, …) and the cavity in its cryomodule, in the style of
    CEBAF's RF PV names (``R1M1GSET``). Ids of another shape get ``RC<index>``."""
    linac, sep, rest = cavity_id.partition("L")
    zone, dash, cav = rest.partition("-")
    if sep and dash and linac.isdigit() and zone.isdigit() and cav.isdigit() and 2 <= int(zone) <= 35:
        z = int(zone)
        zone_char = str(z) if z < 10 else chr(ord("A") + z - 10)
        return f"R{linac}{zone_char}{cav}"
    return f"RC{index + 1}"


def default_map(table: Table) -> PvMap:
    cavities = []
    for i, c in enumerate(table.cavities):
        base = cebaf_name(c.id, i)
        cavities.append(
            {
                "id": c.id,
                "gset": f"{base}GSET",
                "gmes": f"{base}GMES",
                "heat": f"{base}HEAT",
                "trip": f"{base}TRIP",
            }
        )
    linac = cavities[0]["gset"][:2] if cavities and cavities[0]["gset"][:2] in ("R1", "R2") else "R"
    return PvMap(cavities, {"energy": f"{linac}XEGAIN", "mps": f"{linac}XMPS", "stuck": f"{linac}XSTUCK"})


def load_map(path: Optional[str], table: Table) -> PvMap:
    """The map file (JSON, see docs/epics.md), or the CEBAF-style default for the table."""
    if path is None:
        return default_map(table)
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise LinacError(f"map file {path}: {e}") from e
    if (
        not isinstance(doc, dict)
        or not isinstance(doc.get("cavities"), list)
        or not isinstance(doc.get("linac"), dict)
    ):
        raise LinacError(f"map file {path}: needs a 'linac' object and a 'cavities' list")
    if len(doc["cavities"]) != len(table.cavities):
        raise LinacError(
            f"map file {path}: {len(doc['cavities'])} cavities, the table has {len(table.cavities)}"
        )
    cavities = []
    for i, (entry, cavity) in enumerate(zip(doc["cavities"], table.cavities)):
        if not isinstance(entry, dict):
            raise LinacError(f"map file {path}: cavities[{i}] is not an object")
        if entry.get("id", cavity.id) != cavity.id:
            raise LinacError(
                f"map file {path}: cavities[{i}] is {entry['id']!r}, the table's is {cavity.id!r}"
            )
        missing = [f for f in CAVITY_FIELDS if not isinstance(entry.get(f), str) or not entry[f]]
        if missing:
            raise LinacError(f"map file {path}: cavities[{i}] ({cavity.id}) lacks {', '.join(missing)}")
        cavities.append({"id": cavity.id, **{f: entry[f] for f in CAVITY_FIELDS}})
    linac = doc["linac"]
    missing = [f for f in LINAC_FIELDS if not isinstance(linac.get(f), str) or not linac[f]]
    if missing:
        raise LinacError(f"map file {path}: linac lacks {', '.join(missing)}")
    pv_map = PvMap(cavities, {f: linac[f] for f in LINAC_FIELDS})
    names = pv_map.all_names()
    if len(set(names)) != len(names):
        raise LinacError(f"map file {path}: a PV name appears twice")
    return pv_map


def write_map(pv_map: PvMap) -> str:
    return json.dumps({"linac": pv_map.linac, "cavities": pv_map.cavities}, indent=2) + "\n"


def totals(table: Table, gradients: Sequence[float]) -> tuple[float, float, float]:
    """(energy MeV, heat W, trip /h) of the linac at these gradients, from the formulas."""
    return (
        sum(c.length * g for c, g in zip(table.cavities, gradients)),
        sum(c.heat(g) for c, g in zip(table.cavities, gradients)),
        sum(c.trip_rate(g) for c, g in zip(table.cavities, gradients)),
    )
