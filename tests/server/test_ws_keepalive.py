"""The WebSocket keep-alive of the served protocol (``websocket/protocol.py``, uvicorn's sans-I/O
one underneath): it pings an idle session, keeps one whose client answers, and closes one whose
client has gone silent (1011) once the ping timeout passes — what ``--client-timeout-s`` leaves
to the WebSocket ping timeout (``http/connections.py``).

The protocol runs over a real loopback TCP connection on a real event loop; the client is
websockets' sans-I/O protocol on a raw socket, so the test decides whether a ping is answered.
``test_uvicorn_floor.py`` runs this module at the lowest uvicorn pyproject allows.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import AsyncIterator
from typing import Any

import pytest
from uvicorn.config import Config
from uvicorn.server import ServerState
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.uri import parse_uri

from geco_server.websocket.protocol import LockstepWebSocketProtocol

pytestmark = pytest.mark.timeout(60)
PING_INTERVAL_S = 0.2
#: Long beside the interval: a client on a loaded machine still answers in time.
PING_TIMEOUT_S = 2.0
#: Bound of every read: a missing ping, close or reply fails the test in this time, never hangs.
WAIT_S = 10.0


async def accept_and_hold(scope: Any, receive: Any, send: Any) -> None:
    """An ASGI app that accepts the session and reads until the client goes."""
    assert (await receive())["type"] == "websocket.connect"
    await send({"type": "websocket.accept"})
    while (await receive())["type"] != "websocket.disconnect":
        pass


class RawClient:
    """A WebSocket client on a raw socket: it answers a ping only when told to."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.conn = ClientProtocol(parse_uri("ws://127.0.0.1/"), max_size=None)

    async def handshake(self) -> None:
        self.conn.send_request(self.conn.connect())
        await self.flush()
        while not any(isinstance(event, Response) for event in await self.events()):
            pass

    async def flush(self) -> None:
        data = b"".join(self.conn.data_to_send())
        if data:
            await asyncio.get_running_loop().sock_sendall(self.sock, data)

    async def events(self) -> list[Any]:
        """What the next read brings; an empty list once the server has closed the socket."""
        loop = asyncio.get_running_loop()
        data = await asyncio.wait_for(loop.sock_recv(self.sock, 1 << 16), WAIT_S)
        if not data:
            self.conn.receive_eof()
            return []
        self.conn.receive_data(data)
        return list(self.conn.events_received())

    async def next_frame(self) -> Frame | None:
        """The next frame the server sends; None when it closed the socket."""
        while True:
            events = await self.events()
            if not events:
                return None
            for event in events:
                if isinstance(event, Frame):
                    return event


@contextlib.asynccontextmanager
async def session() -> AsyncIterator[RawClient]:
    """A WebSocket session of :class:`LockstepWebSocketProtocol` over loopback, handshake done,
    with the keep-alive settings above."""
    loop = asyncio.get_running_loop()
    config = Config(
        app=accept_and_hold, ws=LockstepWebSocketProtocol, lifespan="off",
        ws_ping_interval=PING_INTERVAL_S, ws_ping_timeout=PING_TIMEOUT_S,
    )  # fmt: skip
    config.load()
    listener = socket.create_server(("127.0.0.1", 0))
    raw_client = socket.create_connection(listener.getsockname())
    raw_server, _ = listener.accept()
    listener.close()
    raw_client.setblocking(False)
    protocol = LockstepWebSocketProtocol(config, ServerState(), {}, _loop=loop)
    transport, _ = await loop.connect_accepted_socket(lambda: protocol, raw_server)
    client = RawClient(raw_client)
    try:
        await client.handshake()
        yield client
    finally:
        transport.close()
        raw_client.close()


def test_an_answered_ping_keeps_the_session_open() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        async with session() as client:
            until, pings = loop.time() + 1.5 * PING_TIMEOUT_S, 0
            while loop.time() < until:  # past the first ping's timeout
                frame = await client.next_frame()
                assert frame is not None and frame.opcode == Opcode.PING, frame
                await client.flush()  # the pong the client protocol queued
                pings += 1
            assert pings >= 3 and client.conn.close_rcvd is None

    asyncio.run(run())


def test_a_silent_client_is_closed_with_1011_after_the_ping_timeout() -> None:
    async def run() -> None:
        async with session() as client:
            frame = await client.next_frame()
            assert frame is not None and frame.opcode == Opcode.PING, frame
            # No pong: the next thing the server sends is its close, then it drops the socket.
            frame = await client.next_frame()
            assert frame is not None and frame.opcode == Opcode.CLOSE, frame
            assert client.conn.close_rcvd is not None and client.conn.close_rcvd.code == 1011
            assert await client.next_frame() is None

    asyncio.run(run())
