"""The EPICS env-server: lcrl's protocol on one side (iceoryx2, as ``python -m lcrl_env``),
Channel Access on the other (caproto's threading client), for a CEBAF linac whose cavities
are process variables (``deploy/epics/ioc.py``, or a real machine's IOCs).

A step, after machine protection passed (the same :class:`~lcrl_env.service.EnvService`
and :class:`~lcrl_env.protection.Protection` as every lcrl_env server): writes every
cavity's gradient setpoint, waits until every readback is within ``--readback-tolerance``
of its setpoint (or ``--settle-timeout-ms``), then reads heat, trip, energy and the
machine-protection status from their PVs. A timeout, a disconnected PV, a bad readback
(not finite) or a protection status other than 0 is answered ``MachineFault``, and the last
safe setting is written back. ``--read-only`` reads and never writes: resets report where
the machine is, steps and reset_to are refused (``ChangeLimited``).

    python -m lcrl_env.epics --run-id R --problem 8d [--map FILE] [--read-only] [protection]
    python -m lcrl_env.epics --bench 200 --problem 8d     (the step round trip over CA)

See docs/epics.md.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import sys
import threading
import time
from typing import Any, Optional, Sequence

import numpy as np

from . import cli, logs
from . import linac as lin
from .adapters import Band, EnvRefusal
from .layout import LayoutError, Status
from .protection import Protection, ProtectionError
from .run import BadName, RunId, check_problem_name
from .service import EnvService, Spec

log = logging.getLogger("lcrl_env.epics")


class MachineLink:
    """Channel Access to one linac: every PV of the map connected once, readbacks
    monitored; shared by every actor's environment (there is one machine)."""

    def __init__(self, table: lin.Table, pv_map: lin.PvMap, connect_timeout: float, timeout: float) -> None:
        from caproto.threading.client import Context

        self.table = table
        self.map = pv_map
        self.timeout = timeout
        self.n = len(table.cavities)
        self.ctx = Context()
        self.cond = threading.Condition()
        self.readbacks: list[float] = [math.nan] * self.n
        self.lost: set[str] = set()
        self.closing = False
        names = pv_map.all_names()
        self.pvs = dict(zip(names, self.ctx.get_pvs(*names, timeout=timeout)))
        deadline = time.monotonic() + connect_timeout
        for name, pv in self.pvs.items():
            try:
                pv.wait_for_connection(timeout=max(0.01, deadline - time.monotonic()))
            except TimeoutError as e:
                self.ctx.disconnect()
                raise ConnectionError(f"PV {name} did not connect within {connect_timeout} s") from e
        for pv in self.pvs.values():
            pv.connection_state_callback.add_callback(self._connection)
        self.subs = []
        # caproto holds callbacks weakly: these references keep them alive.
        self.callbacks = []
        for i, c in enumerate(pv_map.cavities):
            sub = self.pvs[c["gmes"]].subscribe(data_type="native")
            callback = (lambda i: lambda _sub, response: self._readback(i, response))(i)
            self.callbacks.append(callback)
            sub.add_callback(callback)
            self.subs.append(sub)
        # The first monitor event carries the current readback.
        with self.cond:
            self.cond.wait_for(lambda: not any(math.isnan(r) for r in self.readbacks), timeout)

    def _connection(self, pv: Any, state: str) -> None:
        if self.closing:
            return
        with self.cond:
            if state == "connected":
                if pv.name in self.lost:
                    self.lost.discard(pv.name)
                    if not self.lost:
                        log.warning("the IOC is back: every PV connected again")
            elif pv.name not in self.lost:
                if not self.lost:
                    log.warning("the IOC is gone: PV %s disconnected", pv.name)
                self.lost.add(pv.name)
            self.cond.notify_all()

    def _readback(self, i: int, response: Any) -> None:
        with self.cond:
            self.readbacks[i] = float(response.data[0])
            self.cond.notify_all()

    def _fault(self, what: str) -> EnvRefusal:
        return EnvRefusal(Status.MACHINE_FAULT, what)

    def _check_connected(self) -> None:
        with self.cond:
            if self.lost:
                raise self._fault(
                    f"the IOC is disconnected ({len(self.lost)} PVs, e.g. {sorted(self.lost)[0]})"
                )

    def read(self, names: Sequence[str]) -> list[float]:
        """The values of ``names``, read now (all requests out before the first answer)."""
        self._check_connected()
        got: dict[str, float] = {}
        done = threading.Event()

        def answer(name: str, response: Any) -> None:
            got[name] = float(response.data[0])
            if len(got) == len(names):
                done.set()

        # caproto holds callbacks weakly: this list keeps them until every answer is in.
        callbacks = [(lambda name: lambda response: answer(name, response))(name) for name in names]
        try:
            # Every request goes out before the first answer is back.
            for name, callback in zip(names, callbacks):
                self.pvs[name].read(wait=False, callback=callback, timeout=self.timeout)
        except Exception as e:  # caproto raises several kinds for a lost circuit
            raise self._fault(f"reading the observables failed: {type(e).__name__}: {e}") from e
        if not done.wait(self.timeout):
            missing = [n for n in names if n not in got]
            raise self._fault(f"no answer from {missing[0]} within {self.timeout} s")
        return [got[n] for n in names]

    def setpoints(self) -> list[float]:
        return self.read([c["gset"] for c in self.map.cavities])

    def readback_now(self) -> list[float]:
        self._check_connected()
        with self.cond:
            return list(self.readbacks)

    def apply(self, gradients: Sequence[float], tolerance: float, settle: float) -> list[float]:
        """Write the setpoints and wait for the readbacks; the readbacks."""
        self._check_connected()
        try:
            for c, g in zip(self.map.cavities, gradients):
                # No write callback: the readbacks are the confirmation (a refused write
                # times out as a cavity that does not follow).
                self.pvs[c["gset"]].write([float(g)], wait=False)
        except Exception as e:
            raise self._fault(f"writing the setpoints failed: {type(e).__name__}: {e}") from e
        deadline = time.monotonic() + settle

        def settled() -> bool:
            return bool(self.lost) or all(abs(r - g) <= tolerance for r, g in zip(self.readbacks, gradients))

        with self.cond:
            self.cond.wait_for(settled, max(0.0, deadline - time.monotonic()))
            readbacks = list(self.readbacks)
        self._check_connected()
        for c, r, g in zip(self.map.cavities, readbacks, gradients):
            if not math.isfinite(r):
                raise self._fault(f"bad readback: {c['gmes']} reads {r!r}")
            if abs(r - g) > tolerance:
                raise self._fault(
                    f"cavity {c['id']}: {c['gmes']} reads {r:.4f} MV/m, setpoint {g:.4f}, not within "
                    f"{tolerance} after {settle * 1000:.0f} ms"
                )
        return readbacks

    def measure(self) -> tuple[list[float], float]:
        """Observables [energy, heat, trip] (heat and trip summed over the cavities) and the
        protection status."""
        cav = self.map.cavities
        names = (
            [c["heat"] for c in cav]
            + [c["trip"] for c in cav]
            + [self.map.linac["energy"], self.map.linac["mps"]]
        )
        values = self.read(names)
        for name, v in zip(names, values):
            if not math.isfinite(v):
                raise self._fault(f"bad reading: {name} reads {v!r}")
        n = len(cav)
        return [values[-2], sum(values[:n]), sum(values[n : 2 * n])], values[-1]

    def close(self) -> None:
        self.closing = True
        for sub in self.subs:
            sub.clear()
        self.ctx.disconnect()


