"""openpi's WebSocket protocol: a metadata frame on connect, then lock-step binary frames.

The protocol carries no request ids, so a reply that comes after its call timed out could be
read as the answer to the next observation; a timed-out call therefore closes the connection
(the next call opens a new one), which makes that impossible.
"""

from __future__ import annotations

import contextlib
import ssl
from collections.abc import Mapping
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from geco_client import msgpack_numpy
from geco_client._tracecontext import trace_headers
from geco_client._transport import Dropped, Transport, decode_reply, parse_error_text
from geco_client.errors import (
    ClientError,
    RequestTimeout,
    ServerUnavailable,
    error_for,
)

MAX_MESSAGE_BYTES = 256 * 2**20


class WebsocketTransport(Transport):
    def __init__(
        self, url: str, headers: Mapping[str, str], ssl_context: ssl.SSLContext | None
    ) -> None:
        self.url = url
        self._headers = dict(headers)
        self._ssl = ssl_context
        self._ws: ClientConnection | None = None
        self._stack = contextlib.ExitStack()  # holds the connection as its context manager

    @property
    def is_open(self) -> bool:
        return self._ws is not None

    def open(self, timeout_s: float) -> dict[str, Any]:
        self.close()
        try:
            ws = self._stack.enter_context(
                connect(
                    self.url,
                    additional_headers={**self._headers, **trace_headers()},  # the session's
                    open_timeout=timeout_s,
                    ssl=self._ssl,
                    proxy=None,
                    compression=None,
                    max_size=MAX_MESSAGE_BYTES,
                    close_timeout=1.0,
                )
            )
        except InvalidStatus as exc:  # the server refused the handshake (401, 404, …)
            body = (exc.response.body or b"").decode(errors="replace")
            code, message = parse_error_text(body or f"HTTP {exc.response.status_code}")
            raise error_for(code, message) from None
        except (OSError, TimeoutError, InvalidHandshake) as exc:
            raise ServerUnavailable(f"{self.url}: {exc or type(exc).__name__}") from None
        try:
            metadata = ws.recv(timeout=timeout_s)
        except (TimeoutError, ConnectionClosed, OSError) as exc:
            self.close()
            raise ServerUnavailable(f"{self.url}: no metadata frame ({exc!r})") from None
        if isinstance(metadata, str):
            self.close()
            raise error_for(*parse_error_text(metadata))
        self._ws = ws
        return dict(msgpack_numpy.unpackb(metadata))

    def call(self, request: Mapping[str, Any], timeout_s: float) -> Mapping[str, Any]:
        if self._ws is None:
            raise Dropped(f"{self.url}: not connected")
        ws = self._ws
        try:
            ws.send(msgpack_numpy.packb(dict(request)))
            reply = ws.recv(timeout=timeout_s)
        except TimeoutError:
            self.close()  # the late reply must never answer the next call
            raise RequestTimeout(f"{self.url}: no reply within {timeout_s:g} s") from None
        except (ConnectionClosed, OSError) as exc:
            self.close()
            raise Dropped(f"{self.url}: connection lost ({exc or type(exc).__name__})") from None
        if isinstance(reply, str):  # the server's error frame; the connection goes on
            raise error_for(*parse_error_text(reply))
        return decode_reply(self.url, reply)

    def close(self) -> None:
        self._ws = None
        with contextlib.suppress(OSError, ClientError):  # already broken: nothing to free
            self._stack.close()
