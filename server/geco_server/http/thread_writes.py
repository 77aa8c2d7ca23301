"""One connection's socket writes from two threads: the event loop's, and a worker's reply.

The one-request fast path (``scheduler.Scheduler._resolve_all``) lets the model's worker thread
write a reply itself instead of waking the event loop to do it. An asyncio transport is not
thread-safe, so the worker writes to the socket directly, and only when nothing of the loop's
can interleave: the connection's protocol holds :attr:`ThreadWrites.lock` on every loop-side
path that writes or changes the connection's state (``with writes.loop_side(transport)``), and
the worker only *tries* it (:meth:`ThreadWrites.try_hold`), so it never waits on the loop. The
worker writes only to a plain (not TLS), non-blocking socket whose transport has nothing
buffered; what the socket does not take at once is written by the loop before anything newer.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
from collections.abc import Iterator

#: The ASGI extension under which ``http/protocol.py`` offers its worker-thread send (here, so
#: that the app can look it up without importing httptools):
#: ``send(status, headers, body) -> bool``, callable from any thread; True when the whole
#: response was sent (or handed to the loop, in order): the app sends nothing more.
#: ``headers`` must carry ``content-length`` and be lower case, as the app's own are.
HTTP_WORKER_SEND = "geco.http.send_from_thread"


class ThreadWrites:
    def __init__(self) -> None:
        self.lock = threading.RLock()
        self._unsent = b""  # the end of a worker's write that the socket did not take

    @contextlib.contextmanager
    def loop_side(self, transport: asyncio.Transport) -> Iterator[None]:
        """The event loop's turn: the lock held, and a worker's unsent bytes written first."""
        with self.lock:
            self.flush(transport)
            yield

    def flush(self, transport: asyncio.Transport) -> None:
        """Loop thread, lock held: what a worker's write left goes out before anything newer."""
        if self._unsent:
            rest, self._unsent = self._unsent, b""
            transport.write(rest)

    def drop(self) -> None:
        """The connection is gone: nothing is left to write."""
        self._unsent = b""

    def try_hold(self) -> bool:
        """The worker's turn, if the loop is not in the middle of its own (never waits)."""
        return self.lock.acquire(blocking=False)

    def release(self) -> None:
        self.lock.release()

    def writable(self, transport: asyncio.Transport) -> bool:
        """Lock held: may another thread write to this transport's socket now?"""
        if transport.is_closing() or transport.get_write_buffer_size() or self._unsent:
            return False
        if transport.get_extra_info("sslcontext") is not None:
            return False  # TLS records are the loop's to write
        sock = transport.get_extra_info("socket")
        return sock is not None and sock.gettimeout() == 0.0  # a blocking write would stall

    def write(
        self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop, data: bytes
    ) -> None:
        """Lock held, ``writable`` checked: ``data`` to the socket now, the rest by the loop."""
        sock = transport.get_extra_info("socket")
        try:
            # The loop closes this socket only on a later iteration than the one in which the
            # transport starts closing, which ``writable``, under the lock, saw not begun: the
            # descriptor is still this connection's.
            written = os.write(sock.fileno(), data)
        except (BlockingIOError, InterruptedError):
            written = 0
        except OSError:
            written = 0  # the loop's write meets the same error and closes as usual
        if written < len(data):
            self._unsent = data[written:]
            loop.call_soon_threadsafe(self._flush_held, transport)

    def _flush_held(self, transport: asyncio.Transport) -> None:
        with self.lock:
            self.flush(transport)


class SharedConnection(asyncio.Protocol):
    """Mixin for a uvicorn protocol whose socket a worker thread may write to: reading, the
    server's shutdown and the connection's loss run under :attr:`_writes`'s lock (a subclass
    also locks its own write paths, and offers the worker's send)."""

    transport: asyncio.Transport

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self._writes = ThreadWrites()

    def data_received(self, data: bytes) -> None:
        with self._writes.loop_side(self.transport):
            super().data_received(data)

    def shutdown(self) -> None:
        with self._writes.loop_side(self.transport):
            super().shutdown()  # type: ignore[misc]  # uvicorn's protocols have it

    def connection_lost(self, exc: Exception | None) -> None:
        with self._writes.lock:
            self._writes.drop()
            super().connection_lost(exc)