class EpicsLinac:
    """One actor's view of the linac, in lcrl's units: normalised gradients in [-1, 1]^n,
    one-step episodes, the objective's reward from the measured heat and trip."""

    # As lcrl's CEBAF env: a step after an episode's end starts the next one from the
    # gradients now set (only a fault or the watchdog asks for a reset).
    steps_after_end = True
    # Every actor id drives the one linac: its protection is the machine's, not the id's.
    shared_machine = True

    def __init__(
        self, link: MachineLink, problem: lin.Problem, objective: str, settings: argparse.Namespace
    ) -> None:
        self.link = link
        self.problem = problem
        self.objective = objective
        self.tolerance = settings.readback_tolerance
        self.settle = settings.settle_timeout_ms / 1000.0
        self.read_only = settings.read_only
        self.rng = np.random.default_rng()
        self.cavities = link.table.cavities

    def normalised(self, gradients: Sequence[float]) -> list[float]:
        # Readback noise may put a cavity at a bound a hair outside it.
        return [min(max(c.action(g), -1.0), 1.0) for c, g in zip(self.cavities, gradients)]

    def _refuse_write(self, what: str) -> EnvRefusal:
        return EnvRefusal(
            Status.CHANGE_LIMITED, f"read-only mode: {what} would write setpoints; nothing written"
        )

    def move(self, actions: Sequence[float]) -> list[float]:
        """Set the machine to normalised ``actions`` (clipped to [-1, 1]); the readbacks."""
        if self.read_only:
            raise self._refuse_write("this request")
        gradients = [c.gradient(float(a)) for c, a in zip(self.cavities, actions)]
        return self.normalised(self.link.apply(gradients, self.tolerance, self.settle))

    def reset(self, seed: Optional[int] = None) -> tuple[list[float], dict]:
        if self.read_only:
            # Where the machine is: reading is all read-only mode does.
            return self.normalised(self.link.readback_now()), {}
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        # Uniform in the unit n-ball, as lcrl's CEBAF env draws its starts.
        z = self.rng.standard_normal(len(self.cavities) + 2)
        start = list(z[: len(self.cavities)] / np.linalg.norm(z))
        return self.move(start), {}

    def step(self, action: Any) -> tuple[list[float], list[float], bool, bool, dict]:
        if self.read_only:
            raise self._refuse_write("a step")
        obs = self.move([float(a) for a in np.ravel(action)])
        observables, mps = self.link.measure()
        if mps != 0:
            raise EnvRefusal(
                Status.MACHINE_FAULT, f"machine protection: {self.link.map.linac['mps']} = {mps:g}"
            )
        rewards = self.problem.rewards(self.objective, observables[1], observables[2])
        return obs, rewards, True, False, {"observables": observables}

    def close(self) -> None:
        pass


