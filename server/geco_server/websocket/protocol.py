"""uvicorn's WebSocket protocol, made leaner for a lock-step client such as openpi's.

Two changes to ``WebSocketsSansIOProtocol``:

- **No pause/resume of the socket around every message.** uvicorn stops reading a WebSocket
  after each complete message until the app has taken it (``pause_reading``), then starts
  again (``resume_reading``): two ``epoll_ctl`` calls per request, each of which releases the
  GIL and waits to get it back from the model's worker thread — measured as ~10 % of the event
  loop's time with 16 clients. A lock-step client never has a second message in flight, so
  reading pauses only when a message arrives while an earlier one is still waiting for the
  app; a client that pipelines is throttled as by uvicorn's protocol, one message later.
- **A reply sent from the model's worker thread** (:meth:`send_from_thread`, offered to the
  app as the ASGI extension :data:`WORKER_SEND`). Answering from the event loop costs a
  cross-thread wake-up of the loop and then its cold run through the reply; the worker, which
  has just computed the answer, can frame and write it at once. ``http/thread_writes.py``
  keeps the two threads' writes apart: every loop-side path that touches the connection's
  sans-I/O state or writes to the socket holds its lock, which the worker only tries.
"""

from __future__ import annotations

from typing import Any

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.exceptions import InvalidState

from geco_server.http.thread_writes import SharedConnection

#: Messages that may wait for the app before reading pauses (uvicorn's own value is 0).
BACKLOG = 1
#: The ASGI extension: ``send(data: bytes) -> bool``, callable from any thread; True when the
#: binary message was sent (or handed to the loop, in order), False when the app must send it.
WORKER_SEND = "geco.websocket.send_from_thread"
#: The ASGI message an app sends after :data:`WORKER_SEND` took its reply, so the layers
#: around it (``draining.py``) see the reply's boundary; this protocol ignores it.
WORKER_SENT = "geco.websocket.sent_from_thread"


class LockstepWebSocketProtocol(SharedConnection, WebSocketsSansIOProtocol):
    # --- lock-step reading ------------------------------------------------------------------

    def send_receive_event_to_app(self) -> None:
        if self.read_paused or self.queue.qsize() >= BACKLOG:
            super().send_receive_event_to_app()  # pauses reading, as uvicorn does
            return
        self.read_paused = True  # tells the parent not to pause for this one message
        try:
            super().send_receive_event_to_app()
        finally:
            self.read_paused = False

    # --- the worker's send ------------------------------------------------------------------

    def handle_connect(self, event: Any) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)
        if scope is not None and self.scheme == "ws":  # TLS records are the loop's to write
            scope["extensions"][WORKER_SEND] = self.send_from_thread

    def send_from_thread(self, data: bytes) -> bool:
        """Send one binary message now, from the calling thread, if the connection is open,
        idle for writing and not held by the loop; False: nothing was done."""
        writes = self._writes
        if not writes.try_hold():
            return False
        try:
            if (
                self.close_sent
                or self.disconnected
                or not self.handshake_complete
                or self.initial_response is not None
                or not self.writable.is_set()
                or not writes.writable(self.transport)
            ):
                return False
            try:
                self.conn.send_binary(data)
            except InvalidState:
                return False
            writes.write(self.transport, self.loop, b"".join(self.conn.data_to_send()))
            return True
        finally:
            writes.release()

    # --- the loop-side paths that touch the connection, under the lock (and SharedConnection's)

    async def send(self, message: Any) -> None:
        if message["type"] == WORKER_SENT:
            return
        await self.writable.wait()  # outside the lock: a paused transport may wait here
        # super().send does not suspend now that the transport is writable.
        with self._writes.loop_side(self.transport):
            await super().send(message)

    def send_keepalive_ping(self) -> None:
        with self._writes.loop_side(self.transport):
            super().send_keepalive_ping()

    def keepalive_timeout(self) -> None:
        with self._writes.loop_side(self.transport):
            super().keepalive_timeout()
