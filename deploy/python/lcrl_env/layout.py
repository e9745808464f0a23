"""The lcrl wire protocol's payloads as ``ctypes`` structures.

These mirror ``proto/src/layout.rs`` field for field: the same order, sizes and alignment,
and the same iceoryx2 type names (``lcrl::EnvRequest`` …), which is how iceoryx2 matches a
Python service with a Rust one. Every struct has 8-byte alignment and no padding holes;
:func:`check_layouts` verifies the documented offsets at import time.
"""

from __future__ import annotations

import ctypes
import enum
from typing import Sequence

PROTOCOL_VERSION = 3
MAX_DIM = 256
MAX_OBSERVABLES = 8
MAX_OBJECTIVES = 4
NAME_LEN = 32
MESSAGE_LEN = 256
STATUS_SLOTS = 16

u32 = ctypes.c_uint32
u64 = ctypes.c_uint64
f64 = ctypes.c_double
Name = ctypes.c_uint8 * NAME_LEN


class RequestKind(enum.IntEnum):
    """What a request asks for."""

    RESET = 1
    RESET_TO = 2
    STEP = 3
    # Read the machine without moving it (the observation and observables now).
    READ = 4


class Status(enum.IntEnum):
    """The outcome of a request; anything but OK means nothing was applied."""

    OK = 0
    VERSION_MISMATCH = 1
    WRONG_DIMENSION = 2
    NON_FINITE_ACTION = 3
    OUT_OF_RANGE_ACTION = 4
    CHANGE_LIMITED = 5
    NOT_RESET = 6
    WRONG_EPISODE = 7
    OUT_OF_ORDER = 8
    WATCHDOG_RESTORED = 9
    UNKNOWN_REQUEST = 10
    TOO_MANY_ACTORS = 11
    INVALID_STATE = 12
    MACHINE_FAULT = 13
    ACTOR_IN_USE = 14
    # The move was applied, tripped the energy interlock, and was undone (not a failure).
    INTERLOCK_TRIPPED = 15

    @property
    def label(self) -> str:
        """The snake-case name the Rust side logs (``non_finite_action``)."""
        return self.name.lower()


class Envelope(ctypes.Structure):
    """Leading fields of every request and response (32 bytes)."""

    _fields_ = [
        ("protocol_version", u32),
        ("kind", u32),
        ("actor_id", u64),
        ("episode_id", u64),
        ("sequence", u64),
    ]

    @staticmethod
    def type_name() -> str:
        return "lcrl::Envelope"


class EnvRequest(ctypes.Structure):
    """A reset or step request (service ``…/step``)."""

    _fields_ = [
        ("envelope", Envelope),
        ("seed", u64),
        ("has_seed", u32),
        ("len", u32),
        ("values", f64 * MAX_DIM),
        # The sending client's iceoryx2 node id, low then high 64 bits (0: not given).
        ("client_node", u64 * 2),
    ]

    @staticmethod
    def type_name() -> str:
        return "lcrl::EnvRequest"


class EnvResponse(ctypes.Structure):
    """The answer to one request."""

    _fields_ = [
        ("envelope", Envelope),
        ("status", u32),
        ("terminated", u32),
        ("truncated", u32),
        ("obs_len", u32),
        ("reward_len", u32),
        ("observables_len", u32),
        ("constraint", f64),
        ("obs", f64 * MAX_DIM),
        ("reward", f64 * MAX_OBJECTIVES),
        ("observables", f64 * MAX_OBSERVABLES),
        ("message", ctypes.c_uint8 * MESSAGE_LEN),
    ]

    @staticmethod
    def type_name() -> str:
        return "lcrl::EnvResponse"


class EnvSpecMsg(ctypes.Structure):
    """What a server serves (service ``…/spec``, history 1)."""

    _fields_ = [
        ("protocol_version", u32),
        ("obs_dim", u32),
        ("action_dim", u32),
        ("state_dim", u32),
        ("observables_len", u32),
        ("objectives_len", u32),
        ("episode_len", u32),
        ("constraint_observable", u32),
        ("constraint_lower", f64),
        ("constraint_upper", f64),
        ("constraint_weight", f64),
        ("table_hash", u64),
        ("server_instance", u64),
        ("action_tolerance", f64),
        ("max_step_change", f64),
        ("watchdog_ms", u64),
        ("problem", Name),
        ("objective", Name),
        ("observable_names", Name * MAX_OBSERVABLES),
        ("objective_names", Name * MAX_OBJECTIVES),
        ("action_low", f64 * MAX_DIM),
        ("action_high", f64 * MAX_DIM),
        ("max_change_per_s", f64),
        ("energy_interlock_margin", f64),
    ]

    @staticmethod
    def type_name() -> str:
        return "lcrl::EnvSpec"