class LinacState:
    """State access: the state is the setting (normalised gradients), as lcrl's CEBAF env."""

    def __init__(self, n: int) -> None:
        self.state_dim = n

    def get_state(self, env: EpicsLinac) -> list[float]:
        return env.normalised(env.link.readback_now())

    def set_state(self, env: EpicsLinac, state: Sequence[float]) -> list[float]:
        if any(abs(x) > 1.0 for x in state):
            raise ValueError("a state of normalised gradients in [-1, 1] is needed")
        return env.move(state)

    def setting_after_reset(self, env: EpicsLinac, obs: Sequence[float]) -> list[float]:
        return [float(x) for x in obs]

    def setting_of_state(self, env: EpicsLinac, state: Sequence[float]) -> list[float]:
        return [float(x) for x in state]

    def current_setting(self, env: EpicsLinac) -> list[float]:
        """Where the linac is, whoever set it (another actor, the control room): the
        readbacks, the change limit's reference."""
        return self.get_state(env)

    def measure(self, env: EpicsLinac) -> list[float]:
        """The observables where the linac stands (a reset is measured like a step)."""
        observables, mps = env.link.measure()
        if mps != 0:
            raise EnvRefusal(Status.MACHINE_FAULT, f"machine protection: {env.link.map.linac['mps']} = {mps:g}")
        return observables


