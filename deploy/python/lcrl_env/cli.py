"""Command line: ``python -m lcrl_env ENV_ID --run-id R [options]``."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
from typing import Any, Callable, Optional, Sequence

import iceoryx2 as iox2
import numpy as np

from . import adapters as A
from . import logs
from .layout import LayoutError
from .protection import DEFAULT_TOLERANCE, Protection, ProtectionError
from .run import BadName, NotOwnerOnly, RunId, check_problem_name
from .server import ServeError, Termination, serve
from .service import EnvService, Spec

log = logging.getLogger("lcrl_env")

EXIT_BAD_INPUT = 2

DESCRIPTION = """\
Serve a Gymnasium environment over lcrl's env-server protocol (iceoryx2 shared memory),
with the machine protection of lcrl's own env-server: non-finite and out-of-range actions
are refused with a status code and never reach the environment, an optional per-step change
limit, and an optional watchdog that returns a silent actor's machine to its last safe state.
Every actor gets its own environment instance (gymnasium.make(ENV_ID, **kwargs)).

The spec (dimensions, bounds) is read from the environment's spaces; the action space must
be a bounded Box. Observables, the constraint band and state access come from a preset
(Pendulum-v1 = lcrl's `pendulum`) or from the options below.
"""

EPILOG = """\
examples:
  python -m lcrl_env Pendulum-v1 --run-id myrun
  python -m lcrl_env my_lab.envs:Linac-v0 --run-id myrun --problem linac \\
      --observables my_lab.observables:linac --constraint-observable energy \\
      --constraint-lower 1048 --constraint-upper 1052 --max-step-change 0.05 \\
      --max-change-per-s 0.1 --energy-interlock 0.5 --watchdog-ms 2000 \\
      --state my_lab.observables:linac_state --max-actors 1

Stops cleanly on SIGINT/SIGTERM (exit 0), removing its iceoryx2 files. Exit 2: bad
options or an environment that does not fit the protocol; 1: the server failed.
See docs/python-env-server.md.
"""


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lcrl_env",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("env_id", metavar="ENV_ID", help="Gymnasium id, e.g. Pendulum-v1 or my_module:MyEnv-v0")
    p.add_argument("--run-id", required=True, help="run id: [A-Za-z0-9_-], at most 16 characters")
    p.add_argument(
        "--problem", help="problem name the learner knows it by (default: the preset's, else from ENV_ID)"
    )
    p.add_argument("--objective", help="objective name published in the spec (default: reward)")
    p.add_argument(
        "--objective-names",
        metavar="A,B,…",
        help="names of the reward components when the env's reward is a vector (default: the objective)",
    )
    p.add_argument(
        "--env-kwargs", default="{}", metavar="JSON", help="keyword arguments of gymnasium.make, as JSON"
    )
    p.add_argument("--no-preset", action="store_true", help="ignore the built-in preset for ENV_ID")
    g = p.add_argument_group("observables and constraint")
    g.add_argument(
        "--observables",
        metavar="MODULE:FUNC",
        help="function (obs, action, next_obs, info) -> sequence of floats; names from its "
        "`names` attribute or --observable-names (default: the preset's, else one observable "
        "'none' = 0)",
    )
    g.add_argument("--observable-names", metavar="A,B,…", help="comma-separated names of the observables")
    g.add_argument(
        "--constraint-observable", metavar="NAME", help="observable the band constrains (default: the first)"
    )
    g.add_argument(
        "--constraint-lower", type=float, help="lower end of the band (default: preset, else -inf)"
    )
    g.add_argument(
        "--constraint-upper", type=float, help="upper end of the band (default: preset, else +inf)"
    )
    g.add_argument(
        "--constraint-weight", type=float, help="penalty slope outside the band (default: preset, else 5)"
    )
    g.add_argument(
        "--state",
        metavar="MODULE:FACTORY",
        help="factory(env) -> object with state_dim, get_state(env), set_state(env, state) -> obs "
        "(and optionally setting_after_reset(env, obs)); needed for reset_to and the watchdog. "
        "lcrl_env.adapters:unwrapped_state works for classic-control envs",
    )
    g.add_argument(
        "--table-hash",
        type=lambda s: int(s, 0),
        help="hash of the physics parameters (default: preset's, else of ENV_ID and its spaces)",
    )
    g.add_argument("--episode-len", type=int, help="steps per episode (default: the env's max_episode_steps)")
    add_protection_args(p)
    add_logging_args(p)
    return p


def add_logging_args(p: argparse.ArgumentParser) -> None:
    """``--log-level`` and ``--log-format``, the same for every server of this package."""
    g = p.add_argument_group("logging")
    g.add_argument(
        "--log-level",
        default=os.environ.get("LCRL_LOG", "info"),
        choices=["debug", "info", "warning", "error"],
    )
    g.add_argument("--log-format", default="logfmt", choices=["logfmt", "json"])


def add_protection_args(p: argparse.ArgumentParser, max_actors: int = 1024) -> None:
    """The machine-protection options, with the flag names of `env-server serve`."""
    g = p.add_argument_group("machine protection")
    g.add_argument(
        "--action-tolerance",
        type=float,
        default=DEFAULT_TOLERANCE,
        help="actions this far outside a bound are clamped onto it, further refused "
        f"(default {DEFAULT_TOLERANCE})",
    )
    # The flag names of `env-server serve`; --max-delta and --watchdog-s are the old ones.
    g.add_argument(
        "--max-step-change",
        "--max-delta",
        dest="max_step_change",
        type=float,
        help="refuse a step or reset moving any action component further than this from its "
        "current setting (off by default)",
    )
    g.add_argument(
        "--max-change-per-s",
        type=float,
        metavar="RATE",
        help="refuse a step or reset changing any action component faster than RATE action "
        "units per second, counted from when the current setting was applied (off by default)",
    )
    g.add_argument(
        "--energy-interlock",
        type=float,
        nargs="?",
        const=0.0,
        metavar="MARGIN",
        help="a step whose constrained observable lies more than MARGIN (default 0) outside the "
        "band is answered InterlockTripped and the last safe state is restored (off by default; "
        "restoring needs state access)",
    )
    watchdog = g.add_mutually_exclusive_group()
    watchdog.add_argument(
        "--watchdog-ms",
        type=float,
        help="after this many milliseconds of silence from an actor, return its machine to its "
        "last safe state (off by default; needs state access)",
    )
    watchdog.add_argument(
        "--watchdog-s", type=float, help="the same in seconds (the old name of --watchdog-ms)"
    )
    g.add_argument(
        "--max-actors",
        type=int,
        default=max_actors,
        help="most actors the server keeps a machine for (a real machine: 1)",
    )
    g.add_argument(
        "--seed", type=int, default=0, help="seed of the actors' environments (mixed with each actor id)"
    )
    p.add_argument(
        "--stats-file",
        metavar="FILE",
        help="when the server stops, write what it did here as JSON (the keys of env-server "
        "serve --stats-file: steps and resets applied, refusals by reason, interlock trips, "
        "the largest change applied in one move)",
    )


class BadInput(ValueError):
    """The user's mistake: exit 2 with the message."""


def watchdog_seconds(args: argparse.Namespace) -> Optional[float]:
    """The watchdog's silence from --watchdog-ms or --watchdog-s, checked; None: off."""
    watchdog_s = args.watchdog_s
    if args.watchdog_ms is not None:
        if not (math.isfinite(args.watchdog_ms) and args.watchdog_ms > 0):
            raise BadInput(f"--watchdog-ms {args.watchdog_ms} must be positive")
        watchdog_s = args.watchdog_ms / 1000.0
    if watchdog_s is not None and not (math.isfinite(watchdog_s) and watchdog_s > 0):
        raise BadInput(f"--watchdog-s {watchdog_s} must be positive")
    return watchdog_s


def interlock_margin(args: argparse.Namespace) -> Optional[float]:
    margin = args.energy_interlock
    if margin is not None and not (math.isfinite(margin) and margin >= 0):
        raise BadInput(f"--energy-interlock {margin} must be finite and non-negative")
    return margin


def _problem_from_id(env_id: str) -> str:
    name = env_id.rsplit(":", 1)[-1].lower()
    return re.sub(r"[^a-z0-9_-]", "-", name)[:31]


def _observables(args: argparse.Namespace, preset: Optional[A.Preset]) -> tuple[A.ObservablesFn, list[str]]:
    if args.observables:
        fn = A.load(args.observables, "--observables")
        if not callable(fn):
            raise BadInput(f"--observables {args.observables} is not callable")
        names: Optional[Sequence[str]] = getattr(fn, "names", None)
    elif preset is not None:
        fn, names = preset.observables, preset.observable_names
    else:
        fn, names = A.no_observables, A.no_observables.names  # type: ignore[attr-defined]
    if args.observable_names:
        names = [n.strip() for n in args.observable_names.split(",") if n.strip()]
    if not names:
        raise BadInput(
            f"observables {args.observables}: give their names with --observable-names or a `names` attribute"
        )
    return fn, list(names)


def _band(args: argparse.Namespace, preset: Optional[A.Preset], names: list[str]) -> A.Band:
    base = (
        preset.band if (preset is not None and not args.observables) else A.Band(0, -math.inf, math.inf, 5.0)
    )
    observable = base.observable
    if args.constraint_observable is not None:
        if args.constraint_observable not in names:
            raise BadInput(
                f"--constraint-observable {args.constraint_observable!r} is not one of the "
                f"observables {names}"
            )
        observable = names.index(args.constraint_observable)
    band = A.Band(
        observable=observable,
        lower=base.lower if args.constraint_lower is None else args.constraint_lower,
        upper=base.upper if args.constraint_upper is None else args.constraint_upper,
        weight=base.weight if args.constraint_weight is None else args.constraint_weight,
    )
    if math.isnan(band.lower) or math.isnan(band.upper) or band.lower > band.upper:
        raise BadInput(f"constraint band [{band.lower}, {band.upper}] is empty")
    if not (math.isfinite(band.weight) and band.weight >= 0):
        raise BadInput(f"--constraint-weight {band.weight} must be finite and non-negative")
    return band


def _flattener(space: Any) -> Callable[[Any], list[float]]:
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        return lambda obs: [float(x) for x in np.ravel(np.asarray(obs, dtype=np.float64))]
    return lambda obs: [float(x) for x in np.ravel(np.asarray(spaces.flatten(space, obs), dtype=np.float64))]


def build(args: argparse.Namespace) -> tuple[RunId, EnvService]:
    """Everything the server needs, checked before anything is served."""
    import gymnasium as gym
    from gymnasium import spaces

    try:
        run = RunId(args.run_id)
    except BadName as e:
        raise BadInput(str(e)) from e
    try:
        kwargs = json.loads(args.env_kwargs)
    except json.JSONDecodeError as e:
        raise BadInput(f"--env-kwargs is not JSON: {e}") from e
    if not isinstance(kwargs, dict):
        raise BadInput("--env-kwargs must be a JSON object")

    def make_env() -> Any:
        return gym.make(args.env_id, **kwargs)

    try:
        env = make_env()
    except (gym.error.Error, ImportError, TypeError, ValueError) as e:
        raise BadInput(f"gymnasium.make({args.env_id!r}) failed: {type(e).__name__}: {e}") from e
    try:
        preset = None if args.no_preset else A.PRESETS.get(args.env_id)
        act = env.action_space
        if not isinstance(act, spaces.Box):
            raise BadInput(
                f"{args.env_id}: the action space is {act}; lcrl needs a bounded Box (continuous actions)"
            )
        low = [float(x) for x in np.ravel(act.low)]
        high = [float(x) for x in np.ravel(act.high)]
        obs_dim = int(spaces.flatdim(env.observation_space))
        observables, names = _observables(args, preset)
        band = _band(args, preset, names)
        state_factory: Optional[Callable[[Any], Any]] = None
        if args.state:
            state_factory = A.load(args.state, "--state")
        elif preset is not None:
            state_factory = preset.state
        env.reset(seed=args.seed)
        state_dim = obs_dim
        if state_factory is not None:
            access = state_factory(env)
            state_dim = int(access.state_dim)
            state_factory_checked = access
            # One access object serves every machine (it holds no per-env state).
            state_factory = lambda _env, a=state_factory_checked: a  # noqa: E731
        watchdog_s = watchdog_seconds(args)
        if watchdog_s is not None and state_factory is None:
            raise BadInput(
                "--watchdog-ms needs state access to restore a machine: give --state MODULE:FACTORY"
            )
        margin = interlock_margin(args)
        episode_len = args.episode_len or (env.spec.max_episode_steps if env.spec else None)
        if not episode_len or episode_len <= 0:
            raise BadInput(f"{args.env_id} has no time limit (max_episode_steps): give --episode-len")
        problem = args.problem or (preset.problem if preset else _problem_from_id(args.env_id))
        check_problem_name(problem)
        if args.table_hash is not None:
            table_hash = args.table_hash
        elif preset is not None:
            table_hash = preset.table_hash(env)
        else:
            text = f"{args.env_id}|{kwargs}|{env.observation_space}|{act}|{episode_len}|{band}"
            table_hash = A.fnv1a(text.encode("utf-8"))
        objective = args.objective or (preset.objective if preset else "reward")
        objective_names = [objective]
        if args.objective_names:
            objective_names = [n.strip() for n in args.objective_names.split(",") if n.strip()]
        spec = Spec(
            problem=problem,
            objective=objective,
            obs_dim=obs_dim,
            action_dim=len(low),
            state_dim=state_dim,
            observable_names=names,
            objective_names=objective_names,
            action_low=low,
            action_high=high,
            episode_len=int(episode_len),
            band=band,
            table_hash=table_hash,
            server_instance=int.from_bytes(os.urandom(8), "little"),
            action_tolerance=args.action_tolerance,
            max_step_change=args.max_step_change,
            watchdog_s=watchdog_s,
            max_change_per_s=args.max_change_per_s,
            energy_interlock_margin=margin,
        )
        protection = Protection(low, high, args.action_tolerance, args.max_step_change).with_rate_limit(
            args.max_change_per_s
        )
        spec.encode()  # refuses a problem larger than the protocol carries, names too long
        if args.max_actors < 1:
            raise BadInput("--max-actors must be at least 1")
        service = EnvService(
            make_env=make_env,
            spec=spec,
            protection=protection,
            observables=observables,
            flatten_obs=_flattener(env.observation_space),
            state=state_factory,
            seed=args.seed,
            max_actors=args.max_actors,
            action_dtype=act.dtype,
        )
        return run, service
    except (BadName, LayoutError, ProtectionError, A.AdapterError) as e:
        raise BadInput(str(e)) from e
    finally:
        env.close()


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parser().parse_args(argv)
    # Whatever this process writes is its user's alone (see RunId.own_files for iceoryx2's).
    os.umask(0o077)
    logs.setup(args.log_level, args.log_format)
    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    # Before anything slow: a signal during start-up still stops us cleanly.
    termination = Termination()
    try:
        run, service = build(args)
    except BadInput as e:
        print(f"lcrl_env: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return serve_until_signal(run, service, termination, args.stats_file)


def write_record(path: Optional[str], service: EnvService) -> None:
    """Write the service's record to ``path`` (JSON, atomically); nothing without a path."""
    if path is None:
        return
    partial = f"{path}.partial"
    with open(partial, "w", encoding="utf-8") as f:
        json.dump(service.record(), f, indent=2)
        f.write("\n")
    os.replace(partial, path)


def serve_until_signal(
    run: RunId, service: EnvService, termination: Termination, stats_file: Optional[str] = None
) -> int:
    """Serve until SIGINT/SIGTERM, close the service, release the run; the exit status.
    ``stats_file``: written now (a path that cannot be written is bad input, exit 2) and
    again when serving ends, however it ends."""
    try:
        write_record(stats_file, service)
    except OSError as e:
        print(f"lcrl_env: --stats-file {stats_file}: {e}", file=sys.stderr)
        service.close()
        return EXIT_BAD_INPUT
    if termination.requested:
        service.close()
        return 0
    code = 0
    try:
        reason = serve(run, service, termination)
        log.info("env-server stopped", extra={"reason": reason})
    except (ServeError, NotOwnerOnly) as e:
        log.error("%s", e)
        code = 1
    except (
        iox2.NodeCreationFailure,
        iox2.RequestResponseOpenOrCreateError,
        iox2.PublishSubscribeOpenOrCreateError,
        iox2.EventOpenOrCreateError,
        iox2.ServerCreateError,
        iox2.PublisherCreateError,
        iox2.ListenerCreateError,
        iox2.NotifierCreateError,
        iox2.ConfigCreationError,
    ) as e:
        log.error("iceoryx2 failed: %s: %s", type(e).__name__, e)
        code = 1
    finally:
        log.info("served", extra=service.summary())
        try:
            write_record(stats_file, service)
        except OSError as e:
            log.error("writing --stats-file %s: %s", stats_file, e)
            code = code or 1
        service.close()
    # Our node is gone: remove the run's shared memory if we were its last process.
    try:
        alive = run.release()
        log.info("run released", extra={"run": str(run), "live_nodes_left": alive})
    except iox2.NodeListFailure as e:
        log.warning("cleaning up the run: %s", e)
    return code
