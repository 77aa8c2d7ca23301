"""The WebSocket layer alone, end to end: our uvicorn stack vs starlette's route vs ``websockets``.

Three servers, each its own process on loopback, answer the same openpi-style exchange with no
model behind it — a binary msgpack-numpy frame in (the bundled model's observation, as the
stock openpi client packs it), the frame decoded, a fixed reply of the served shape packed and
sent back — so what differs is only the layers a message passes:

- ``uvicorn-raw``: what the server runs — uvicorn, ``websocket/protocol.py``'s lock-step
  protocol, a raw ASGI session loop (``websocket/openpi.py``'s shape);
- ``uvicorn-starlette``: the same uvicorn protocol under a starlette ``WebSocket`` route;
- ``websockets``: the ``websockets`` library's own asyncio server (what openpi-server runs),
  compression off as openpi's client asks.

One client (``websockets``' sync client, as openpi's) per server takes turns in blocks; per
message: the round trip's p50/p99 and the server process's CPU.

``python -m benchmarks.serving.ws_servers [--requests N]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the servers (``--serve``) import no more than they run
    from benchmarks.serving.common import LatencySummary

ROOT = Path(__file__).resolve().parents[2]
MODULE = "benchmarks.serving.ws_servers"
SERVE = "--serve"
VARIANTS = ("uvicorn-raw", "uvicorn-starlette", "websockets")


@dataclass(frozen=True)
class ServerRow:
    """One server's round trips and CPU ms per message, by clock (``server``, ``client``)."""

    latency: LatencySummary
    cpu_ms: dict[str, float]


def _reply() -> bytes:
    import numpy as np

    from geco_client import msgpack_numpy

    actions = np.zeros((32, 4), np.float32)  # the bundled model's chunk
    return msgpack_numpy.packb(
        {"actions": actions, "nfe": 5, "converged": True, "ood_score": 0.1, "ood": False,
         "seed": 1, "server_timing": {"infer_ms": 1.0}}
    )  # fmt: skip


async def _uvicorn(port: int, starlette: bool) -> None:
    import uvicorn
    from starlette.applications import Starlette
    from starlette.routing import WebSocketRoute
    from starlette.websockets import WebSocket

    from geco_client import msgpack_numpy
    from geco_server.http.connections import slow_client_protocol
    from geco_server.websocket.protocol import LockstepWebSocketProtocol

    reply = _reply()

    async def raw(scope: Any, receive: Any, send: Any) -> None:
        await receive()
        await send({"type": "websocket.accept"})
        while (message := await receive())["type"] == "websocket.receive":
            msgpack_numpy.unpackb(message["bytes"])
            await send({"type": "websocket.send", "bytes": reply})

    async def route(websocket: WebSocket) -> None:
        await websocket.accept()
        while True:
            message = await websocket.receive()
            if message["type"] != "websocket.receive":
                return
            msgpack_numpy.unpackb(message["bytes"])
            await websocket.send_bytes(reply)

    app = Starlette(routes=[WebSocketRoute("/", route)]) if starlette else raw
    config = uvicorn.Config(
        app, host="127.0.0.1", port=port, ws=LockstepWebSocketProtocol, lifespan="off",
        http=slow_client_protocol(10.0), log_config=None, access_log=False,
    )  # fmt: skip
    await uvicorn.Server(config).serve()


async def _websockets(port: int) -> None:
    from websockets.asyncio.server import serve

    from geco_client import msgpack_numpy

    reply = _reply()

    async def handler(websocket: Any) -> None:
        async for message in websocket:
            msgpack_numpy.unpackb(message)
            await websocket.send(reply)

    async with serve(handler, "127.0.0.1", port, compression=None, max_size=None):
        await asyncio.Future()


def serve(variant: str, port: int) -> None:
    if variant == "websockets":
        asyncio.run(_websockets(port))
    else:
        asyncio.run(_uvicorn(port, starlette=variant == "uvicorn-starlette"))


def measure(requests: int) -> dict[str, ServerRow]:
    import subprocess

    from websockets.sync.client import connect

    from benchmarks.serving.common import (
        FULL,
        interleaved,
        process_cpu_clock,
        summarize,
        this_process_cpu,
    )
    from benchmarks.serving.models import observation, served_policy, state_repository
    from geco_client import msgpack_numpy
    from geco_server.launcher import free_ports, stop

    with __import__("tempfile").TemporaryDirectory() as work:
        _, policy = served_policy(state_repository(Path(work)), "cpu")
    frame = msgpack_numpy.packb(observation(policy))
    ports = dict(zip(VARIANTS, free_ports(len(VARIANTS)), strict=True))
    procs = {
        v: subprocess.Popen([sys.executable, "-m", MODULE, SERVE, v, str(p)], cwd=ROOT)
        for v, p in ports.items()
    }
    try:
        opened = contextlib.ExitStack()
        conns = {v: opened.enter_context(_connect(connect, p)) for v, p in ports.items()}

        def call(conn: Any) -> Any:
            def once(_seed: int) -> None:
                conn.send(frame)
                conn.recv()

            return once

        cpu = {v: {"server": process_cpu_clock(procs[v].pid), "client": this_process_cpu}
               for v in VARIANTS}  # fmt: skip
        cpu_ms: dict[str, dict[str, float]] = {}
        ms = interleaved({v: call(c) for v, c in conns.items()}, requests, FULL.block,
                         FULL.warmup, cpu, cpu_ms)  # fmt: skip
        opened.close()
    finally:
        for p in procs.values():
            stop(p)
    return {v: ServerRow(summarize(ms[v]), cpu_ms[v]) for v in VARIANTS}


def _connect(connect: Any, port: int) -> Any:
    deadline = time.monotonic() + 30
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}/", compression=None, max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == SERVE:
        serve(sys.argv[2], int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=2000, help="messages per server")
    args = parser.parse_args()
    out = measure(args.requests)
    print("| server | p50 µs | p99 µs | server CPU µs / message | client CPU µs / message |")
    print("|---|---:|---:|---:|---:|")
    for v, s in out.items():
        cpu = s.cpu_ms
        print(f"| {v} | {1e3 * s.latency.p50_ms:.0f} | {1e3 * s.latency.p99_ms:.0f} | "
              f"{1e3 * cpu['server']:.0f} | {1e3 * cpu['client']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