def observables(obs: Any, action: Any, next_obs: Any, info: dict) -> list[float]:
    return info["observables"]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lcrl_env.epics",
        description=__doc__.split("\n\n")[0],
        epilog="Exit 2: bad options, map or table; 1: the IOC did not connect or the server failed. "
        "See docs/epics.md.",
    )
    p.add_argument("--run-id", help="run id: [A-Za-z0-9_-], at most 16 characters (not with --bench)")
    p.add_argument("--problem", default="8d", help="CEBAF problem: 8d, 16d, 32d or north-linac (default 8d)")
    p.add_argument("--table", help="cavity table CSV instead of the shipped one (the machine's own)")
    p.add_argument("--map", help="PV map (JSON); default: CEBAF-style names from the table's cavity ids")
    p.add_argument("--objective", default="heat", choices=sorted(lin.OBJECTIVES), help="default heat")
    p.add_argument("--read-only", action="store_true", help="commissioning: read PVs, never write them")
    p.add_argument(
        "--readback-tolerance", type=float, default=0.01, help="MV/m a readback may differ from its setpoint"
    )
    p.add_argument("--settle-timeout-ms", type=float, default=2000.0, help="longest wait for the readbacks")
    p.add_argument(
        "--connect-timeout-s", type=float, default=10.0, help="how long to wait for the IOC at start"
    )
    p.add_argument(
        "--ca-timeout-s", type=float, default=2.0, help="longest wait for one Channel Access answer"
    )
    p.add_argument("--env-server", help="lcrl's env-server binary, for the cavity table")
    p.add_argument("--bench", type=int, metavar="N", help="time N steps over Channel Access and exit")
    p.add_argument(
        "--print-map",
        action="store_true",
        help="print the default PV map of --problem/--table (JSON) and exit",
    )
    cli.add_protection_args(p, max_actors=1)
    cli.add_logging_args(p)
    return p


def check(args: argparse.Namespace) -> tuple[lin.Problem, lin.Table, lin.PvMap]:
    for what, v, low in [
        ("--readback-tolerance", args.readback_tolerance, 0.0),
        ("--settle-timeout-ms", args.settle_timeout_ms, 0.0),
        ("--connect-timeout-s", args.connect_timeout_s, 0.0),
        ("--ca-timeout-s", args.ca_timeout_s, 0.0),
    ]:
        if not (math.isfinite(v) and v > low):
            raise cli.BadInput(f"{what} {v} must be finite and positive")
    try:
        table = lin.load_table(lin.env_server_bin(args.env_server), args.problem, args.table)
        pv_map = lin.load_map(args.map, table)
    except lin.LinacError as e:
        raise cli.BadInput(str(e)) from e
    return lin.PROBLEMS[args.problem], table, pv_map


def build(args: argparse.Namespace, problem: lin.Problem, table: lin.Table, link: MachineLink) -> EnvService:
    n = len(table.cavities)
    watchdog_s = cli.watchdog_seconds(args)
    if args.read_only and watchdog_s is not None:
        raise cli.BadInput(
            "--read-only never writes, so it cannot restore a machine: leave out --watchdog-ms"
        )
    if args.max_actors < 1:
        raise cli.BadInput("--max-actors must be at least 1")
    lower, upper = problem.band
    band = Band(observable=0, lower=lower, upper=upper, weight=lin.CONSTRAINT_WEIGHT)
    spec = Spec(
        problem=problem.name,
        objective=args.objective,
        obs_dim=n,
        action_dim=n,
        state_dim=n,
        observable_names=list(lin.OBSERVABLE_NAMES),
        objective_names=list(lin.OBJECTIVES[args.objective]),
        action_low=[-1.0] * n,
        action_high=[1.0] * n,
        episode_len=1,
        band=band,
        table_hash=table.hash,
        server_instance=int.from_bytes(os.urandom(8), "little"),
        action_tolerance=args.action_tolerance,
        max_step_change=args.max_step_change,
        watchdog_s=watchdog_s,
        max_change_per_s=args.max_change_per_s,
        energy_interlock_margin=cli.interlock_margin(args),
    )
    try:
        check_problem_name(problem.name)
        protection = Protection(
            spec.action_low, spec.action_high, args.action_tolerance, args.max_step_change
        )
        protection.with_rate_limit(args.max_change_per_s)
        spec.encode()
    except (BadName, LayoutError, ProtectionError) as e:
        raise cli.BadInput(str(e)) from e
    state = LinacState(n)
    return EnvService(
        make_env=lambda: EpicsLinac(link, problem, args.objective, args),
        spec=spec,
        protection=protection,
        observables=observables,
        flatten_obs=lambda obs: [float(x) for x in obs],
        # Read-only: no reset_to, and nothing to restore with.
        state=None if args.read_only else (lambda _env: state),
        seed=args.seed,
        max_actors=args.max_actors,
    )


