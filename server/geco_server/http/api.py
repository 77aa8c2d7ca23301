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

from geco_server.codec.bodies import MSGPACK, decode_body, is_msgpack
from geco_server.codec.limits import refusal_delay, served_limits
from geco_server.codec.offload import decoder_for
from geco_server.http.body import connection_of, read_body, respond, timeout_from
from geco_server.runtime.errors import Unavailable
from geco_server.runtime.parameters import RequestSplitter
from geco_server.runtime.service import InferenceService


def http_router(service: InferenceService) -> APIRouter:
    router = APIRouter()
    limits = served_limits(service)  # once, at start: what each model's requests may hold
    decoder = decoder_for(service)
    limit = service.settings.max_steps_limit
    splitters = {  # each model's key sets, worked out once
        name: RequestSplitter(policy.cfg.observation, limit)
        for name, policy in service.repository.policies.items()
    }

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
        with service.count("http") as count:
            require_key(request)
            name, _ = service.model(model)
            count.model = name
            if not service.ready:
                raise Unavailable("the server is not ready")
            content_type = request.headers.get("content-type")
            model_limits = limits.of(name)
            cap = model_limits.body_cap(msgpack=is_msgpack(content_type))
            async with refusal_delay():
                body = await read_body(request, service.settings.max_request_bytes, cap)
                payload = await decoder.run(
                    len(body), connection_of(request), decode_body, body, content_type, model_limits
                )
            infer_request = splitters[name](payload)
            result = await service.infer(
                infer_request,
                model=name,
                timeout_s=timeout_from(request),
                connection=connection_of(request),
            )
            return respond(request, result.fields(), is_msgpack(content_type))

    return router
