"""The gRPC server on ``--grpc-port`` (8001), in the same process and event loop as HTTP.

It serves ``geco.v1.PolicyService``, the Open Inference Protocol's
``inference.GRPCInferenceService``, ``grpc.health.v1.Health`` and server reflection, all over
the one ``InferenceService`` (so the same schedulers batch gRPC, HTTP and WebSocket clients).

- **Health** follows readiness: SERVING once every model is warmed up, NOT_SERVING for good
  from the moment a drain begins (for the whole server, ``""``, and each service by name).
- **Messages** received up to what the served models' largest request can need (their specs
  times ``--max-batch-size`` rows, ``codec/limits.py``), at most ``--max-request-bytes``;
  sent up to ``--max-request-bytes`` (64 MiB by default). protobuf parses a whole message
  before our code sees it, so the receive limit is what bounds that cost.
- **Keepalive** made for robots that hold a connection open between episodes: the server
  pings an idle connection every minute to find dead peers, and accepts client pings as often
  as every 5 s, with or without calls in flight, never answering them with GOAWAY
  ``too_many_pings``. Idle connections are never closed by the server.
- **Bad messages**: a request that is not valid protobuf is INVALID_ARGUMENT, not UNKNOWN.
- **API key**: ``authorization`` metadata, checked when ``--api-key-file`` is given, except
  for reflection and (unless ``--auth-health``) health and the OIP liveness/readiness probes.
- **Concurrency**: at most ``--max-grpc-calls`` calls (streams count as one) in flight;
  more are answered RESOURCE_EXHAUSTED at once.
- **TLS** when ``--tls-cert-file`` and ``--tls-key-file`` are both given.
- **Drain** (SIGTERM): health goes NOT_SERVING, open streams finish the answers they owe
  and end with UNAVAILABLE, new calls get UNAVAILABLE, and ``stop`` waits for the rest.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Sequence
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import SERVICE_NAME as HEALTH_SERVICE
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection

from geco_client.proto.geco.v1 import policy_pb2_grpc
from geco_client.proto.inference import grpc_inference_pb2_grpc
from geco_server.grpc import policy as grpc_policy
from geco_server.grpc.bounds import WireBoundsInterceptor, request_shapes
from geco_server.grpc.interceptors import (
    ApiKeyInterceptor,
    CallLimitInterceptor,
    StrictDecodingInterceptor,
)
from geco_server.grpc.streams import StreamRegistry
from geco_server.oip import grpc as oip_grpc
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings

log = logging.getLogger(__name__)

SERVICES = (grpc_policy.SERVICE_NAME, oip_grpc.SERVICE_NAME)
#: Methods that answer without an API key: tooling, and the probes unless ``--auth-health``.
TOOLING_METHODS = (f"/{reflection.SERVICE_NAME}/", "/grpc.reflection.v1.ServerReflection/")
PROBE_METHODS = (
    f"/{HEALTH_SERVICE}/",
    f"/{oip_grpc.SERVICE_NAME}/ServerLive",
    f"/{oip_grpc.SERVICE_NAME}/ServerReady",
    f"/{oip_grpc.SERVICE_NAME}/ModelReady",
)
OPEN_METHODS = (*TOOLING_METHODS, *PROBE_METHODS)


def open_methods(settings: ServerSettings) -> tuple[str, ...]:
    return TOOLING_METHODS if settings.auth_health else OPEN_METHODS


READINESS_POLL_S = 0.25


class GrpcStartError(RuntimeError):
    """The gRPC server cannot start (bad TLS files, a port that cannot be bound)."""


def server_options(
    settings: ServerSettings, receive_bytes: int | None = None
) -> list[tuple[str, int]]:
    """``receive_bytes``: the largest request message, what the served models' specs can need
    (``codec.limits.ServedLimits.grpc_message_bytes``); ``--max-request-bytes`` without it."""
    limit = settings.max_request_bytes
    receive = limit if receive_bytes is None else min(limit, receive_bytes)
    return [
        ("grpc.max_receive_message_length", receive),
        ("grpc.max_send_message_length", limit),
        ("grpc.keepalive_time_ms", 60_000),
        ("grpc.keepalive_timeout_ms", 20_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.http2.min_recv_ping_interval_without_data_ms", 5_000),
        ("grpc.http2.max_ping_strikes", 0),
        # A second server on a taken port must fail loudly, not silently share connections.
        ("grpc.so_reuseport", 0),
    ]


def server_credentials(settings: ServerSettings) -> grpc.ServerCredentials | None:
    cert, key = settings.tls_cert_file, settings.tls_key_file
    if not cert and not key:
        return None
    if not (cert and key):
        raise GrpcStartError("TLS needs both --tls-cert-file and --tls-key-file")
    try:
        chain, private = Path(cert).read_bytes(), Path(key).read_bytes()
    except OSError as exc:
        raise GrpcStartError(f"cannot read the TLS certificate or key: {exc}") from exc
    return grpc.ssl_server_credentials([(private, chain)])


def address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


class GrpcServer:
    def __init__(
        self,
        service: InferenceService,
        settings: ServerSettings,
        outer_interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
    ) -> None:
        """``outer_interceptors`` run before the server's own (tracing's context reader)."""
        self.service = service
        self.settings = settings
        self.streams = StreamRegistry()
        self.health = health_aio.HealthServicer()
        self.port: int | None = None
        self.credentials = server_credentials(settings)
        self._watcher: asyncio.Task[None] | None = None
        limits = service.codec.limits  # what the served models' requests can need
        self.server = grpc.aio.server(
            interceptors=[
                *outer_interceptors,
                # Outermost first: calls beyond the cap are refused (and counted) before the key.
                CallLimitInterceptor(service, settings.max_grpc_calls),
                ApiKeyInterceptor(service, open_methods(settings)),
                # A request's fields counted on the wire (the models' bounds), then parsed.
                WireBoundsInterceptor(request_shapes(limits)),
                StrictDecodingInterceptor(f"/{name}/" for name in SERVICES),
            ],
            options=server_options(settings, limits.grpc_message_bytes),
        )
        policy_pb2_grpc.add_PolicyServiceServicer_to_server(
            grpc_policy.PolicyServicer(service, self.streams), self.server
        )
        grpc_inference_pb2_grpc.add_GRPCInferenceServiceServicer_to_server(
            oip_grpc.InferenceServicer(service, self.streams), self.server
        )
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (*SERVICES, HEALTH_SERVICE, reflection.SERVICE_NAME), self.server
        )

    async def start(self) -> int:
        """Bind and start serving; the port bound."""
        target = address(self.settings.host, self.settings.grpc_port)
        try:
            if self.credentials is None:
                port = self.server.add_insecure_port(target)
            else:
                port = self.server.add_secure_port(target, self.credentials)
        except RuntimeError as exc:
            raise GrpcStartError(f"cannot serve gRPC on {target}: {exc}") from exc
        if not port:
            raise GrpcStartError(f"cannot serve gRPC on {target}")
        self.port = port
        await self._set_health(self.service.ready)
        await self.server.start()
        self._watcher = asyncio.create_task(self._follow_readiness())
        return port

    async def _set_health(self, ready: bool) -> None:
        status = (
            health_pb2.HealthCheckResponse.SERVING
            if ready
            else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for name in ("", *SERVICES):
            await self.health.set(name, status)

    async def _follow_readiness(self) -> None:
        ready = self.service.ready
        while not self.streams.draining:
            await asyncio.sleep(READINESS_POLL_S)
            if self.service.ready != ready:
                ready = self.service.ready
                await self._set_health(ready)

    async def begin_drain(self) -> None:
        """NOT_SERVING for good, and every open stream told to finish up."""
        await self.health.enter_graceful_shutdown()
        self.streams.drain()

    async def stop(self, grace_s: float) -> None:
        """Refuse new calls, give the running ones ``grace_s``, then cancel what is left."""
        if not self.streams.draining:
            await self.begin_drain()
        if self._watcher is not None:
            self._watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watcher
        await self.server.stop(grace_s)
        log.info("gRPC server stopped")
