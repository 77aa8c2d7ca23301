"""GeCO Serve: the policy server a robot calls for its next actions.

Packages by role (``docs/architecture.md`` draws them):

- ``runtime``: settings, the model repository, the schedulers that batch robots, the typed
  data plane (``InferenceService``), metrics, request counting, API keys;
- ``codec``: the one tensor codec and body decoding every transport uses;
- ``http``: the native API (``/v1``), batch scoring, health and ``/metrics``;
- ``websocket``: openpi's protocol;
- ``grpc``: ``geco.v1.PolicyService`` and the gRPC server plumbing;
- ``oip``: the Open Inference Protocol over REST and gRPC;
- ``main``: ``geco-serve``, the process that runs them all.

The names below are the public entry points; they load on first use, so importing one
module of the server does not import all of them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_ENTRY_POINTS = {
    "InferenceService": "geco_server.runtime.service",
    "InferRequest": "geco_server.runtime.dataplane",
    "InferResponse": "geco_server.runtime.dataplane",
    "InferParameters": "geco_server.runtime.dataplane",
    "ModelMetadata": "geco_server.runtime.metadata",
    "ServerSettings": "geco_server.runtime.settings",
    "load_repository": "geco_server.runtime.repository",
    "create_app": "geco_server.http.app",
    "serve": "geco_server.main",
    "main": "geco_server.main",
}

__all__ = [
    "InferParameters",
    "InferRequest",
    "InferResponse",
    "InferenceService",
    "ModelMetadata",
    "ServerSettings",
    "__version__",
    "create_app",
    "load_repository",
    "main",
    "serve",
]

if TYPE_CHECKING:
    from geco_server.http.app import create_app
    from geco_server.main import main, serve
    from geco_server.runtime.dataplane import InferParameters, InferRequest, InferResponse
    from geco_server.runtime.metadata import ModelMetadata
    from geco_server.runtime.repository import load_repository
    from geco_server.runtime.service import InferenceService
    from geco_server.runtime.settings import ServerSettings


def __getattr__(name: str) -> Any:
    module = _ENTRY_POINTS.get(name)
    if module is None:
        raise AttributeError(f"module 'geco_server' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(__all__)
