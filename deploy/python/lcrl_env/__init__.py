"""Serve any Gymnasium environment over lcrl's env-server protocol (iceoryx2 shared memory).

``python -m lcrl_env ENV_ID --run-id R`` starts a server; see ``docs/python-env-server.md``.
The modules mirror the Rust side: :mod:`lcrl_env.layout` (``proto/src/layout.rs``),
:mod:`lcrl_env.run` (``proto/src/run.rs``), :mod:`lcrl_env.protection`
(``env-server/src/protection.rs``), :mod:`lcrl_env.service` and :mod:`lcrl_env.server`
(``env-server/src/serve.rs``); :mod:`lcrl_env.adapters` holds observables, state access and
the ``Pendulum-v1`` preset.
"""

from .adapters import PRESETS, Band, UnwrappedState, pendulum_observables, unwrapped_state
from .layout import PROTOCOL_VERSION, EnvRequest, EnvResponse, EnvSpecMsg, EnvStatusMsg, Status
from .protection import Protection
from .run import RunId
from .service import EnvService, Spec

__version__ = "0.1.0"

__all__ = [
    "Band",
    "EnvRequest",
    "EnvResponse",
    "EnvService",
    "EnvSpecMsg",
    "EnvStatusMsg",
    "PRESETS",
    "PROTOCOL_VERSION",
    "Protection",
    "RunId",
    "Spec",
    "Status",
    "UnwrappedState",
    "pendulum_observables",
    "unwrapped_state",
]
