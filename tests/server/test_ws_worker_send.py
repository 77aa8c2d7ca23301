"""The one-request fast path on the wire: a reply sent from the model's worker thread.

The protocol (``websocket/protocol.py``) runs over a real loopback TCP connection on a real
event loop; the far end is a WebSocket client built on websockets' own sans-I/O protocol, so
every byte is parsed as a real client would. Then the whole server stack in process (the toy
model's scheduler and worker, the openpi route, uvicorn) with the stock openpi client: a lone
robot's answers leave from the worker thread and equal the policy's.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import uvicorn
from integration.support import observation as toy_observation
from server_harness import LONG_STEPS  # toy_service's limit: steps that keep its worker busy
from uvicorn.config import Config
from uvicorn.server import ServerState
from waiting import async_wait_for
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.uri import parse_uri

from geco.policy import PolicyRequest
from geco_server.http.app import create_app
from geco_server.websocket.draining import DrainingWebSockets
from geco_server.websocket.openpi import OpenpiWebSockets
from geco_server.websocket.protocol import WORKER_SEND, LockstepWebSocketProtocol

pytestmark = pytest.mark.timeout(120)
WAIT_S = 10.0


class App:
    """An ASGI app that accepts, then keeps what the connection offers and sends on request."""

    def __init__(self) -> None:
        self.from_worker: Callable[[bytes], bool] | None = None
        self.send: Any = None
        self.accepted = asyncio.Event()

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        assert (await receive())["type"] == "websocket.connect"
        self.from_worker = scope["extensions"].get(WORKER_SEND)
        self.send = send
        await send({"type": "websocket.accept"})
        self.accepted.set()
        while (await receive())["type"] != "websocket.disconnect":
            pass


class Client:
    """The far end: a raw socket speaking WebSocket through websockets' sans-I/O client."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.conn = ClientProtocol(parse_uri("ws://127.0.0.1/"), max_size=None)
        self.messages: list[bytes] = []

    async def handshake(self) -> None:
        loop = asyncio.get_running_loop()
        self.conn.send_request(self.conn.connect())
        await loop.sock_sendall(self.sock, b"".join(self.conn.data_to_send()))
        while not any(isinstance(e, Response) for e in await self._read()):
            pass

    async def receive(self, count: int) -> list[bytes]:
        while len(self.messages) < count:
            for event in await self._read():
                if isinstance(event, Frame) and event.opcode == Opcode.BINARY:
                    self.messages.append(bytes(event.data))
        return self.messages[:count]

    async def _read(self) -> list[Any]:
        data = await asyncio.wait_for(
            asyncio.get_running_loop().sock_recv(self.sock, 1 << 16), WAIT_S
        )
        assert data, "the server closed the connection"
        self.conn.receive_data(data)
        return list(self.conn.events_received())


@contextlib.asynccontextmanager
async def connection(app: App, tls: bool = False, small_buffers: bool = False) -> Any:
    """(protocol, client) over loopback TCP, handshake done."""
    loop = asyncio.get_running_loop()
    config = Config(app=app, ws=LockstepWebSocketProtocol, ws_ping_interval=None, lifespan="off")
    config.load()
    listener = socket.create_server(("127.0.0.1", 0))
    raw_client = socket.create_connection(listener.getsockname())
    raw_server, _ = listener.accept()
    listener.close()
    if small_buffers:  # so that a large frame cannot be written in one go
        raw_server.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        raw_client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    raw_client.setblocking(False)
    protocol = LockstepWebSocketProtocol(config, ServerState(), {}, _loop=loop)
    transport, _ = await loop.connect_accepted_socket(lambda: protocol, raw_server)
    if tls:
        protocol.scheme = "wss"  # as connection_made sets it for a TLS transport
    client = Client(raw_client)
    try:
        await client.handshake()
        await asyncio.wait_for(app.accepted.wait(), WAIT_S)
        yield protocol, client
    finally:
        transport.close()
        raw_client.close()


def on_a_thread(call: Callable[[], bool]) -> bool:
    """``call()`` run on another thread (as the worker runs it); its answer."""
    out: list[bool] = []
    thread = threading.Thread(target=lambda: out.append(call()))
    thread.start()
    thread.join(WAIT_S)
    assert out, "the call did not return"
    return out[0]


def test_a_message_sent_from_another_thread_reaches_the_client_whole() -> None:
    async def main() -> None:
        app = App()
        async with connection(app) as (_, client):
            assert app.from_worker is not None
            assert on_a_thread(lambda: app.from_worker(b"first"))
            await app.send({"type": "websocket.send", "bytes": b"second"})  # the loop's, after
            assert await client.receive(2) == [b"first", b"second"]

    asyncio.run(main())


def test_the_thread_declines_while_the_loop_holds_the_connection() -> None:
    async def main() -> None:
        app = App()
        async with connection(app) as (protocol, client):
            with protocol._writes.lock:  # the loop is in the middle of its own write or read
                assert not on_a_thread(lambda: app.from_worker(b"not now"))
            assert on_a_thread(lambda: app.from_worker(b"now"))
            assert await client.receive(1) == [b"now"]

    asyncio.run(main())


