"""uvicorn's httptools HTTP protocol, able to send a response from the model's worker thread.

The one-request fast path (``runtime/scheduler.py``) for HTTP: when the model's worker thread
finishes a lone request, the infer route's answer is written by that thread at once
(:meth:`WorkerReplyProtocol.send_from_thread`, offered to the app as the ASGI extension
:data:`HTTP_WORKER_SEND`), instead of after a wake-up of the event loop and its cold run
through the response. The loop then closes the request/response cycle as uvicorn does after a
body (keep-alive timer, the next pipelined request). ``http/thread_writes.py`` keeps the two
threads' writes apart: every loop-side path that writes or changes the connection's state holds
its lock, which the worker only tries.

The worker declines (and the app sends as usual) unless the response is the current cycle's,
not started, on a kept-alive connection with nothing pipelined behind it, nothing buffered and
no access log to write — so every response it writes is byte for byte what uvicorn would write
for the same status, headers and body.
"""

from __future__ import annotations

from functools import partial
from typing import Any

from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from geco_server.http.thread_writes import HTTP_WORKER_SEND, SharedConnection, ThreadWrites

Headers = list[tuple[bytes, bytes]]


class _LockedWrites:
    """The transport as a request/response cycle sees it: each write under the lock."""

    def __init__(self, transport: Any, writes: ThreadWrites) -> None:
        self._transport = transport
        self._writes = writes

    def write(self, data: bytes) -> None:
        with self._writes.loop_side(self._transport):
            self._transport.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


class WorkerReplyProtocol(SharedConnection, HttpToolsProtocol):
    def on_headers_complete(self) -> None:
        super().on_headers_complete()
        cycle = self.cycle
        if cycle is None or cycle.scope is not self.scope or self.scheme != "http":
            return  # an upgrade (no new cycle), or TLS
        cycle.transport = _LockedWrites(self.transport, self._writes)  # type: ignore[assignment]
        scope: dict[str, Any] = self.scope  # type: ignore[assignment]
        scope.setdefault("extensions", {})[HTTP_WORKER_SEND] = partial(self.send_from_thread, cycle)

    def send_from_thread(self, cycle: Any, status: int, headers: Headers, body: bytes) -> bool:
        """Write ``cycle``'s whole response now, from the calling thread, if uvicorn would write
        exactly these bytes and nothing of the loop's can come between; False: nothing done."""
        writes = self._writes
        if not writes.try_hold():
            return False
        try:
            if (
                cycle is not self.cycle
                or cycle.response_started
                or cycle.disconnected
                or not cycle.keep_alive
                or cycle.more_body
                or cycle.waiting_for_100_continue
                or cycle.access_log
                or cycle.scope["method"] == "HEAD"
                or self.pipeline
                or self.flow.write_paused
                or not writes.writable(self.transport)
            ):
                return False
            head = [STATUS_LINE[status]]
            for name, value in (*self.server_state.default_headers, *headers):
                head += [name, b": ", value, b"\r\n"]
            head.append(b"\r\n")
            cycle.response_started = True  # under the lock: uvicorn will not write a head now
            writes.write(self.transport, self.loop, b"".join(head) + body)
            self.loop.call_soon_threadsafe(self._response_sent, cycle)
            return True
        finally:
            writes.release()

    def _response_sent(self, cycle: Any) -> None:
        """Loop thread: what uvicorn does once a response's body is sent."""
        if cycle.disconnected:
            return
        cycle.response_complete = True
        cycle.message_event.set()
        if not cycle.keep_alive:  # a shutdown began after the worker's write
            self.transport.close()
        cycle.on_response()  # the keep-alive timer, or the next pipelined request

    # --- the loop-side writes of its own, under the lock (and SharedConnection's) ----------

    def send_400_response(self, msg: str) -> None:
        with self._writes.loop_side(self.transport):
            super().send_400_response(msg)
