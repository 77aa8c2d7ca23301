"""uvicorn's WebSocket protocol, made leaner for a lock-step client such as openpi's.

Two changes to ``WebSocketsSansIOProtocol``:

- **No pause/resume of the socket around every message.** uvicorn stops reading a WebSocket
  after each complete message until the app has taken it (``pause_reading``), then starts
  again (``resume_reading``): two ``epoll_ctl`` calls per request, each of which releases the
  GIL and waits to get it back from the model's worker thread — measured as ~10 % of the event
  loop's time with 16 clients. A lock-step client never has a second message in flight, so
  reading pauses only when a message arrives while an earlier one is still waiting for the
  app; a client that pipelines is throttled exactly as before, one message later.
- **A reply sent from the model's worker thread** (:meth:`send_from_thread`, offered to the
  app as the ASGI extension :data:`WORKER_SEND`). Answering from the event loop costs a
  cross-thread wake-up of the loop and then its cold run through the reply; the worker, which
  has just computed the answer, can frame and write it at once. Every loop-side path that
  touches the connection's state or writes to the socket holds :attr:`_wire`, and the worker
  only ever *tries* it, so neither thread waits on the other for more than a frame's write:
  if the loop holds it, the connection is closing, a write is still buffered, or it is TLS,
  the worker declines and the loop sends as before. What the socket does not take at once
  is written by the loop, ahead of anything else it writes.
"""

from __future__ import annotations

import os
import threading
from typing import Any

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.exceptions import InvalidState

#: Messages that may wait for the app before reading pauses (uvicorn's own value is 0).
BACKLOG = 1
#: The ASGI extension: ``send(data: bytes) -> bool``, callable from any thread; True when the
#: binary message was sent (or handed to the loop, in order), False when the app must send it.
WORKER_SEND = "geco.websocket.send_from_thread"
#: The ASGI message an app sends after :data:`WORKER_SEND` took its reply, so the layers
#: around it (``draining.py``) see the reply's boundary; this protocol ignores it.
WORKER_SENT = "geco.websocket.sent_from_thread"


class LockstepWebSocketProtocol(WebSocketsSansIOProtocol):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._wire = threading.RLock()  # the sans-I/O connection state and socket writes
        self._unsent = b""  # a worker's frame the socket did not take at once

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
        if not self._wire.acquire(blocking=False):
            return False
        try:
            transport = self.transport
            if (
                self.close_sent
                or self.disconnected
                or not self.handshake_complete
                or self.initial_response is not None
                or not self.writable.is_set()
                or transport.is_closing()
                or transport.get_write_buffer_size()
                or self._unsent
            ):
                return False
            socket = transport.get_extra_info("socket")
            if socket is None or socket.gettimeout() != 0.0:  # a blocking write would stall
                return False
            try:
                self.conn.send_binary(data)
            except InvalidState:
                return False
            frame = b"".join(self.conn.data_to_send())
            try:
                # The loop closes this socket only on a later iteration than the one in which
                # the transport starts closing, which the check above, under the lock, saw not
                # begin: the descriptor is still this connection's.
                written = os.write(socket.fileno(), frame)
            except (BlockingIOError, InterruptedError):
                written = 0
            except OSError:
                written = 0  # the loop's write meets the same error and closes as usual
            if written < len(frame):
                self._unsent = frame[written:]
                self.loop.call_soon_threadsafe(self._flush_unsent)
            return True
        finally:
            self._wire.release()

    def _flush_unsent(self) -> None:
        with self._wire:
            self._write_unsent()

    def _write_unsent(self) -> None:
        # Loop thread, lock held: what a worker's send left goes out before anything newer.
        if self._unsent:
            rest, self._unsent = self._unsent, b""
            self.transport.write(rest)

    # --- every loop-side path that touches the connection, under the lock --------------------

    def data_received(self, data: bytes) -> None:
        with self._wire:
            self._write_unsent()
            super().data_received(data)

    async def send(self, message: Any) -> None:
        if message["type"] == WORKER_SENT:
            return
        await self.writable.wait()  # outside the lock: a paused transport may wait here
        with self._wire:  # super().send does not suspend now that the transport is writable
            self._write_unsent()
            await super().send(message)

    def send_keepalive_ping(self) -> None:
        with self._wire:
            self._write_unsent()
            super().send_keepalive_ping()

    def keepalive_timeout(self) -> None:
        with self._wire:
            self._write_unsent()
            super().keepalive_timeout()

    def shutdown(self) -> None:
        with self._wire:
            self._write_unsent()
            super().shutdown()

    def connection_lost(self, exc: Exception | None) -> None:
        with self._wire:
            self._unsent = b""
            super().connection_lost(exc)
