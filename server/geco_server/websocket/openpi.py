"""openpi's WebSocket protocol at ``ws://host:8000/`` (and ``/ws/{model}`` for a named model).

Exactly as a stock ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` expects: the
server sends one binary msgpack-numpy metadata frame first, then answers each binary request
frame with one binary response frame, lock-step. Unlike openpi: inference runs off the event
loop so many connections proceed at once, the ``Authorization: Api-Key`` header is checked when
keys are configured (refused at the handshake with HTTP 401), and a bad request is answered
with a text frame naming the problem while the connection — and the server — keeps serving.
An image may be JPEG or PNG bytes (a msgpack ``bin``) instead of the uint8 array, which the
stock client sends as it is (``codec/images.py`` decodes it).
At most ``--max-connections`` sessions are open at once (more: HTTP 503 at the handshake), and a
message above ``--max-ws-message-bytes`` closes that connection with 1009 (message too big).
A frame is bounded by what the model can take (``codec/limits.py``: its bytes, and its maps,
arrays and strings while it is parsed); a large one decodes off the event loop. A frame past
the largest any model can take is closed 1009 at its header, and its host's next handshake
waits a little (``ReconnectDelay``).

The route is raw ASGI (:class:`OpenpiWebSockets` wraps the HTTP app and takes ``/`` and
``/ws/{model}`` WebSocket scopes before it): a frame goes from uvicorn's protocol to the session
loop as one ASGI message and back as one, with no router, middleware stack or
``starlette.WebSocket`` state machine per message (``benchmarks/serving`` section 6 measures
the difference). Any other scope goes to the wrapped app unchanged.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from geco.policy import GeCOPolicy
from geco_client import msgpack_numpy
from geco_server.codec.bodies import decode_frame
from geco_server.codec.limits import REFUSAL_DELAY_S, LimitExceeded
from geco_server.runtime.dataplane import InferResponse
from geco_server.runtime.errors import InvalidRequest, Overloaded, ServerError
from geco_server.runtime.parameters import RequestSplitter
from geco_server.runtime.service import InferenceService
from geco_server.websocket.protocol import WORKER_SEND, WORKER_SENT

log = logging.getLogger(__name__)

TRANSPORT = "websocket"
#: The path prefix of a named model's route (``/ws/{model}``); ``/`` is the default model's.
MODEL_PREFIX = "/ws/"

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def route_model(path: str) -> tuple[bool, str | None]:
    """(is an openpi route, the model it names or None for the default)."""
    if path == "/":
        return True, None
    if path.startswith(MODEL_PREFIX):
        model = path[len(MODEL_PREFIX) :]
        if model and "/" not in model:
            return True, model
    return False, None


class OpenpiWebSockets:
    """The ASGI app: openpi sessions on ``/`` and ``/ws/{model}``, everything else to ``app``."""

    def __init__(self, service: InferenceService, app: ASGIApp) -> None:
        self.service = service
        self.app = app
        self.limit = service.settings.max_connections
        self.limits = service.codec.limits  # once, at start: what each model's frames hold
        self.decoder = service.codec.decoder
        self.sessions = 0  # open sessions; uvicorn's --max-connections cap skips upgrades
        self.oversized = ReconnectDelay()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            ours, model = route_model(scope["path"])
            if ours:
                await self.serve(scope, receive, send, model)
                return
        await self.app(scope, receive, send)

    async def serve(self, scope: Scope, receive: Receive, send: Send, model: str | None) -> None:
        service = self.service
        if (await receive())["type"] != "websocket.connect":
            return
        name: str | None = None
        try:
            service.check_key(_header(scope, b"authorization"))
            name, policy = service.model(model)
            if self.sessions >= self.limit:
                raise Overloaded(f"{self.sessions} WebSocket sessions are open, the most served")
        except ServerError as exc:
            with service.count(TRANSPORT) as count:  # a refused handshake is one request;
                count.model = name  # an accepted session's frames are counted one by one
                count.refused(exc)
            await _deny(scope, send, exc)
            return
        wait_s = self.oversized.wait_s(_host(scope))
        if wait_s:  # this host's frames were just refused for their size: it reconnects later
            await asyncio.sleep(wait_s)
        self.sessions += 1
        try:
            await self.session(scope, receive, send, name, policy)
        finally:
            self.sessions -= 1

    async def session(
        self, scope: Scope, receive: Receive, send: Send, name: str, policy: GeCOPolicy
    ) -> None:
        service = self.service
        await send({"type": "websocket.accept"})
        metadata = msgpack_numpy.packb(service.repository.metadata[name].wire())
        await send({"type": "websocket.send", "bytes": metadata})
        split = RequestSplitter(policy.cfg.observation, service.settings.max_steps_limit)
        max_bytes = service.settings.max_request_bytes
        frame_limits, decoder = self.limits.of(name), self.decoder
        connection = ("websocket", scope.get("client") or id(scope))
        previous_total_ms: float | None = None
        from_worker = scope.get("extensions", {}).get(WORKER_SEND)  # protocol.py's
        while True:
            message = await receive()
            if message["type"] != "websocket.receive":  # websocket.disconnect
                if message.get("code") == MESSAGE_TOO_BIG:
                    self.oversized.refused(_host(scope))
                return
            started = time.perf_counter()
            reply: Message | None = None
            with service.count(TRANSPORT) as count:
                count.model = name
                try:
                    data = message.get("bytes")
                    if data is None:
                        raise InvalidRequest("send observations as binary msgpack-numpy frames")
                    if len(data) > max_bytes:
                        raise InvalidRequest(
                            f"message of {len(data)} bytes exceeds the limit of {max_bytes}"
                        )
                    try:
                        if len(data) <= decoder.offload_bytes:  # small: at once, on the loop
                            payload = decode_frame(data, "frame", frame_limits)
                        else:
                            payload = await decoder.run(
                                len(data), connection, decode_frame, data, "frame", frame_limits
                            )
                    except LimitExceeded:
                        await asyncio.sleep(REFUSAL_DELAY_S)  # codec/limits.refusal_delay
                        raise
                    early = None
                    if from_worker is not None:
                        early = EarlyReply(from_worker, started, previous_total_ms)
                    result = await service.infer(
                        split(payload),
                        model=name,
                        connection=connection,
                        reply=None if early is None else early.send,
                    )
                    if early is not None and early.sent_at:
                        reply = {"type": WORKER_SENT}  # the reply's boundary, for draining.py
                        previous_total_ms = (early.sent_at - started) * 1e3
                    else:
                        body = msgpack_numpy.packb(result.fields(previous_total_ms))
                        reply = {"type": "websocket.send", "bytes": body}
                except ServerError as exc:
                    count.refused(exc)
                    await _send_error(send, exc)
                except Exception:
                    log.exception("unexpected error on a WebSocket request")
                    error = ServerError("internal error")
                    count.refused(error)
                    await _send_error(send, error)
            if reply is None:
                continue
            try:
                await send(reply)
            except (OSError, RuntimeError):  # uvicorn's ClientDisconnected is an OSError
                return
            if reply["type"] != WORKER_SENT:
                previous_total_ms = (time.perf_counter() - started) * 1e3


class EarlyReply:
    """One request's answer, sent from the model's worker thread as soon as it is computed
    (``protocol.WORKER_SEND``), so the client does not wait for the event loop to wake."""

    def __init__(self, send: Callable[[bytes], bool], started: float, prev_ms: float | None):
        self._send = send
        self._started = started
        self._prev_ms = prev_ms
        self.sent_at = 0.0  # perf_counter when sent; 0: not sent, the session sends it

    def send(self, result: InferResponse) -> None:  # the worker thread
        if self._send(msgpack_numpy.packb(result.fields(self._prev_ms))):
            self.sent_at = time.perf_counter()


#: The close code uvicorn sends for a frame past the message limit (at the frame's header).
MESSAGE_TOO_BIG = 1009


class ReconnectDelay:
    """Slows down reconnecting after a frame refused for its size (close 1009).

    A frame past the WebSocket message limit (``limits.ws_message_bytes``) is refused at its
    header and the connection closed, before the app sees it; a client doing that in a loop
    costs the server one handshake per frame, which is no decode at all but adds up. So a host
    whose connection was just closed 1009 waits before its next handshake completes:
    ``REFUSAL_DELAY_S``, doubling with each further 1009 within ``WINDOW_S``, at most
    ``MAX_WAIT_S``. Only new connections wait; open sessions (robots sharing the address
    behind a NAT) are never slowed.
    """

    WINDOW_S = 2.0
    MAX_WAIT_S = 0.2
    MAX_HOSTS = 4096

    def __init__(self) -> None:
        self.hosts: dict[str, tuple[int, float]] = {}

    def refused(self, host: str) -> None:
        now = time.monotonic()
        count, last = self.hosts.get(host, (0, 0.0))
        if len(self.hosts) >= self.MAX_HOSTS:
            self.hosts = {h: v for h, v in self.hosts.items() if now - v[1] < self.WINDOW_S}
        self.hosts[host] = (count + 1 if now - last < self.WINDOW_S else 1, now)

    def wait_s(self, host: str) -> float:
        count, last = self.hosts.get(host, (0, 0.0))
        if not count or time.monotonic() - last >= self.WINDOW_S:
            return 0.0
        return float(min(REFUSAL_DELAY_S * 2 ** (count - 1), self.MAX_WAIT_S))


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return bytes(value).decode("latin-1")
    return None


def _host(scope: Scope) -> str:
    return str((scope.get("client") or ("", 0))[0])


async def _send_error(send: Send, exc: ServerError) -> None:
    # openpi clients raise RuntimeError("Error in inference server:\n<text>") on a text frame.
    with contextlib.suppress(OSError, RuntimeError):
        await send({"type": "websocket.send", "text": exc.text()})


async def _deny(scope: Scope, send: Send, exc: ServerError) -> None:
    """Refuse the handshake with the HTTP status (401, 404) where the server supports it."""
    if "websocket.http.response" not in scope.get("extensions", {}):
        await send({"type": "websocket.close", "code": 1008, "reason": exc.message[:120]})
        return
    body = (exc.text() + "\n").encode()
    headers = [
        (b"content-length", str(len(body)).encode()),
        (b"content-type", b"text/plain; charset=utf-8"),
    ]
    await send({"type": "websocket.http.response.start", "status": exc.status, "headers": headers})
    await send({"type": "websocket.http.response.body", "body": body})
