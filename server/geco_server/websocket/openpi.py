"""openpi's WebSocket protocol at ``ws://host:8000/`` (and ``/ws/{model}`` for a named model).

Exactly as a stock ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` expects: the
server sends one binary msgpack-numpy metadata frame first, then answers each binary request
frame with one binary response frame, lock-step. Unlike openpi: inference runs off the event
loop so many connections proceed at once, the ``Authorization: Api-Key`` header is checked when
keys are configured (refused at the handshake with HTTP 401), and a bad request is answered
with a text frame naming the problem while the connection — and the server — keeps serving.
At most ``--max-connections`` sessions are open at once (more: HTTP 503 at the handshake), and a
message above ``--max-ws-message-bytes`` closes that connection with 1009 (message too big).
A frame is bounded by what the model can take (``codec/limits.py``: its bytes, and its maps,
arrays and strings while it is parsed); a large one decodes off the event loop. A frame past
the largest any model can take is closed 1009 at its header, and its host's next handshake
waits a little (``ReconnectDelay``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.responses import PlainTextResponse

from geco.policy import GeCOPolicy
from geco_client import msgpack_numpy
from geco_server.codec.bodies import decode_frame
from geco_server.codec.limits import REFUSAL_DELAY_S, refusal_delay, served_limits
from geco_server.codec.offload import decoder_for
from geco_server.runtime.errors import InvalidRequest, Overloaded, ServerError
from geco_server.runtime.parameters import split_request
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

TRANSPORT = "websocket"


def websocket_router(service: InferenceService) -> APIRouter:
    router = APIRouter()
    limit = service.settings.max_connections
    limits = served_limits(service)  # once, at start: what each model's frames may hold
    decoder = decoder_for(service)
    sessions = 0  # open WebSocket sessions; uvicorn's --max-connections cap skips upgrades
    oversized = ReconnectDelay()

    async def serve(websocket: WebSocket, model: str | None) -> None:
        nonlocal sessions
        name: str | None = None
        try:
            service.check_key(websocket.headers.get("authorization"))
            name, policy = service.model(model)
            if sessions >= limit:
                raise Overloaded(f"{sessions} WebSocket sessions are open, the most served")
        except ServerError as exc:
            with service.count(TRANSPORT) as count:  # a refused handshake is one request;
                count.model = name  # an accepted session's frames are counted one by one
                count.refused(exc)
            await _deny(websocket, exc)
            return
        host = (websocket.scope.get("client") or ("", 0))[0]
        wait_s = oversized.wait_s(host)
        if wait_s:  # this host's frames were just refused for their size: it reconnects later
            await asyncio.sleep(wait_s)
        sessions += 1
        try:
            await session(websocket, name, policy)
        finally:
            sessions -= 1

    async def session(websocket: WebSocket, name: str, policy: GeCOPolicy) -> None:
        await websocket.accept()
        await websocket.send_bytes(msgpack_numpy.packb(service.repository.metadata[name].wire()))
        spec, steps_limit = policy.cfg.observation, service.settings.max_steps_limit
        max_bytes = service.settings.max_request_bytes
        frame_limits = limits.of(name)
        connection = ("websocket", websocket.scope.get("client") or id(websocket))
        previous_total_ms: float | None = None
        while True:
            try:
                message = await websocket.receive()
            except WebSocketDisconnect:
                return
            if message["type"] == "websocket.disconnect":
                if message.get("code") == MESSAGE_TOO_BIG:
                    oversized.refused((websocket.scope.get("client") or ("", 0))[0])
                return
            started = time.perf_counter()
            reply: bytes | None = None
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
                    async with refusal_delay():
                        payload = await decoder.run(
                            len(data), connection, decode_frame, data, "frame", frame_limits
                        )
                    request = split_request(payload, spec, steps_limit)
                    result = await service.infer(request, model=name)
                    reply = msgpack_numpy.packb(result.fields(previous_total_ms))
                except ServerError as exc:
                    count.refused(exc)
                    await _send_error(websocket, exc)
                except Exception:
                    log.exception("unexpected error on a WebSocket request")
                    error = ServerError("internal error")
                    count.refused(error)
                    await _send_error(websocket, error)
            if reply is None:
                continue
            try:
                await websocket.send_bytes(reply)
            except (WebSocketDisconnect, RuntimeError):
                return
            previous_total_ms = (time.perf_counter() - started) * 1e3

    @router.websocket("/")
    async def default_model(websocket: WebSocket) -> None:
        await serve(websocket, None)

    @router.websocket("/ws/{model}")
    async def named_model(websocket: WebSocket, model: str) -> None:
        await serve(websocket, model)

    return router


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


async def _send_error(websocket: WebSocket, exc: ServerError) -> None:
    # openpi clients raise RuntimeError("Error in inference server:\n<text>") on a text frame.
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        await websocket.send_text(exc.text())


async def _deny(websocket: WebSocket, exc: ServerError) -> None:
    """Refuse the handshake with the HTTP status (401, 404) where the server supports it."""
    response = PlainTextResponse(exc.text() + "\n", status_code=exc.status)
    try:
        await websocket.send_denial_response(response)
    except RuntimeError:
        await websocket.close(code=1008, reason=exc.message[:120])