def bench(link: MachineLink, problem: lin.Problem, args: argparse.Namespace) -> int:
    """N one-step episodes as the server serves them: a random reset (a move: write, wait)
    and a step (write, wait, read). Prints each one's median, 90th percentile and mean in
    milliseconds."""
    env = EpicsLinac(link, problem, args.objective, args)
    env.rng = np.random.default_rng(args.seed)
    resets, steps = [], []
    for k in range(args.bench):
        t0 = time.perf_counter()
        env.reset()
        t1 = time.perf_counter()
        env.step([0.2 if (k + i) % 2 else -0.2 for i in range(link.n)])
        resets.append((t1 - t0) * 1000)
        steps.append((time.perf_counter() - t1) * 1000)

    def summary(what: str, ms: list[float]) -> str:
        ms = sorted(ms)
        return (
            f"{what}: median {statistics.median(ms):.2f} ms, p90 {ms[int(0.9 * (len(ms) - 1))]:.2f} ms, "
            f"mean {statistics.fmean(ms):.2f} ms"
        )

    print(f"{args.bench} episodes of {problem.name} over Channel Access")
    print(summary("  step (write, wait for readbacks, read observables)", steps))
    print(summary("  reset (write, wait for readbacks)", resets))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    import iceoryx2 as iox2

    args = parser().parse_args(argv)
    os.umask(0o077)
    logs.setup(args.log_level, args.log_format)
    # caproto logs each reconnection attempt; ours say what matters.
    logging.getLogger("caproto").setLevel(logging.ERROR)
    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    termination = None if args.bench or args.print_map else cli.Termination()
    try:
        if args.print_map:
            _, table, pv_map = check(args)
            print(lin.write_map(pv_map), end="")
            return 0
        if args.bench is None and args.run_id is None:
            raise cli.BadInput("--run-id is needed (or --bench N)")
        if args.bench is not None and args.bench < 1:
            raise cli.BadInput("--bench N needs N >= 1")
        run = None if args.bench else RunId(args.run_id)
        problem, table, pv_map = check(args)
    except (cli.BadInput, BadName) as e:
        print(f"lcrl_env.epics: {e}", file=sys.stderr)
        return cli.EXIT_BAD_INPUT
    try:
        link = MachineLink(table, pv_map, args.connect_timeout_s, args.ca_timeout_s)
    except ConnectionError as e:
        log.error("%s (is the IOC up, and EPICS_CA_ADDR_LIST / EPICS_CA_SERVER_PORT right?)", e)
        return 1
    try:
        if args.bench:
            return bench(link, problem, args)
        try:
            service = build(args, problem, table, link)
        except cli.BadInput as e:
            print(f"lcrl_env.epics: {e}", file=sys.stderr)
            return cli.EXIT_BAD_INPUT
        log.info(
            "connected to the linac",
            extra={
                "pvs": len(pv_map.all_names()),
                "read_only": args.read_only,
                "first": pv_map.cavities[0]["gset"],
            },
        )
        assert run is not None and termination is not None
        return cli.serve_until_signal(run, service, termination, args.stats_file)
    finally:
        link.close()


if __name__ == "__main__":
    sys.exit(main())
