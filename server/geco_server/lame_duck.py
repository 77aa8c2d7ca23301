"""The lame-duck phase after SIGTERM (``--lame-duck-s``): unready, still serving.

A load balancer that only health-checks (no drain command before the signal) keeps sending
calls until its next failed check. So for ``--lame-duck-s`` seconds after SIGTERM the server
answers every readiness probe "not ready" — ``/readyz``, the Open Inference Protocol's
``/v2/health/ready`` and ``/v2/models/…/ready`` answer 503, gRPC health NOT_SERVING, the
Open Inference Protocol's gRPC ``ServerReady`` and ``ModelReady`` false — while it
still takes and answers every call; then the drain begins (``main.py``). Set it above the
balancer's time to notice: its check interval times the failures it needs, plus a timeout.

The phase ends early on a second SIGTERM/SIGINT (``cut_short``). With ``--lame-duck-s 0``
(the default) nothing here is in the request path.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re

from grpc_health.v1 import health_pb2
from starlette.types import ASGIApp, Receive, Scope, Send

from geco_server.grpc.server import SERVICES, GrpcServer
from geco_server.runtime.service import InferenceService

#: The readiness probes' paths (HTTP); liveness (``/healthz``, ``/v2/health/live``) stays 200.
READINESS_PATHS = re.compile(r"/(readyz|v2/health/ready|v2/models/[^/]+(/versions/[^/]+)?/ready)/?")


class LameDuck:
    """ASGI front of the server's app: readiness 503 once :meth:`begin` was called."""

    def __init__(self, app: ASGIApp, service: InferenceService) -> None:
        self.app = app
        self.service = service
        self.active = False
        self._cut = asyncio.Event()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.active and scope["type"] == "http" and READINESS_PATHS.fullmatch(scope["path"]):
            await self._not_ready(send)
            return
        await self.app(scope, receive, send)

    async def _not_ready(self, send: Send) -> None:
        body = json.dumps(
            {"ready": False, "lame_duck": True, "models": sorted(self.service.schedulers)}
        ).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
        await send({"type": "http.response.start", "status": 503, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    async def begin(self, grpc_server: GrpcServer) -> None:
        """Readiness false on every probe; calls are still taken."""
        self.active = True
        self.service.lame_duck = True  # the Open Inference Protocol's gRPC readiness
        for name in ("", *SERVICES):
            await grpc_server.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)

    async def wait(self, seconds: float) -> None:
        """The phase itself: ``seconds``, or less if :meth:`cut_short` is called."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._cut.wait(), seconds)

    def cut_short(self) -> None:
        self._cut.set()
