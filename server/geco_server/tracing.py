"""OpenTelemetry traces of every call, off unless the standard ``OTEL_*`` variables ask.

On when ``OTEL_TRACES_EXPORTER`` names an exporter (``otlp``, ``console``), or when it is
unset and an OTLP endpoint is (``OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`` or
``OTEL_EXPORTER_OTLP_ENDPOINT``); off with ``OTEL_TRACES_EXPORTER=none`` or
``OTEL_SDK_DISABLED=true``. The rest is the SDK's own reading of the variables: the OTLP
protocol (``OTEL_EXPORTER_OTLP[_TRACES]_PROTOCOL``, ``http/protobuf`` by default, or
``grpc``), the sampler (``OTEL_TRACES_SAMPLER`` / ``_ARG``), ``OTEL_SERVICE_NAME``
(``geco-serve`` by default), ``OTEL_BSP_*``. Off, nothing of the SDK is imported and nothing
is in the request path; on, it needs the ``tracing`` extra (``tracing_sdk.py``).

Spans, all derived where every transport already counts its calls (``service.count``,
``runtime/accounting.py``) and computes them (``service.infer``):

- one SERVER span per call (``infer``; ``score`` for a batch-scoring request), parented
  from the caller's W3C ``traceparent``: the HTTP header, the gRPC metadata, or for a
  WebSocket the handshake's, which parents the session's span (``websocket session``), which
  parents one span per frame. Attributes ``geco.transport``, ``geco.outcome``,
  ``geco.model``, ``geco.version``, ``geco.nfe``, ``geco.ood_score``, ``geco.ood``,
  ``geco.warm_started``, ``geco.converged``;
- its children, placed from the scheduler's own timings (``InferResponse.timings``):
  ``decode`` (from the call's start until the job was queued: body or frame, images,
  validation), ``queue wait``, ``compute`` (``geco.nfe`` steps; the batch it shared is
  described by ``geco.step_rows``, the rows of the step that finished it, beside
  ``geco.batching`` and ``geco.max_batch_size``) and ``encode`` (from the result
  to the call's end: the reply, or where the worker thread already sent it, the loop's part).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from geco_server.runtime.settings import ServerSettings
    from geco_server.tracing_sdk import Tracing

EXPORTERS = "OTEL_TRACES_EXPORTER"
ENDPOINTS = ("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT", "OTEL_EXPORTER_OTLP_ENDPOINT")


def wanted(environ: Mapping[str, str]) -> bool:
    """Whether the environment asks for traces (see the module's docstring)."""
    if environ.get("OTEL_SDK_DISABLED", "").strip().lower() == "true":
        return False
    exporters = environ.get(EXPORTERS, "").strip().lower()
    if exporters:
        return exporters != "none"
    return any(environ.get(name, "").strip() for name in ENDPOINTS)


def setup(settings: ServerSettings, environ: Mapping[str, str] | None = None) -> Tracing | None:
    """The server's tracing (``instrument`` it on the service); None (and nothing done) when
    off. Called before the models load: a setting the SDK cannot serve (an unknown exporter
    or protocol, the extra missing) raises ``ValueError`` naming the variable, at once.
    """
    environ = os.environ if environ is None else environ
    if not wanted(environ):
        return None
    from geco_server import tracing_sdk

    return tracing_sdk.Tracing.from_environment(environ, settings)


def asgi(app: Any, tracing: Tracing | None) -> Any:
    """``app``, behind the incoming trace context's reader when tracing is on."""
    return app if tracing is None else tracing.asgi(app)


def grpc_interceptors(tracing: Tracing | None) -> list[Any]:
    """The gRPC server's interceptors for tracing (none when off)."""
    return [] if tracing is None else [tracing.grpc_interceptor()]
