"""``geco-serve`` (also ``geco serve``): load the model repository, warm up, serve HTTP +
WebSocket and gRPC (one process, one event loop, the same schedulers) until SIGTERM.

Shutdown on SIGTERM or SIGINT: readiness goes false at once (gRPC health NOT_SERVING), the
listeners stop taking new connections, in-flight requests finish (up to
``--shutdown-grace-s``), then the schedulers drain and the process exits 0. A WebSocket
session is closed with 1012 once it owes no answer (``DrainingWebSockets``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

import uvicorn

from geco_server.codec.limits import served_limits
from geco_server.grpc.server import GrpcServer, GrpcStartError
from geco_server.http.app import create_app
from geco_server.http.limits import ConnectionCapCounter, slow_client_protocol
from geco_server.runtime.allocator import keep_large_buffers
from geco_server.runtime.auth import load_api_keys
from geco_server.runtime.metrics import ServerMetrics
from geco_server.runtime.repository import RepositoryError, load_repository
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings, parse_settings
from geco_server.websocket.protocol import LockstepWebSocketProtocol

log = logging.getLogger("geco_server")


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry)


#: ``Authorization: <scheme> <credential>`` anywhere in a log line (websockets logs the
#: handshake's headers at debug level, uvicorn's h11 too): the credential is replaced.
_CREDENTIAL = re.compile(r"(?i)(authorization['\"]?\s*[:=,]\s*b?['\"]?)([^\r\n'\"]+)")


class RedactCredentials(logging.Filter):
    """Keys never reach the log: the value of any Authorization header is redacted."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "uthorization" in message or "UTHORIZATION" in message:
            record.msg, record.args = _CREDENTIAL.sub(r"\1[redacted]", message), None
        return True


