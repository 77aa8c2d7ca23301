"""The server's native HTTP API (``POST /v1/models/{model}/infer``), msgpack-numpy bodies.

Standard library ``http.client`` with one keep-alive connection. HTTP/1.1 has no request ids
either, so a timed-out call closes the connection: its late reply can never be read as the
answer to a later request.
"""

from __future__ import annotations

import http.client
import json
import ssl
import time
from collections.abc import Mapping
from typing import Any
from urllib.parse import quote

from geco_client import msgpack_numpy
from geco_client._tracecontext import trace_headers
from geco_client._transport import Dropped, Transport, decode_reply
from geco_client.errors import RequestTimeout, ServerUnavailable, error_for

MSGPACK = "application/msgpack"
_BROKEN = (ConnectionError, http.client.RemoteDisconnected, http.client.BadStatusLine, OSError)


class HttpTransport(Transport):
    def __init__(
        self,
        url: str,
        host: str,
        port: int,
        model: str | None,
        headers: Mapping[str, str],
        ssl_context: ssl.SSLContext | None,
    ) -> None:
        self.url = url
        self.host, self.port = host, port
        self.model = model
        self._headers = dict(headers)
        self._ssl = ssl_context
        self._conn: http.client.HTTPConnection | None = None
        self._resolved = model  # the model named, or the server's default once connected

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def open(self, timeout_s: float) -> dict[str, Any]:
        self.close()
        if self._ssl is not None:
            self._conn = http.client.HTTPSConnection(
                self.host, self.port, timeout=timeout_s, context=self._ssl
            )
        else:
            self._conn = http.client.HTTPConnection(self.host, self.port, timeout=timeout_s)
        try:
            model = self.model
            if model is None:  # the server's default model
                model = str(self._json("GET", "/v1/models", timeout_s)["default"])
            metadata = dict(self._json("GET", f"/v1/models/{quote(model, safe='')}", timeout_s))
            self._resolved = model
            return metadata
        except Dropped as exc:
            self.close()
            raise ServerUnavailable(exc.message) from None
        except BaseException:
            self.close()
            raise

    def call(self, request: Mapping[str, Any], timeout_s: float) -> Mapping[str, Any]:
        if self._conn is None:
            raise Dropped(f"{self.url}: not connected")
        path = f"/v1/models/{quote(self._resolved or '', safe='')}/infer"
        body = msgpack_numpy.packb(dict(request))
        status, headers, data = self._round_trip(
            "POST", path, body, {"Content-Type": MSGPACK, "Accept": MSGPACK}, timeout_s
        )
        if status != 200:
            raise _http_error(status, headers, data)
        return decode_reply(self.url, data)

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    # --- internals ----------------------------------------------------------------------------

    def _json(self, method: str, path: str, timeout_s: float) -> Any:
        status, headers, data = self._round_trip(
            method, path, None, {"Accept": "application/json"}, timeout_s
        )
        if status != 200:
            raise _http_error(status, headers, data)
        return json.loads(data)

    def _round_trip(
        self,
        method: str,
        path: str,
        body: bytes | None,
        headers: dict[str, str],
        timeout_s: float,
    ) -> tuple[int, http.client.HTTPMessage, bytes]:
        conn = self._conn
        if conn is None:
            raise Dropped(f"{self.url}: not connected")
        deadline = time.monotonic() + timeout_s
        try:
            conn.timeout = timeout_s
            if conn.sock is not None:
                conn.sock.settimeout(timeout_s)
            sent = {**self._headers, **headers, **trace_headers()}
            conn.request(method, path, body=body, headers=sent)
            if conn.sock is not None:  # what is left of the call's time, for the reply
                conn.sock.settimeout(max(deadline - time.monotonic(), 0.001))
            response = conn.getresponse()
            data = response.read()
        except TimeoutError:
            self.close()  # the late reply must never answer the next call
            raise RequestTimeout(f"{self.url}: no reply within {timeout_s:g} s") from None
        except _BROKEN as exc:
            self.close()
            raise Dropped(f"{self.url}: {exc or type(exc).__name__}") from None
        if response.will_close:
            self.close()
        return response.status, response.headers, data


def _http_error(status: int, headers: http.client.HTTPMessage, data: bytes) -> Exception:
    code, message, key = "INTERNAL", f"HTTP {status}", None
    try:
        error = json.loads(data)["error"]
        code, message, key = str(error["code"]), str(error["message"]), error.get("key")
    except (ValueError, KeyError, TypeError):
        message = f"HTTP {status}: {data[:200].decode(errors='replace')}"
        code = {400: "INVALID_ARGUMENT", 401: "UNAUTHENTICATED", 404: "NOT_FOUND"}.get(
            status, "UNAVAILABLE" if status in (502, 503) else "INTERNAL"
        )
    retry_after = None
    raw = headers.get("Retry-After")
    if raw is not None:
        try:
            retry_after = float(raw)
        except ValueError:
            retry_after = None
    if status == 504:
        code = "DEADLINE_EXCEEDED"
    return error_for(code, message, key=key, retry_after_s=retry_after)
