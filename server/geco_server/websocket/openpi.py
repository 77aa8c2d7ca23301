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
from geco_server.runtime.errors import InvalidRequest, Overloaded, ServerError
from geco_server.runtime.repository import model_metadata
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)


def websocket_router(service: InferenceService) -> APIRouter:
    router = APIRouter()
    limit = service.settings.max_connections
    sessions = 0  # open WebSocket sessions; uvicorn's --max-connections cap skips upgrades

    async def serve(websocket: WebSocket, model: str | None) -> None:
        nonlocal sessions
        try:
            service.check_key(websocket.headers.get("authorization"))
            name, policy = service.model(model)
            if sessions >= limit:
                raise Overloaded(f"{sessions} WebSocket sessions are open, the most this serves")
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
        await websocket.send_bytes(msgpack_numpy.packb(model_metadata(name, policy)))
        previous_total_ms: float | None = None
        while True:
            try:
                message = await websocket.receive()
            except WebSocketDisconnect:
                return
            if message["type"] == "websocket.disconnect":
                return
            started = time.perf_counter()
            try:
                data = message.get("bytes")
                if data is None:
                    raise InvalidRequest("send observations as binary msgpack-numpy frames")
                if len(data) > service.settings.max_request_bytes:
                    raise InvalidRequest(
                        f"message of {len(data)} bytes exceeds the limit of "
                        f"{service.settings.max_request_bytes}"
                    )
                try:
                    payload = msgpack_numpy.unpackb(data)
                except msgpack_numpy.CodecError as exc:
                    raise InvalidRequest(f"frame is not valid msgpack-numpy: {exc}") from exc
                response = await service.infer(payload, model=name, transport="websocket")
                if previous_total_ms is not None:
                    response["server_timing"]["prev_total_ms"] = previous_total_ms
                reply = msgpack_numpy.packb(response)
            except ServerError as exc:
                await _send_error(websocket, exc)
                continue
            except Exception:
                log.exception("unexpected error on a WebSocket request")
                await _send_error(websocket, ServerError("internal error"))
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
        await websocket.send_text(f"{exc.grpc_code}: {exc.message}")


async def _deny(websocket: WebSocket, exc: ServerError) -> None:
    """Refuse the handshake with the HTTP status (401, 404) where the server supports it."""
    response = PlainTextResponse(f"{exc.grpc_code}: {exc.message}\n", status_code=exc.status)
    try:
        await websocket.send_denial_response(response)
    except RuntimeError:
        await websocket.close(code=1008, reason=exc.message[:120])