class EnvStatusMsg(ctypes.Structure):
    """A server's counters (service ``…/status``, history 1)."""

    _fields_ = [
        ("protocol_version", u32),
        ("actors", u32),
        ("server_instance", u64),
        ("uptime_ms", u64),
        ("resets_served", u64),
        ("steps_served", u64),
        ("watchdog_restores", u64),
        ("responses", u64 * STATUS_SLOTS),
    ]

    @staticmethod
    def type_name() -> str:
        return "lcrl::EnvStatus"


class LayoutError(ValueError):
    """A value does not fit the protocol's fixed layout."""


def encode_name(what: str, name: str) -> bytes:
    """``name`` as NUL-padded UTF-8 for a name field; refuses what does not fit."""
    raw = name.encode("utf-8")
    if len(raw) >= NAME_LEN or b"\0" in raw:
        raise LayoutError(f"{what} {name!r} does not fit a name field (at most {NAME_LEN - 1} bytes, no NUL)")
    return raw.ljust(NAME_LEN, b"\0")


def write_name(dst: ctypes.Array, what: str, name: str) -> None:
    """Write ``name`` into a ``u8[NAME_LEN]`` field."""
    ctypes.memmove(dst, encode_name(what, name), NAME_LEN)


def write_text(dst: ctypes.Array, text: str) -> None:
    """Write ``text`` NUL-padded into ``dst``, cut at a character boundary, keeping a NUL."""
    raw = text.encode("utf-8")
    limit = len(dst) - 1
    if len(raw) > limit:
        raw = raw[:limit].decode("utf-8", errors="ignore").encode("utf-8")
    ctypes.memmove(dst, raw.ljust(len(dst), b"\0"), len(dst))


def read_text(src: ctypes.Array) -> str:
    """The text before the first NUL (invalid UTF-8 replaced: for display)."""
    raw = bytes(src)
    return raw.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def answer(envelope: Envelope, status: Status) -> EnvResponse:
    """A response echoing ``envelope`` with the server's protocol version."""
    response = EnvResponse()
    response.envelope.protocol_version = PROTOCOL_VERSION
    response.envelope.kind = envelope.kind
    response.envelope.actor_id = envelope.actor_id
    response.envelope.episode_id = envelope.episode_id
    response.envelope.sequence = envelope.sequence
    response.status = int(status)
    return response


def refusal(envelope: Envelope, status: Status, message: str) -> EnvResponse:
    """A refusal of ``envelope`` with a message."""
    response = answer(envelope, status)
    write_text(response.message, message)
    return response


def fill(dst: ctypes.Array, values: Sequence[float]) -> int:
    """Copy ``values`` into the front of a ``f64`` array; returns how many."""
    n = len(values)
    if n > len(dst):
        raise LayoutError(f"{n} values, at most {len(dst)} fit")
    dst[:n] = [float(v) for v in values]
    return n


def check_layouts() -> None:
    """Assert the offsets and sizes documented in docs/env-server-protocol.md."""
    expected = {
        (Envelope, None): 32,
        (EnvRequest, "values"): 48,
        (EnvRequest, "client_node"): 48 + 8 * MAX_DIM,
        (EnvRequest, None): 64 + 8 * MAX_DIM,
        (EnvResponse, "constraint"): 56,
        (EnvResponse, "obs"): 64,
        (EnvResponse, "message"): 64 + 8 * (MAX_DIM + MAX_OBJECTIVES + MAX_OBSERVABLES),
        (EnvResponse, None): 64 + 8 * (MAX_DIM + MAX_OBJECTIVES + MAX_OBSERVABLES) + MESSAGE_LEN,
        (EnvSpecMsg, "watchdog_ms"): 88,
        (EnvSpecMsg, "problem"): 96,
        (EnvSpecMsg, "action_low"): 96 + NAME_LEN * (2 + MAX_OBSERVABLES + MAX_OBJECTIVES),
        (EnvSpecMsg, "max_change_per_s"): 96 + NAME_LEN * (2 + MAX_OBSERVABLES + MAX_OBJECTIVES) + 16 * MAX_DIM,
        (EnvSpecMsg, None): 96 + NAME_LEN * (2 + MAX_OBSERVABLES + MAX_OBJECTIVES) + 16 * MAX_DIM + 16,
        (EnvStatusMsg, "responses"): 48,
        (EnvStatusMsg, None): 48 + 8 * STATUS_SLOTS,
    }
    for (struct, field), want in expected.items():
        got = ctypes.sizeof(struct) if field is None else getattr(struct, field).offset
        if got != want:
            raise LayoutError(f"{struct.__name__}.{field or 'size'} is {got}, the protocol says {want}")
    for struct in (EnvRequest, EnvResponse, EnvSpecMsg, EnvStatusMsg):
        if ctypes.alignment(struct) != 8:
            raise LayoutError(f"{struct.__name__} is not 8-byte aligned")


check_layouts()
