"""The cost of the layers a request crosses, alone: HTTP parsers, WebSocket routes.

Not part of ``run.py``: a microbenchmark behind the request paths' choices, run on its own
(``python -m benchmarks.serving.layers [--requests N]``). Each figure is the median CPU time
per request, in one thread and one event loop, of the layer under test around a trivial
application, so the model, the scheduler and the network are out of the picture and the
figures hold on a loaded machine (they are warm-cache costs: a server that has just run its
model pays more):

- **HTTP**: one keep-alive ``POST`` of the benchmark's msgpack observation through uvicorn's
  h11 protocol and its httptools protocol (when ``httptools`` is installed), into an ASGI app
  that reads the body and answers 300 bytes; the socket is an in-memory transport.
- **WebSocket**: one binary message in and one out through an ASGI session, the route being
  FastAPI/starlette's (``APIRouter.websocket``, ``starlette.WebSocket``) or raw ASGI (what
  ``websocket/openpi.OpenpiWebSockets`` does), both behind ``DrainingWebSockets``.
- **HTTP infer**: one ``POST /v1/models/{m}/infer`` of the bundled model's msgpack observation,
  answered by a real ``InferenceService`` (its scheduler and worker running), through the
  FastAPI route or the raw ASGI one (``http/infer.InferRoute``, what the server runs). The
  figure is the event loop thread's CPU only: the model runs on the worker thread, so what is
  left is the route, the decode, the service's loop-side work and the reply. Beside them, the
  same request as one frame of an openpi WebSocket session (``websocket/openpi.py``).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import APIRouter, FastAPI, WebSocket
from uvicorn.config import Config
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.server import ServerState

from geco_server.websocket.draining import DrainingWebSockets

BODY = b"\x82" + b"\xa5seed\x03" + b"\xb1observation/state" + b"\xc4" + bytes([156]) + bytes(156)
REPLY = bytes(300)
Timed = Callable[[], Awaitable[None]]


class _Transport(asyncio.Transport):
    """An in-memory socket: what the protocol writes is kept, nothing is sent."""

    def __init__(self) -> None:
        super().__init__()
        self.written: list[bytes] = []
        self.closing = False

    def write(self, data: bytes | bytearray | memoryview) -> None:
        self.written.append(bytes(data))

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"peername": ("127.0.0.1", 5000), "sockname": ("127.0.0.1", 8000)}.get(name, default)

    def is_closing(self) -> bool:
        return self.closing

    def close(self) -> None:
        self.closing = True

    def pause_reading(self) -> None: ...

    def resume_reading(self) -> None: ...


async def _http_app(scope: Any, receive: Any, send: Any) -> None:
    more = True
    while more:
        message = await receive()
        more = message.get("more_body", False)
    headers = [(b"content-type", b"application/msgpack")]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    await send({"type": "http.response.body", "body": REPLY})


def http_request(protocol: type[asyncio.Protocol]) -> Timed:
    """One request answered through ``protocol`` on a kept-alive in-memory connection."""
    # The connection is kept alive across the other variants' turns, which can outlast
    # uvicorn's default 5 s keep-alive timeout (it would close the connection under the test).
    config = Config(
        app=_http_app, lifespan="off", access_log=False, log_config=None, timeout_keep_alive=3600
    )
    config.load()
    state = ServerState()
    request = (
        b"POST /v1/models/m/infer HTTP/1.1\r\nhost: 127.0.0.1:8000\r\n"
        b"content-type: application/msgpack\r\naccept: */*\r\n"
        b"content-length: " + str(len(BODY)).encode() + b"\r\n\r\n" + BODY
    )
    made: dict[str, Any] = {}

    async def once() -> None:
        if not made:
            proto = protocol(config=config, server_state=state, app_state={})  # type: ignore[call-arg]
            transport = _Transport()
            proto.connection_made(transport)
            made.update(proto=proto, transport=transport)
        transport = made["transport"]
        transport.written.clear()
        made["proto"].data_received(request)
        while not any(b"\r\n\r\n" in w or len(w) >= len(REPLY) for w in transport.written[1:]):
            await asyncio.sleep(0)

    return once


def _session(app: Any, draining: bool = True, body: bytes = BODY, greeting: int = 0) -> Timed:
    """One binary message in and out of a WebSocket session of ``app`` (ASGI, in memory);
    the session is opened on the first call, and the ``greeting`` frames it sends first (the
    openpi metadata frame) read then."""
    scope = {"type": "websocket", "path": "/", "headers": [], "query_string": b"",
             "root_path": "", "client": ("127.0.0.1", 5000), "app": app}  # fmt: skip
    inbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    outbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    wrapped = DrainingWebSockets(app) if draining else app
    started: list[asyncio.Task[None]] = []

    async def once() -> None:
        if not started:
            inbox.put_nowait({"type": "websocket.connect"})
            started.append(asyncio.ensure_future(wrapped(scope, inbox.get, outbox.put)))
            assert (await outbox.get())["type"] == "websocket.accept"
            for _ in range(greeting):
                assert "bytes" in await outbox.get()
        inbox.put_nowait({"type": "websocket.receive", "bytes": body})
        reply = await outbox.get()
        assert "bytes" in reply, reply

    return once


def starlette_route() -> Timed:
    router = APIRouter()

    @router.websocket("/")
    async def echo(websocket: WebSocket) -> None:
        await websocket.accept()
        while True:
            message = await websocket.receive()
            if message["type"] != "websocket.receive":
                return
            await websocket.send_bytes(REPLY)

    app = FastAPI()
    app.include_router(router)
    return _session(app)


def raw_route() -> Timed:
    async def echo(scope: Any, receive: Any, send: Any) -> None:
        await receive()  # websocket.connect
        await send({"type": "websocket.accept"})
        while True:
            message = await receive()
            if message["type"] != "websocket.receive":
                return
            await send({"type": "websocket.send", "bytes": REPLY})

    return _session(echo)


def infer_routes(service: Any, model: str, body: bytes) -> dict[str, Callable[[], Timed]]:
    from geco_server.http.app import create_app
    from geco_server.http.infer import InferRoute

    fastapi = create_app(service)
    return {
        "http_infer_fastapi_route": lambda: _infer(fastapi, model, body),
        "http_infer_raw_route": lambda: _infer(InferRoute(service, fastapi), model, body),
        "ws_openpi_session_infer": lambda: openpi_session(service, body),
    }


def openpi_session(service: Any, body: bytes) -> Timed:
    """One request frame answered by an openpi WebSocket session over ``service``, the
    session's metadata frame read on the first call."""
    from geco_server.websocket.openpi import OpenpiWebSockets

    return _session(OpenpiWebSockets(service, _http_app), body=body, greeting=1)


