"""``connect(url)``: the remote policy, its transport chosen by the URL's scheme.

    ws://host:8000/            openpi's WebSocket protocol (the default model)
    ws://host:8000/ws/MODEL    … a named model           (wss:// with TLS)
    grpc://host:8001[/MODEL]   geco.v1.PolicyService      (grpcs:// with TLS; the grpc extra)
    http://host:8000[/MODEL]   the native HTTP API, msgpack bodies (https:// with TLS)

A port left out is the server's: 8000 for WebSocket and HTTP, 8001 for gRPC. ``model=`` picks
a model on any scheme. The policy connects at once, retrying with backoff for
``connect_timeout`` seconds while a server starts; after a dropped connection it reconnects on
the next call (retrying the same way) and sends that call's observation again — inference is
stateless, so this is safe.
"""

from __future__ import annotations

import ssl
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np

from geco_client._transport import Dropped, Transport, normalize_reply, with_backoff
from geco_client.errors import InvalidRequest
from geco_client.images import DEFAULT_JPEG_QUALITY, ImageEncoder
from geco_client.policy import BasePolicy

__all__ = ["RemotePolicy", "connect"]

SCHEMES = ("ws", "wss", "grpc", "grpcs", "http", "https")
DEFAULT_PORTS = {"ws": 8000, "wss": 8000, "http": 8000, "https": 8000, "grpc": 8001, "grpcs": 8001}


class RemotePolicy(BasePolicy):
    """A policy served over the network. Thread-safe: calls are serialised."""

    def __init__(
        self,
        transport: Transport,
        *,
        timeout: float,
        connect_timeout: float,
        image_encoding: str = "raw",
        quality: int = DEFAULT_JPEG_QUALITY,
    ) -> None:
        if not (timeout > 0 and connect_timeout > 0):
            raise ValueError(f"timeouts must be > 0, got {timeout=}, {connect_timeout=}")
        self.transport = transport
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.image_encoding, self.quality = image_encoding, quality
        self._encode: ImageEncoder | None = None
        self._lock = threading.Lock()
        self._metadata: dict[str, Any] = {}
        ImageEncoder(image_encoding, {}, quality)  # refuse a bad encoding before connecting
        with self._lock:
            self._open()

    @property
    def url(self) -> str:
        return self.transport.url

    def _open(self) -> None:
        self._metadata = with_backoff(self.transport.open, self.connect_timeout, self.url)
        self._encode = ImageEncoder(self.image_encoding, self._metadata, self.quality)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        request = _checked(obs)
        with self._lock:
            started = time.perf_counter()
            if not self.transport.is_open:
                self._open()
            if self._encode is not None:
                request = self._encode(request)
            try:
                raw = self.transport.call(request, self.timeout)
            except Dropped:  # the server went away: reconnect (with backoff), send once more
                self._open()
                raw = self.transport.call(request, self.timeout)
            reply = normalize_reply(raw)
        if request.get("return_trace") and "residual_norms" not in reply:
            reply["residual_norms"] = np.zeros(0, dtype=np.float64)
        reply["client_timing"] = {"round_trip_ms": (time.perf_counter() - started) * 1e3}
        return reply

    def get_server_metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    def close(self) -> None:
        with self._lock:
            self.transport.close()


def _checked(obs: Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(obs, Mapping):
        raise InvalidRequest(f"the observation must be a dict, got {type(obs).__name__}")
    for key in obs:
        if not isinstance(key, str):
            raise InvalidRequest(f"observation keys must be strings, got {key!r}")
    return dict(obs)


def connect(
    url: str,
    api_key: str | None = None,
    timeout: float = 10.0,
    *,
    model: str | None = None,
    connect_timeout: float = 30.0,
    ca_file: str | None = None,
    image_encoding: str = "raw",
    quality: int = DEFAULT_JPEG_QUALITY,
) -> RemotePolicy:
    """The remote policy at ``url`` (see the module docstring for the schemes).

    ``timeout``: seconds for one call, after which it raises ``RequestTimeout``.
    ``connect_timeout``: how long to keep retrying (with backoff) while the server is not
    reachable, at connect time and after a dropped connection. ``api_key`` is sent as
    ``Authorization: Api-Key <key>``; ``ca_file`` is a PEM bundle to trust for TLS.
    ``image_encoding``: ``raw`` (uint8 arrays), ``jpeg`` (at ``quality``, 1-100) or ``png``:
    the model's image features are encoded before they are sent (``geco_client.images``, the
    ``images`` extra).
    """
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in SCHEMES:
        raise ValueError(f"unsupported URL scheme in {url!r}; use one of {', '.join(SCHEMES)}")
    if not parts.hostname:
        raise ValueError(f"no host in {url!r}")
    host = parts.hostname
    port = parts.port or DEFAULT_PORTS[scheme]
    secure = scheme in ("wss", "https", "grpcs")
    path = unquote(parts.path).strip("/")
    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else {}
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    transport: Transport
    if scheme in ("ws", "wss"):
        if model is None and path.startswith("ws/"):
            model = path[3:]
        elif model is None and path:
            raise ValueError(f"{url!r}: a WebSocket path is / or /ws/MODEL")
        route = f"/ws/{model}" if model else "/"
        from geco_client._websocket import WebsocketTransport

        context = _ssl_context(ca_file) if secure else None
        transport = WebsocketTransport(f"{scheme}://{netloc}{route}", headers, context)
    elif scheme in ("http", "https"):
        model = model or _http_model(path, url)
        from geco_client._http import HttpTransport

        context = _ssl_context(ca_file) if secure else None
        transport = HttpTransport(f"{scheme}://{netloc}", host, port, model, headers, context)
    else:
        if path and "/" in path:
            raise ValueError(f"{url!r}: a gRPC path is empty or /MODEL")
        model = model or path or None
        from geco_client._grpc import GrpcTransport

        roots = Path(ca_file).read_bytes() if (secure and ca_file) else None
        transport = GrpcTransport(f"{scheme}://{netloc}", netloc, model, headers, roots, secure)
    return RemotePolicy(
        transport,
        timeout=timeout,
        connect_timeout=connect_timeout,
        image_encoding=image_encoding,
        quality=quality,
    )


def _http_model(path: str, url: str) -> str | None:
    """``/MODEL`` or ``/v1/models/MODEL`` → MODEL; empty → None (the server's default)."""
    if not path:
        return None
    parts = path.split("/")
    if len(parts) == 1:
        return parts[0]
    if len(parts) == 3 and parts[:2] == ["v1", "models"]:
        return parts[2]
    raise ValueError(f"{url!r}: an HTTP path is empty, /MODEL or /v1/models/MODEL")


def _ssl_context(ca_file: str | None) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=ca_file)
