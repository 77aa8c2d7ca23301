"""The HTTP API on port 8000: models, infer (msgpack or JSON), health, readiness, metrics.

Batch offline scoring lives in ``scoring.py``. Request bodies are read with a hard size cap,
and the model's own cap (``codec/limits.py``), before decoding; a large one decodes off the
event loop (``codec/offload.py``); every error is a JSON
``{"error": {"code", "message", "key"?}}`` body with the status of
``geco_server.runtime.errors``.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from geco_server.codec.bodies import MSGPACK
from geco_server.http.body import body_chunks, connection_of
from geco_server.http.infer import InferEndpoint
from geco_server.runtime.service import InferenceService


def http_router(service: InferenceService) -> APIRouter:
    router = APIRouter()
    infer_endpoint = InferEndpoint(service)  # also behind main.py's raw route (http/infer.py)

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
            "models": [meta.wire() for meta in service.repository.metadata.values()],
            "failed": service.repository.failed,
        }

    @router.get("/v1/models/{model}", dependencies=protected, tags=["models"])
    async def get_model(model: str) -> dict[str, Any]:
        """One model's metadata: observation and action specs, sampler defaults, OOD setup."""
        return service.metadata(model).wire()

    @router.post(
        "/v1/models/{model}/infer",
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
        msgpack-numpy (``Content-Type: application/msgpack``). An image may be JPEG or PNG
        bytes (msgpack bin; a base64 string in JSON) instead of the uint8 array. The reply uses
        the same encoding unless ``Accept`` asks otherwise."""
        chunks = body_chunks(request)
        reply = await infer_endpoint(model, request.headers, chunks, connection_of(request))
        assert reply is not None  # only a worker-thread send (never asked for here) returns None
        content, media_type = reply
        return Response(content, media_type=media_type)

    return router
