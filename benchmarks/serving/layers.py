"""The cost of the layers a request crosses, alone: HTTP parsers, WebSocket routes.

Not part of ``run.py``: a microbenchmark behind issue 19's choices, run on its own
(``python benchmarks/serving/layers.py [--requests N]``). Each figure is the median CPU time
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
    config = Config(app=_http_app, lifespan="off", access_log=False, log_config=None)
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


def _session(app: Any, draining: bool = True) -> Timed:
    """One binary message in and out of a WebSocket session of ``app`` (ASGI, in memory)."""
    scope = {"type": "websocket", "path": "/", "headers": [], "query_string": b"", "root_path": ""}
    scope["app"] = app
    inbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    outbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    wrapped = DrainingWebSockets(app) if draining else app
    started: list[asyncio.Task[None]] = []

    async def once() -> None:
        if not started:
            inbox.put_nowait({"type": "websocket.connect"})
            started.append(asyncio.ensure_future(wrapped(scope, inbox.get, outbox.put)))
            assert (await outbox.get())["type"] == "websocket.accept"
        inbox.put_nowait({"type": "websocket.receive", "bytes": BODY})
        assert "bytes" in await outbox.get()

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


async def measure(requests: int) -> dict[str, float]:
    """Median CPU µs per request of each layer, variants taking turns in five rounds."""
    made = {name: make() for name, make in variants().items()}
    rounds: dict[str, list[float]] = {name: [] for name in made}
    for r in range(5):
        for name in list(made)[r % len(made) :] + list(made)[: r % len(made)]:
            rounds[name].append(await _time(made[name], requests // 5))
    return {name: statistics.median(v) for name, v in rounds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=5000)
    args = parser.parse_args()
    figures = asyncio.run(measure(args.requests))
    print("| layer | CPU µs per request (median) |\n|---|---:|")
    for name, us in figures.items():
        print(f"| {name} | {us} |")


if __name__ == "__main__":
    main()