def _infer(app: Any, model: str, body: bytes) -> Timed:
    """One infer request into ``app`` (ASGI, in memory), answered 200."""
    headers = [
        (b"content-type", b"application/msgpack"),
        (b"content-length", str(len(body)).encode()),
    ]
    scope = {"type": "http", "method": "POST", "path": f"/v1/models/{model}/infer",
             "raw_path": f"/v1/models/{model}/infer".encode(), "root_path": "",
             "query_string": b"", "headers": headers, "client": ("127.0.0.1", 5000),
             "server": ("127.0.0.1", 8000), "scheme": "http", "http_version": "1.1",
             "asgi": {"version": "3.0"}}  # fmt: skip

    async def once() -> None:
        sent: list[dict[str, Any]] = []
        messages = iter([{"type": "http.request", "body": body, "more_body": False}])

        async def receive() -> dict[str, Any]:
            return next(messages, {"type": "http.disconnect"})

        async def send(message: dict[str, Any]) -> None:
            sent.append(message)

        await app({**scope, "app": app}, receive, send)
        assert sent[0]["status"] == 200, sent

    return once


async def _time(timed: Timed, requests: int) -> float:
    for _ in range(max(20, requests // 10)):
        await timed()
    cpu = []
    for _ in range(requests):
        started = time.thread_time()
        await timed()
        cpu.append(time.thread_time() - started)
    return round(statistics.median(cpu) * 1e6, 1)


def variants() -> dict[str, Callable[[], Timed]]:
    out: dict[str, Callable[[], Timed]] = {"http_h11": lambda: http_request(H11Protocol)}
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    except ImportError:
        pass
    else:
        out["http_httptools"] = lambda: http_request(HttpToolsProtocol)
    out["ws_starlette_route"] = starlette_route
    out["ws_raw_asgi"] = raw_route
    return out


async def measure(requests: int, more: dict[str, Callable[[], Timed]]) -> dict[str, float]:
    """Median CPU µs per request of each layer, variants taking turns in five rounds."""
    made = {name: make() for name, make in {**variants(), **more}.items()}
    rounds: dict[str, list[float]] = {name: [] for name in made}
    for r in range(5):
        for name in list(made)[r % len(made) :] + list(made)[: r % len(made)]:
            rounds[name].append(await _time(made[name], requests // 5))
    return {name: statistics.median(v) for name, v in rounds.items()}


def _with_service(requests: int) -> dict[str, float]:
    """Every layer, the infer routes over the bundled model served in this process."""
    import tempfile
    from pathlib import Path

    import torch

    from benchmarks.serving.models import observation, state_repository
    from geco_client import msgpack_numpy
    from geco_server.main import build_service
    from geco_server.runtime.settings import ServerSettings

    torch.set_num_threads(1)  # as the servers run (--threads 1)
    with tempfile.TemporaryDirectory(prefix="geco-layers-") as work:
        settings = ServerSettings(model_repository=str(state_repository(Path(work))), threads=1)
        service = build_service(settings)
        service.start()
        try:
            model = service.repository.default
            body = msgpack_numpy.packb({**observation(service.repository.policies[model]),
                                        "seed": 3})  # fmt: skip
            return asyncio.run(measure(requests, infer_routes(service, model, body)))
        finally:
            service.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=5000)
    args = parser.parse_args()
    figures = _with_service(args.requests)
    print("| layer | CPU µs per request (median) |\n|---|---:|")
    for name, us in figures.items():
        print(f"| {name} | {us} |")


if __name__ == "__main__":
    main()
