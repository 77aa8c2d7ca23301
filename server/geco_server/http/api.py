"""The HTTP API on port 8000: models, infer (msgpack or JSON), health, readiness, metrics.

Batch offline scoring lives in ``scoring.py``. Request bodies are read with a hard size cap
before decoding; every error is a JSON ``{"error": {"code", "message", "key"?}}`` body with the
status of ``geco_server.runtime.errors``.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from starlette.requests import ClientDisconnect

from geco_server.codec.bodies import (
    MSGPACK,
    decode_body,
    encode_json,
    encode_msgpack,
    is_msgpack,
)
from geco_server.runtime.errors import BodyTimeout, InvalidRequest, PayloadTooLarge, Unavailable
from geco_server.runtime.repository import model_metadata
from geco_server.runtime.service import InferenceService

TIMEOUT_HEADER = "x-request-timeout"


async def read_body(request: Request, limit: int) -> bytes:
    """The body, refused with 413 as soon as it passes ``limit`` bytes (never buffered past it),
    and with 408 if it has not all arrived within ``--client-timeout-s`` (a stalled sender)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"body of {declared} bytes exceeds the limit of {limit} bytes")
    timeout_s = request.app.state.service.settings.client_timeout_s
    try:
        return await asyncio.wait_for(_read_capped(request, limit), timeout_s)
    except asyncio.TimeoutError:
        raise BodyTimeout(f"the request body did not arrive within {timeout_s:g} s") from None
    except ClientDisconnect:
        # Nobody is left to answer; an InvalidRequest ends the request quietly (no 500, no
        # traceback in the log), which a client vanishing mid-upload is not worth.
        raise InvalidRequest("the client disconnected before its body arrived") from None


async def _read_capped(request: Request, limit: int) -> bytes:
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def timeout_from(request: Request) -> float | None:
    raw = request.headers.get(TIMEOUT_HEADER)
    if raw is None:
        return None
    try:
        value = float(raw)
    except ValueError as exc:
        raise InvalidRequest(f"header X-Request-Timeout must be seconds, got {raw!r}") from exc
    if not (value > 0 and math.isfinite(value)):
        raise InvalidRequest(f"header X-Request-Timeout must be finite and > 0, got {raw!r}")
    return value


def respond(request: Request, body: Any, msgpack_request: bool) -> Response:
    accept = request.headers.get("accept", "")
    if is_msgpack(accept) or (msgpack_request and "json" not in accept):
        return Response(encode_msgpack(body), media_type=MSGPACK)
    return Response(encode_json(body), media_type="application/json")


def http_router(service: InferenceService) -> APIRouter:
    router = APIRouter()

    def require_key(request: Request) -> None:
        service.check_key(request.headers.get("authorization"))

    protected = [Depends(require_key)]

    @router.get("/healthz", response_class=PlainTextResponse, tags=["health"])
    async def healthz() -> str:
        """Liveness: the process serves HTTP (openpi's health check: ``OK``)."""
        return "OK\n"

    @router.get("/readyz", tags=["health"])
    async def readyz() -> JSONResponse:
        """Readiness: every model is loaded and warmed up, and the server is not draining."""
        ready = service.ready
        body = {"ready": ready, "models": sorted(service.schedulers)}
        if service.repository.failed:
            body["failed_models"] = service.repository.failed
        return JSONResponse(body, status_code=200 if ready else 503)

    @router.get("/metrics", tags=["health"])
    async def metrics() -> Response:
        """Prometheus exposition of the ``geco_*`` metrics."""
        payload, content_type = service.metrics.render()
        return Response(payload, media_type=content_type)

    @router.get("/v1/models", dependencies=protected, tags=["models"])
    async def list_models() -> dict[str, Any]:
        """The served models, which one is the default, and any that failed to load."""
        return {
            "default": service.repository.default,
            "models": [model_metadata(n, p) for n, p in service.repository.policies.items()],
            "failed": service.repository.failed,
        }

    @router.get("/v1/models/{model}", dependencies=protected, tags=["models"])
    async def get_model(model: str) -> dict[str, Any]:
        """One model's metadata: observation and action specs, sampler defaults, OOD setup."""
        name, policy = service.model(model)
        return model_metadata(name, policy)

    @router.post(
        "/v1/models/{model}/infer",
        dependencies=protected,
        tags=["inference"],
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {"schema": {"type": "object"}},
                    MSGPACK: {"schema": {"type": "string", "format": "binary"}},
                },
            }
        },
    )
    async def infer(model: str, request: Request) -> Response:
        """Plan one action chunk. Body: the observation keys the model declares, plus optional
        ``max_steps``, ``tolerance``, ``seed``, ``return_trace``, ``timeout``; as JSON or
        msgpack-numpy (``Content-Type: application/msgpack``). The reply uses the same
        encoding unless ``Accept`` asks otherwise."""
        if not service.ready:
            raise Unavailable("the server is not ready")
        msgpack_request = is_msgpack(request.headers.get("content-type"))
        body = await read_body(request, service.settings.max_request_bytes)
        payload = decode_body(body, request.headers.get("content-type"))
        response = await service.infer(
            payload, model=model, transport="http", timeout_s=timeout_from(request)
        )
        return respond(request, response, msgpack_request)

    return router
