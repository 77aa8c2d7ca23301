"""``geco-serve`` (also ``geco serve``): load the model repository, warm up, serve HTTP +
WebSocket and gRPC (one process, one event loop, the same schedulers) until SIGTERM.

Shutdown on SIGTERM or SIGINT: readiness goes false at once (gRPC health NOT_SERVING), the
listeners stop taking new connections, in-flight requests finish (up to
``--shutdown-grace-s``), then the schedulers drain and the process exits 0. A WebSocket
session is closed with 1012 once it owes no answer (``websocket/draining.py``). With
``--lame-duck-s`` the drain waits that long first, unready but still serving (``lame_duck.py``).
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

import uvicorn

from geco_server.codec.served import ServedCodec
from geco_server.grpc.server import GrpcServer, GrpcStartError
from geco_server.http.app import create_app
from geco_server.http.connections import ConnectionCapCounter, slow_client_protocol
from geco_server.http.infer import InferRoute
from geco_server.lame_duck import LameDuck
from geco_server.lerobot.server import start_lerobot
from geco_server.runtime.allocator import keep_large_buffers
from geco_server.runtime.auth import load_api_keys
from geco_server.runtime.collector import freeze_startup_heap
from geco_server.runtime.metrics import ServerMetrics
from geco_server.runtime.repository import RepositoryError, load_repository
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings, parse_settings
from geco_server.tracing import asgi as traced_asgi
from geco_server.tracing import grpc_interceptors
from geco_server.tracing import setup as setup_tracing
from geco_server.websocket.draining import DrainingWebSockets
from geco_server.websocket.openpi import OpenpiWebSockets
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
    # What decoding the models' requests needs, worked out once from their specs: every
    # transport reads it from the service.
    codec = ServedCodec.build(repository.metadata, settings, repository.default)
    return InferenceService(repository, settings, metrics, keys, codec)


async def serve(settings: ServerSettings) -> None:
    started = time.perf_counter()
    tracing = setup_tracing(settings)  # None unless OTEL_* ask; a bad one stops here, at once
    service = build_service(settings)
    if tracing is not None:
        tracing.instrument(service)
    # checks the TLS files before the warm-up
    grpc_server = GrpcServer(service, settings, grpc_interceptors(tracing))
    service.start()
    # The models, their warm-up and the modules loaded: never traversed by a collection again
    # (before any listener opens, so no client waits for this one).
    freeze_startup_heap()
    try:
        grpc_port = await grpc_server.start()
        lerobot = await start_lerobot(service, settings)  # None unless --lerobot-port
    except BaseException:
        await asyncio.to_thread(service.stop)
        raise
    # The raw ASGI routes a robot's requests take (openpi's WebSocket, HTTP infer), in front
    # of the FastAPI app that serves the rest and the OpenAPI schema.
    app = InferRoute(service, create_app(service))
    websockets = DrainingWebSockets(OpenpiWebSockets(service, app))
    lame_duck = LameDuck(websockets, service)
    config = uvicorn.Config(
        traced_asgi(lame_duck if settings.lame_duck_s > 0 else websockets, tracing),
        host=settings.host,
        port=settings.http_port,
        log_config=None,
        access_log=False,
        # The largest frame any served model can take (codec/limits.py), at most the flag's:
        # a bigger frame is refused at its header, before it is received and unmasked.
        ws_max_size=service.codec.limits.ws_message_bytes,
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
        name = signal.Signals(signum).name
        if settings.lame_duck_s > 0:
            log.info(
                "received %s: lame duck for %g s (unready, serving)", name, settings.lame_duck_s
            )
            await lame_duck.begin(grpc_server)
            await lame_duck.wait(settings.lame_duck_s)
            log.info("lame duck over: draining in-flight requests")
        else:
            log.info("received %s: draining in-flight requests", name)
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
        if draining:  # a second signal in the lame-duck phase: drain now
            lame_duck.cut_short()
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
        if lerobot is not None:
            await lerobot.stop(settings.shutdown_grace_s)
        await grpc_server.stop(settings.shutdown_grace_s)
        await asyncio.to_thread(service.stop)
        service.codec.close()
        if tracing is not None:
            await asyncio.to_thread(tracing.shutdown)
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