def test_what_the_socket_does_not_take_goes_out_first_from_the_loop() -> None:
    big = np.random.default_rng(0).integers(0, 256, 120_000, dtype=np.uint8).tobytes()

    async def main() -> None:
        app = App()
        async with connection(app, small_buffers=True) as (protocol, client):
            assert on_a_thread(lambda: app.from_worker(big))
            assert protocol._writes._unsent  # the socket took only part of the frame
            # While the rest waits for the loop, another thread's message is declined.
            assert not on_a_thread(lambda: app.from_worker(b"declined"))
            # The loop's send waits for the client to drain the rest, as any send would.
            after = app.send({"type": "websocket.send", "bytes": b"after"})
            _, received = await asyncio.gather(after, client.receive(2))
            assert received == [big, b"after"]

    asyncio.run(main())


def test_no_thread_send_on_a_closed_connection_or_over_tls() -> None:
    async def main() -> None:
        app = App()
        async with connection(app):
            await app.send({"type": "websocket.close", "code": 1000})
            assert not on_a_thread(lambda: app.from_worker(b"too late"))
        app = App()
        async with connection(app, tls=True):
            assert app.from_worker is None  # TLS records are written by the loop only

    asyncio.run(main())


@pytest.fixture
def sent(record_worker_sends: Any) -> list[tuple[str, bool]]:
    """(thread, sent) of every call of the protocol's worker-thread send."""
    return record_worker_sends(LockstepWebSocketProtocol)


def serving(service: Any, robot: Callable[[int], Any], during: Any = None) -> Any:
    """The openpi route's stack on a free loopback port while ``robot(port)`` runs on a thread;
    ``during(app)``: a coroutine run beside it on the server's loop."""
    app = DrainingWebSockets(OpenpiWebSockets(service, create_app(service)))
    config = uvicorn.Config(
        app, host="127.0.0.1", port=0, ws=LockstepWebSocketProtocol, lifespan="off",
        log_config=None, access_log=False,
    )  # fmt: skip
    server = uvicorn.Server(config)

    async def main() -> Any:
        serving = asyncio.ensure_future(server.serve())
        try:
            await async_wait_for(lambda: server.started, WAIT_S, "the server to start")
            port = server.servers[0].sockets[0].getsockname()[1]
            running = asyncio.ensure_future(asyncio.to_thread(robot, port))
            if during is not None:
                await during(app)
            return await running
        finally:
            server.should_exit = True
            await asyncio.wait_for(serving, WAIT_S)

    return asyncio.run(main())


def test_a_lone_robot_is_answered_from_the_worker_thread(
    toy_service: Any, sent: list[tuple[str, bool]]
) -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    name, policy = toy_service.model(None)
    observations = [toy_observation(i % 3, seed=i) for i in range(5)]

    def robot(port: int) -> list[dict[str, Any]]:
        client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        try:
            return [client.infer(obs) for obs in observations]
        finally:
            client._ws.close()

    replies = serving(toy_service, robot)
    assert sent == [(f"scheduler-{name}", True)] * len(observations)
    for obs, reply in zip(observations, replies, strict=True):
        seeded = {k: v for k, v in obs.items() if k != "seed"}
        (direct,) = policy.infer([PolicyRequest(seeded, seed=obs["seed"])])
        assert reply["nfe"] == direct.nfe
        np.testing.assert_allclose(reply["actions"], direct.actions, atol=1e-5)
        assert reply["server_timing"]["infer_ms"] > 0


def test_a_drain_closes_the_session_right_after_the_workers_answer(
    toy_service: Any, sent: list[tuple[str, bool]]
) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from geco_client import msgpack_numpy

    request = toy_observation(0, seed=1, max_steps=LONG_STEPS, tolerance=0.0)

    def robot(port: int) -> tuple[dict[str, Any], int | None]:
        with connect(f"ws://127.0.0.1:{port}/", compression=None, max_size=None) as ws:
            ws.recv()  # the metadata frame
            ws.send(msgpack_numpy.packb(request))
            reply = msgpack_numpy.unpackb(ws.recv())
            try:
                ws.recv(timeout=WAIT_S)
            except TimeoutError:
                return reply, None  # still open: the drain did not close it
            except ConnectionClosed as closed:
                return reply, closed.rcvd.code if closed.rcvd else None
            return reply, None

    async def drain_while_computing(app: DrainingWebSockets) -> None:
        await async_wait_for(lambda: toy_service.in_flight == 1, WAIT_S, "the request to run")
        app.begin_drain()  # the session is busy: closed once its answer is out

    reply, code = serving(toy_service, robot, drain_while_computing)
    assert reply["nfe"] == LONG_STEPS
    assert sent == [(f"scheduler-{toy_service.model(None)[0]}", True)]  # the worker's answer
    assert code == 1012
