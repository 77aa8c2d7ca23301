"""Connection-level limits uvicorn lacks: a deadline for a client to send its request headers.

uvicorn's HTTP protocols wait forever for the first request on a new connection, so a client
that opens sockets and sends a byte a minute (slowloris) holds them all; with
``--max-connections`` that would lock everyone out. ``slow_client_protocol(timeout_s)`` is
uvicorn's HTTP protocol with one change: a connection whose first request's headers have not
arrived within ``timeout_s`` is closed. The protocol is uvicorn's httptools one when
``httptools`` is installed (its parser is C: an HTTP request costs the event loop a fraction of
h11's pure-Python parsing and framing), else its h11 one; both mark a request whose headers
arrived the same way (``cycle``), so the deadline works alike. Later requests on a kept-alive
connection are covered by uvicorn's own keep-alive timeout, bodies by ``http/body.read_body``'s
deadline, and a connection upgraded to WebSocket by the WebSocket ping timeout.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

try:  # uvicorn's httptools protocol, able to answer from the model's worker thread
    from geco_server.http.protocol import WorkerReplyProtocol
except ImportError:  # httptools is not installed: h11 it is
    WorkerReplyProtocol = None  # type: ignore[assignment,misc]

from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.errors import Overloaded

log = logging.getLogger(__name__)


def http_protocol() -> type[asyncio.Protocol]:
    """uvicorn's fastest HTTP protocol here: httptools' when installed (with the worker's
    reply, ``http/protocol.py``), else h11's."""
    return WorkerReplyProtocol if WorkerReplyProtocol is not None else H11Protocol


def slow_client_protocol(timeout_s: float, base: type[Any] | None = None) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol (``base``, default :func:`http_protocol`), closing connections
    that do not send their headers within ``timeout_s``."""
    parent: type[Any] = base or http_protocol()

    class SlowClientProtocol(parent):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._headers_deadline: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:
            super().connection_made(transport)
            self._headers_deadline = self.loop.call_later(timeout_s, self._too_slow)

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_deadline()
            super().connection_lost(exc)

        def _cancel_deadline(self) -> None:
            if self._headers_deadline is not None:
                self._headers_deadline.cancel()
                self._headers_deadline = None

        def _too_slow(self) -> None:
            self._headers_deadline = None
            # A request has begun (its headers arrived), or the connection became a WebSocket.
            if self.cycle is not None or self.transport.get_protocol() is not self:
                return
            if not self.transport.is_closing():
                log.info("closing a connection that sent no request in %.0f s", timeout_s)
                self.transport.close()

    return SlowClientProtocol


#: What uvicorn logs (``uvicorn.error``, warning) each time ``limit_concurrency`` answers 503.
CONCURRENCY_REFUSAL = "Exceeded concurrency limit."


class ConnectionCapCounter(logging.Filter):
    """Counts uvicorn's own connection-cap refusals in ``geco_requests_total``.

    uvicorn answers 503 past ``--max-connections`` before the application sees the request, so
    the only trace of it in the process is this log line; the count is the transport ``http``
    (a WebSocket handshake is an HTTP request until it is upgraded), model ``_unknown``, outcome
    ``overloaded``. ``tests/server/http`` drives the cap and reads the counter, so a uvicorn that
    changes its message fails there.
    """

    def __init__(self, count: Callable[[], RequestCount]) -> None:
        super().__init__()
        self._count = count

    def filter(self, record: logging.LogRecord) -> bool:
        if record.msg == CONCURRENCY_REFUSAL:
            with self._count() as count:
                count.refused(Overloaded("too many connections"))
        return True
