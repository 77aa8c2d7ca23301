"""openpi's WebSocket protocol at ``ws://host:8000/`` (and ``/ws/{model}`` for a named model).

Exactly as a stock ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` expects: the
server sends one binary msgpack-numpy metadata frame first, then answers each binary request
frame with one binary response frame, lock-step. Unlike openpi: inference runs off the event
loop so many connections proceed at once, the ``Authorization: Api-Key`` header is checked when
keys are configured (refused at the handshake with HTTP 401), and a bad request is answered
with a text frame naming the problem while the connection — and the server — keeps serving.
At most ``--max-connections`` sessions are open at once (more: HTTP 503 at the handshake), and a
message above ``--max-ws-message-bytes`` closes that connection with 1009 (message too big).
"""

from __future__ import annotations

import contextlib
import logging
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.responses import PlainTextResponse

from geco.policy import GeCOPolicy
from geco_client import msgpack_numpy
from geco_server.codec.bodies import decode_frame
from geco_server.runtime.errors import InvalidRequest, Overloaded, ServerError
from geco_server.runtime.parameters import split_request
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

TRANSPORT = "websocket"


def websocket_router(service: InferenceService) -> APIRouter:
    router = APIRouter()
    limit = service.settings.max_connections
    sessions = 0  # open WebSocket sessions; uvicorn's --max-connections cap skips upgrades

    async def serve(websocket: WebSocket, model: str | None) -> None:
        nonlocal sessions
        try:
            with service.count(TRANSPORT) as count:  # a refused handshake is one request
                service.check_key(websocket.headers.get("authorization"))
                name, policy = service.model(model)
                count.model = name
                if sessions >= limit:
                    raise Overloaded(f"{sessions} WebSocket sessions are open, the most served")
                count.detach()  # accepted: each frame is counted on its own from here
        except ServerError as exc:
            await _deny(websocket, exc)
            return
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
        previous_total_ms: float | None = None
        while True:
            try:
                message = await websocket.receive()
            except WebSocketDisconnect:
                return
            if message["type"] == "websocket.disconnect":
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
                    request = split_request(decode_frame(data), spec, steps_limit)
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
