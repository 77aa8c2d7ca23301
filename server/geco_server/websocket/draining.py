"""WebSocket sessions during a drain: closed with 1012 at their next request boundary.

A session is held to one replica (a load balancer cannot move it), so answering its next
requests UNAVAILABLE would only turn into client errors; a closed connection tells every
client to reconnect — to another replica — and send again (the openpi protocol has no error a
client could retry on). :class:`DrainingWebSockets` wraps the ASGI app: once ``begin_drain``
is called, an idle session is closed at once, a busy one right after the answer it owes, and a
new handshake is refused 503 (a load balancer retries it elsewhere). Until then it costs a
session two flags per message: no task, no timer.
"""

from __future__ import annotations

import asyncio
from typing import Any

from geco_server.websocket.protocol import WORKER_SENT

CLOSE_CODE = 1012  # service restart
#: What marks the answer a busy session owed: its send, or the note that the worker sent it.
REPLIES = ("websocket.send", WORKER_SENT)
_DISCONNECTED = {"type": "websocket.disconnect", "code": CLOSE_CODE}


class _Session:
    """One WebSocket's state as the drain sees it."""

    def __init__(self, send: Any) -> None:
        self.send = send
        self.accepted = False
        self.busy = False  # a request received whose answer is not sent yet
        self.closed = False

    async def close(self) -> None:
        if not self.closed:
            self.closed = True
            await self.send({"type": "websocket.close", "code": CLOSE_CODE, "reason": "draining"})


class DrainingWebSockets:
    def __init__(self, app: Any) -> None:
        self.app = app
        self.draining = False
        self._sessions: set[_Session] = set()
        self._closing: set[asyncio.Task[None]] = set()  # keeps the close tasks referenced

    def begin_drain(self) -> None:
        """From now on: idle sessions closed now, busy ones after their answer, none new."""
        self.draining = True
        for session in self._sessions:
            if session.accepted and not session.busy:
                task = asyncio.ensure_future(session.close())
                self._closing.add(task)
                task.add_done_callback(self._closing.discard)

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        if self.draining:
            await _refuse(scope, receive, send)
            return
        session = _Session(send)

        async def guarded_receive() -> Any:
            if session.closed:
                return _DISCONNECTED
            message = await receive()
            if message["type"] == "websocket.receive":
                if self.draining:  # a request after the drain began: not ours to answer
                    await session.close()
                    return _DISCONNECTED
                session.busy = True
            return message

        async def guarded_send(message: Any) -> None:
            if session.closed:
                return
            await send(message)
            if message["type"] == "websocket.accept":
                session.accepted = True
            elif message["type"] in REPLIES and session.busy:
                session.busy = False  # the answer it owed (sent now, or by the model's worker)
                if self.draining:
                    await session.close()

        self._sessions.add(session)
        try:
            await self.app(scope, guarded_receive, guarded_send)
        finally:
            self._sessions.discard(session)


async def _refuse(scope: Any, receive: Any, send: Any) -> None:
    """The handshake answered 503 (a load balancer retries it on another replica)."""
    if (await receive())["type"] != "websocket.connect":
        return
    if "websocket.http.response" not in scope.get("extensions", {}):
        await send({"type": "websocket.close", "code": CLOSE_CODE})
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