class DrainingWebSockets:
    """ASGI middleware: while the server drains, a WebSocket session ends with close code 1012
    (service restart) at its next request boundary, instead of answering its next requests
    UNAVAILABLE: an idle session at once, a busy one right after the answer it owes. A session
    is held to one replica (a load balancer cannot move it), so the client must reconnect
    — to another replica — and send again; a closed connection tells every client to (the
    openpi protocol has no error code a client could retry on). A new session while draining
    is refused 503 at its handshake, which a load balancer retries elsewhere."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.draining = asyncio.Event()

    def begin_drain(self) -> None:
        self.draining.set()

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        if self.draining.is_set():  # a new session while draining: 503, as any new request
            await self._refuse(scope, receive, send)
            return
        busy = accepted = closed = False
        drained = self.draining

        async def close() -> dict[str, Any]:
            nonlocal closed
            if not closed:
                closed = True
                await send({"type": "websocket.close", "code": 1012, "reason": "draining"})
            return {"type": "websocket.disconnect", "code": 1012}

        async def guarded_receive() -> Any:
            nonlocal busy
            if closed:
                return {"type": "websocket.disconnect", "code": 1012}
            if not accepted or busy:
                return await receive()
            message_task = asyncio.ensure_future(receive())
            drain_task = asyncio.ensure_future(drained.wait())
            await asyncio.wait({message_task, drain_task}, return_when=asyncio.FIRST_COMPLETED)
            drain_task.cancel()
            if not message_task.done():  # idle when the drain began: end the session now
                message_task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await message_task
                return await close()
            message = message_task.result()
            if message["type"] == "websocket.receive":
                if drained.is_set():  # a request after the drain began: not ours to answer
                    return await close()
                busy = True
            return message

        async def guarded_send(message: Any) -> None:
            nonlocal accepted, busy
            if closed:
                return
            await send(message)
            if message["type"] == "websocket.accept":
                accepted = True
            elif message["type"] == "websocket.send" and busy:
                busy = False  # the answer it owed
                if drained.is_set():
                    await close()

        await self.app(scope, guarded_receive, guarded_send)

    @staticmethod
    async def _refuse(scope: Any, receive: Any, send: Any) -> None:
        """The handshake answered 503 (a load balancer retries it on another replica)."""
        if (await receive())["type"] != "websocket.connect":
            return
        if "websocket.http.response" not in scope.get("extensions", {}):
            await send({"type": "websocket.close", "code": 1012})
            return
        body = b"UNAVAILABLE: the server is shutting down; retry on another replica\n"
        await send(
            {
                "type": "websocket.http.response.start",
                "status": 503,
                "headers": [(b"content-type", b"text/plain"), (b"retry-after", b"1")],
            }
        )
        await send({"type": "websocket.http.response.body", "body": body})


def configure_logging(settings: ServerSettings) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(RedactCredentials())
    if settings.log_format == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(settings.log_level.upper())


def build_service(settings: ServerSettings) -> InferenceService:
    import torch

    keep_large_buffers()  # before the models load: no mmap/munmap per camera frame
    if settings.threads > 0:
        torch.set_num_threads(settings.threads)
    if settings.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {settings.device}: CUDA is not available on this machine")
    keys = load_api_keys(settings.api_key_file) if settings.api_key_file else frozenset()
    repository = load_repository(
        settings.model_repository, settings.device, settings.default_model, settings.skip_bad_models
    )
    metrics = ServerMetrics(
        max_nfe=max(p.cfg.sampler.max_steps for p in repository.policies.values())
    )
    return InferenceService(repository, settings, metrics, keys)


async def serve(settings: ServerSettings) -> None:
    started = time.perf_counter()
    service = build_service(settings)
    grpc_server = GrpcServer(service, settings)  # checks the TLS files before the warm-up
    service.start()
    try:
        grpc_port = await grpc_server.start()
    except BaseException:
        await asyncio.to_thread(service.stop)
        raise
    websockets = DrainingWebSockets(create_app(service))
    config = uvicorn.Config(
        websockets,
        host=settings.host,
        port=settings.http_port,
        log_config=None,
        access_log=False,
        # The largest frame any served model can take (codec/limits.py), at most the flag's:
        # a bigger frame is refused at its header, before it is received and unmasked.
        ws_max_size=served_limits(service).ws_message_bytes,
        # uvicorn answers 503 once this many connections are open (it counts the asking one).
        limit_concurrency=settings.max_connections + 1,
        http=slow_client_protocol(settings.client_timeout_s),
        ws=LockstepWebSocketProtocol,
        ws_ping_interval=20.0,
        ws_ping_timeout=60.0,
        timeout_graceful_shutdown=int(settings.shutdown_grace_s),
        lifespan="off",
        ssl_certfile=settings.tls_cert_file,
        ssl_keyfile=settings.tls_key_file,
    )
    server = uvicorn.Server(config)
    refusals = ConnectionCapCounter(lambda: service.count("http"))
    logging.getLogger("uvicorn.error").addFilter(refusals)
    # Our handlers drain first (see begin_shutdown); uvicorn's own would close the listener and
    # the open WebSockets at once, losing in-flight answers.
    server.capture_signals = contextlib.nullcontext  # type: ignore[method-assign,assignment]
    loop = asyncio.get_running_loop()

    async def drain_then_exit(signum: int) -> None:
        log.info("received %s: draining in-flight requests", signal.Signals(signum).name)
        service.begin_drain()
        websockets.begin_drain()
        await grpc_server.begin_drain()
        if not await service.drained(settings.shutdown_grace_s):
            log.warning("grace period over with %d requests in flight", service.in_flight)
        server.should_exit = True

    draining: set[asyncio.Task[None]] = set()  # keeps the drain task referenced

    def begin_shutdown(signum: int) -> None:
        if service.draining:
            server.force_exit = True  # a second signal: stop now
            return
        draining.add(loop.create_task(drain_then_exit(signum)))

    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, begin_shutdown, signum)
    log.info(
        "serving %s (default %s) on %s://%s:%d and gRPC %s:%d, ready in %.2f s",
        sorted(service.schedulers),
        service.repository.default,
        "https" if settings.tls_cert_file else "http",
        settings.host,
        settings.http_port,
        settings.host,
        grpc_port,
        time.perf_counter() - started,
    )
    try:
        await server.serve()
    finally:
        await grpc_server.stop(settings.shutdown_grace_s)
        await asyncio.to_thread(service.stop)
        logging.getLogger("uvicorn.error").removeFilter(refusals)
        log.info("stopped")


def main(argv: Sequence[str] | None = None) -> int:
    try:
        settings = parse_settings(argv)
    except ValueError as exc:
        print(f"geco-serve: error: {exc}", file=sys.stderr)
        return 2
    return run(settings)


def run(settings: ServerSettings) -> int:
    configure_logging(settings)
    try:
        asyncio.run(serve(settings))
    except (RepositoryError, GrpcStartError, ValueError) as exc:
        log.error("%s", exc)
        print(f"geco-serve: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
