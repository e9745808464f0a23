#!/usr/bin/env python3
"""A soft IOC that is the machine: one CEBAF linac as EPICS process variables, served over
Channel Access by caproto, with lcrl's physics.

Per cavity (names from the map, see docs/epics.md): the gradient setpoint ``…GSET`` (MV/m,
control limits = the table's gradient range), its readback ``…GMES`` (follows the setpoint
after ``--settle-ms``, plus Gaussian ``--noise``), the RF heat ``…HEAT`` (W) and the trip-rate
estimate ``…TRIP`` (/h). Per linac: the energy gain ``…XEGAIN`` (MeV), the machine-protection
status ``…XMPS`` (0 = OK, 1 = a cavity does not follow its setpoint) and the fault switch
``…XSTUCK`` (0: off; k: cavity k, counted from 1, stops following its setpoint).

The physics is lcrl's: ``env-server step`` runs as a subprocess and gives the linac's energy,
heat and trip for the gradients the readbacks show; the per-cavity heat and trip use the same
formulas (lcrl_env.linac), and every update checks their sums against lcrl's totals.

Channel Access: EPICS_CA_SERVER_PORT names the port (UDP search, first TCP try);
EPICS_CAS_INTF_ADDR_LIST the interfaces (default here 127.0.0.1: loopback only, unlike
EPICS's default of all interfaces). Beacons go to 127.0.0.1 unless EPICS_CAS_BEACON_ADDR_LIST
says otherwise. Prints "ioc ready" once serving; stops cleanly on SIGINT/SIGTERM.

    python deploy/epics/ioc.py --problem 8d [--table FILE] [--map FILE] [--settle-ms 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from typing import Optional

EXIT_BAD_INPUT = 2
log = logging.getLogger("lcrl_ioc")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deploy/epics/ioc.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--problem", default="8d", help="CEBAF problem: 8d, 16d, 32d or north-linac (default 8d)")
    p.add_argument("--table", help="cavity table CSV instead of the shipped one")
    p.add_argument("--map", help="PV map (JSON); default: CEBAF-style names from the table's cavity ids")
    p.add_argument(
        "--settle-ms", type=float, default=20.0, help="readback delay after a setpoint write (default 20)"
    )
    p.add_argument(
        "--noise", type=float, default=0.0, help="readback noise, standard deviation in MV/m (default 0)"
    )
    p.add_argument(
        "--start", type=float, default=0.0, help="initial normalised gradient of every cavity (default 0)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the readback noise")
    p.add_argument("--env-server", help="lcrl's env-server binary (default: the checkout's target/release)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return p


class Physics:
    """lcrl's simulator behind a pipe: ``env-server step`` with the linac's problem."""

    def __init__(self, binary: str, problem: str, table: Optional[str], n: int) -> None:
        cmd = [binary, "step", "--problem", problem] + (["--table", table] if table else [])
        # It exits when our end of the pipe closes, however this process ends.
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self._ask({"reset": {"state": [0.0] * n}})

    def _ask(self, command: dict) -> dict:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(command) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"env-server step exited (status {self.proc.poll()})")
        answer = json.loads(line)
        if "error" in answer:
            raise RuntimeError(f"env-server step: {answer['error']}")
        return answer

    def measure(self, actions: list[float]) -> tuple[float, float, float]:
        """(energy, heat, trip) of the normalised gradients ``actions``."""
        energy, heat, trip = self._ask({"action": actions})["observables"]
        return float(energy), float(heat), float(trip)

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def main(argv: Optional[list[str]] = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    # caproto logs every client at info, and a failed beacon (nobody listening on the
    # beacon port, as on a bare loopback) as an error with a traceback, once a second.
    logging.getLogger("caproto").setLevel(logging.WARNING)
    logging.getLogger("caproto.ctx").addFilter(lambda r: "beacon" not in r.getMessage())
    # Loopback unless told otherwise; caproto reads these when the server starts.
    os.environ.setdefault("EPICS_CAS_INTF_ADDR_LIST", "127.0.0.1")
    os.environ.setdefault("EPICS_CAS_BEACON_ADDR_LIST", "127.0.0.1")
    os.environ.setdefault("EPICS_CAS_AUTO_BEACON_ADDR_LIST", "NO")
    from lcrl_env import linac as lin

    try:
        binary = lin.env_server_bin(args.env_server)
        table = lin.load_table(binary, args.problem, args.table)
        pv_map = lin.load_map(args.map, table)
    except lin.LinacError as e:
        print(f"ioc.py: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not (math.isfinite(args.settle_ms) and args.settle_ms >= 0):
        print(f"ioc.py: --settle-ms {args.settle_ms} must be finite and non-negative", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not (math.isfinite(args.noise) and args.noise >= 0):
        print(f"ioc.py: --noise {args.noise} must be finite and non-negative", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not -1.0 <= args.start <= 1.0:
        print(f"ioc.py: --start {args.start} must lie in [-1, 1]", file=sys.stderr)
        return EXIT_BAD_INPUT
    physics = Physics(binary, args.problem, args.table, len(table.cavities))
    try:
        return asyncio.run(serve(args, lin, table, pv_map, physics))
    finally:
        physics.close()


async def serve(args, lin, table, pv_map, physics: Physics) -> int:
    from caproto import ChannelDouble, ChannelInteger
    from caproto.asyncio.server import Context

    n = len(table.cavities)
    rng = random.Random(args.seed)
    settle = args.settle_ms / 1000.0
    start = [c.gradient(args.start) for c in table.cavities]
    # The gradient each cavity runs at (what GMES shows, noise included).
    actual = list(start)
    stuck = {"cavity": 0}
    pending: dict[int, tuple[float, float]] = {}  # cavity -> (setpoint, due time)
    wake = asyncio.Event()
    switched = asyncio.Event()

    class Setpoint(ChannelDouble):
        def __init__(self, index: int, **kwargs) -> None:
            super().__init__(**kwargs)
            self.index = index

        async def verify_value(self, value):
            value = await super().verify_value(value)  # the control limits
            pending[self.index] = (float(value), time.monotonic() + settle)
            wake.set()
            return value

    class Switch(ChannelInteger):
        async def verify_value(self, value):
            value = int(await super().verify_value(value))
            stuck["cavity"] = value
            switched.set()
            log.warning("fault switch: %s", f"cavity {value} stuck" if value else "off")
            wake.set()
            return value

    pvdb = {}
    gset, gmes, heat, trip = [], [], [], []
    for i, (c, names) in enumerate(zip(table.cavities, pv_map.cavities)):
        limits = dict(lower_ctrl_limit=c.min_gradient, upper_ctrl_limit=c.max_gradient)
        gset.append(Setpoint(i, value=start[i], units="MV/m", precision=4, **limits))
        gmes.append(ChannelDouble(value=start[i], units="MV/m", precision=4))
        heat.append(ChannelDouble(value=c.heat(start[i]), units="W", precision=4))
        trip.append(ChannelDouble(value=c.trip_rate(start[i]), units="/h", precision=6))
        for field, chan in zip(lin.CAVITY_FIELDS, (gset[i], gmes[i], heat[i], trip[i])):
            pvdb[names[field]] = chan
    energy = ChannelDouble(value=0.0, units="MeV", precision=4)
    mps = ChannelInteger(value=0)
    switch = Switch(value=0, lower_ctrl_limit=0, upper_ctrl_limit=n)
    pvdb[pv_map.linac["energy"]] = energy
    pvdb[pv_map.linac["mps"]] = mps
    pvdb[pv_map.linac["stuck"]] = switch

    async def update() -> None:
        t0 = time.perf_counter()
        await _update()
        log.debug("update %.2f ms", (time.perf_counter() - t0) * 1000)

    async def _update() -> None:
        """Publish the physics of ``actual``: observables first, readbacks last, so a client
        that sees its readbacks settle reads observables of those gradients."""
        e, h, t = physics.measure([c.action(g) for c, g in zip(table.cavities, actual)])
        _, h_sum, t_sum = lin.totals(table, actual)
        if abs(h_sum - h) > 1e-9 * max(1.0, abs(h)) or abs(t_sum - t) > 1e-9 * max(1.0, abs(t)):
            log.error("per-cavity heat %r or trip %r disagree with lcrl's %r, %r", h_sum, t_sum, h, t)
        # Only what changed: every write is a monitor event for each subscriber.
        for i, c in enumerate(table.cavities):
            for chan, value in ((heat[i], c.heat(actual[i])), (trip[i], c.trip_rate(actual[i]))):
                if chan.value != value:
                    await chan.write(value)
        if energy.value != e:
            await energy.write(e)
        status = 1 if stuck["cavity"] else 0
        if mps.value != status:
            await mps.write(status)
        for i in range(n):
            if gmes[i].value != actual[i]:
                await gmes[i].write(actual[i])

    async def follow(async_lib) -> None:
        await energy.write(physics.measure([args.start] * n)[0])
        await update()
        # The physics' pid: a test checks that it ends with the IOC, however the IOC ends.
        print(f"ioc ready (physics pid {physics.proc.pid})", flush=True)
        log.info(
            "serving %d cavities of %s on port %s (%s): %s … %s",
            n,
            args.problem,
            os.environ.get("EPICS_CA_SERVER_PORT", "5064"),
            os.environ["EPICS_CAS_INTF_ADDR_LIST"],
            pv_map.cavities[0]["gset"],
            pv_map.linac["stuck"],
        )
        while True:
            now = time.monotonic()
            due = [i for i, (_, at) in pending.items() if at <= now and stuck["cavity"] != i + 1]
            for i in due:
                value, _ = pending.pop(i)
                noisy = value + (rng.gauss(0.0, args.noise) if args.noise > 0 else 0.0)
                actual[i] = noisy
            wake.clear()
            if due or switched.is_set():
                switched.clear()
                await update()
            waiting = [at for i, (_, at) in pending.items() if stuck["cavity"] != i + 1]
            timeout = max(0.0, min(waiting) - time.monotonic()) if waiting else None
            try:
                await asyncio.wait_for(wake.wait(), timeout)
            except asyncio.TimeoutError:
                pass

    class NoDelayContext(Context):
        """asyncio sets TCP_NODELAY only on sockets whose proto is IPPROTO_TCP, and caproto's
        listening socket has proto 0: without this, a read answered right after a monitor
        event waited for the client's delayed ACK (about 40 ms here)."""

        async def tcp_handler(self, client, addr):
            sock = client.writer.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            await super().tcp_handler(client, addr)

    ctx = NoDelayContext(pvdb, os.environ["EPICS_CAS_INTF_ADDR_LIST"].split())
    task = asyncio.ensure_future(ctx.run(startup_hook=follow))
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    try:
        await task
    except asyncio.CancelledError:
        pass
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
