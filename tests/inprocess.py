"""The served stack in the test's own process: the tests of what the application decides
(request validation, the caps it enforces itself, API keys, error mapping) without a server
process to start.

    served = InProcessServer.start(repository, "--api-key-file", str(keys), grpc=True)
    served.client().post("/v1/models/toy/infer", json=...)     # starlette's TestClient
    with served.client().websocket_connect("/") as ws: ...     # an in-memory ASGI session
    served.policy_stub().Infer(...)                              # grpc.aio on a loopback port
    served.stop()

The settings come from ``geco-serve``'s own flag parser (no ``GECO_*`` environment), the
service is ``main.build_service``'s, the ASGI app is the stack ``main.serve`` hands uvicorn (the
openpi WebSocket route in front of the raw infer route in front of the FastAPI app, under the
drain layer), and the gRPC server is ``grpc/server.GrpcServer`` on an event loop thread of its
own. What only a socket or a process shows — uvicorn's connection cap and WebSocket frame limit,
TLS, the log, signals and the exit code — stays with ``server_harness.py``'s real processes.
"""

from __future__ import annotations

import argparse
import asyncio
import threading
import warnings
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
from starlette.exceptions import StarletteDeprecationWarning

with warnings.catch_warnings():
    # starlette 1.x would rather run its TestClient on httpx2; on httpx (the suite's) it works.
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from starlette.testclient import TestClient, WebSocketDenialResponse

from geco_server.grpc.server import GrpcServer
from geco_server.http.app import create_app
from geco_server.http.infer import InferRoute
from geco_server.main import build_service
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings, add_arguments, settings_from
from geco_server.websocket.draining import DrainingWebSockets
from geco_server.websocket.openpi import OpenpiWebSockets

__all__ = ["InProcessServer", "WebSocketDenialResponse", "served_app", "served_settings"]

#: Bound of starting and stopping the gRPC server's loop thread.
LOOP_TIMEOUT_S = 30.0
#: ``--threads 0`` leaves the test process's torch threads as they are.
BASE_FLAGS = ("--host", "127.0.0.1", "--grpc-port", "0", "--threads", "0")


def served_settings(repository: Path, *flags: str) -> ServerSettings:
    """``geco-serve``'s settings for these flags (the environment ignored)."""
    parser = argparse.ArgumentParser(prog="geco-serve")
    add_arguments(parser)
    argv = ["--model-repository", str(repository), *BASE_FLAGS, *flags]
    return settings_from(parser.parse_args(argv), {})


def served_app(service: InferenceService) -> Any:
    """The ASGI stack ``main.serve`` runs under uvicorn."""
    return DrainingWebSockets(OpenpiWebSockets(service, InferRoute(service, create_app(service))))


@dataclass
class InProcessServer:
    """A started service, its ASGI app and (when asked for) its gRPC server."""

    settings: ServerSettings
    service: InferenceService
    app: Any
    grpc_port: int | None = None
    _grpc: GrpcServer | None = None
    _loop: asyncio.AbstractEventLoop | None = None
    _thread: threading.Thread | None = None
    _channels: list[grpc.Channel] = field(default_factory=list)

    @classmethod
    def start(cls, repository: Path, *flags: str, grpc: bool = False) -> InProcessServer:
        settings = served_settings(repository, *flags)
        service = build_service(settings)
        service.start()
        served = cls(settings, service, served_app(service))
        try:
            if grpc:
                served._start_grpc()
        except BaseException:
            served.stop()
            raise
        return served

    def client(self, **kwargs: Any) -> TestClient:
        """An HTTP client of the app (an ``httpx.Client``); ``websocket_connect`` opens an
        in-memory WebSocket session. Errors the app raises instead of answering fail the test."""
        kwargs.setdefault("base_url", "http://127.0.0.1")
        return TestClient(self.app, **kwargs)

    @contextmanager
    def websocket(self, path: str = "/", **kwargs: Any) -> Iterator[Any]:
        """A WebSocket session of the app (starlette's ``WebSocketTestSession``)."""
        with self.client().websocket_connect(path, **kwargs) as session:
            yield session

    def channel(self) -> grpc.Channel:
        """A channel on the gRPC server, closed by :meth:`stop`."""
        assert self.grpc_port is not None, "start(..., grpc=True) serves gRPC"
        channel = grpc.insecure_channel(f"127.0.0.1:{self.grpc_port}")
        self._channels.append(channel)
        return channel

    def policy_stub(self) -> Any:
        from geco_client.proto.geco.v1 import policy_pb2_grpc

        return policy_pb2_grpc.PolicyServiceStub(self.channel())

    def stop(self) -> None:
        for channel in self._channels:
            channel.close()
        self._channels.clear()
        if self._grpc is not None and self._loop is not None:
            self._on_loop(self._grpc.stop(1.0))
            self._grpc = None
        if self._loop is not None and self._thread is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(LOOP_TIMEOUT_S)
            self._loop.close()
            self._loop = self._thread = None
        self.service.stop()

    def _start_grpc(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="in-process-grpc", daemon=True
        )
        self._thread.start()
        self.grpc_port = self._on_loop(self._serve_grpc())

    async def _serve_grpc(self) -> int:
        self._grpc = GrpcServer(self.service, self.settings)  # grpc.aio binds the running loop
        return await self._grpc.start()

    def _on_loop(self, coroutine: Any) -> Any:
        assert self._loop is not None
        future: Future[Any] = asyncio.run_coroutine_threadsafe(coroutine, self._loop)
        return future.result(LOOP_TIMEOUT_S)
