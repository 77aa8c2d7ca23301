"""The Open Inference Protocol (KServe v2) REST API under ``/v2``, for ``tritonclient.http``
and KServe's REST client.

Routes: ``GET /v2`` (server metadata), ``GET /v2/health/live`` and ``/v2/health/ready``
(``{"live": true}`` / ``{"ready": true}``, 503 when not ready), ``GET /v2/models``,
``GET /v2/models/{m}[/versions/{v}]`` (metadata), ``…/ready``, ``…/config`` (Triton's model
configuration, for perf_analyzer) and ``POST …/infer``.

An infer body is JSON, or — the binary tensor extension, ``tritonclient``'s default — a JSON
header of ``Inference-Header-Content-Length`` bytes followed by the inputs' raw bytes in input
order (each input's ``parameters.binary_data_size`` says how many are its own). Outputs come
back binary when the request's ``binary_data_output`` parameter or an output's ``binary_data``
parameter asks, otherwise as JSON ``data``. Content-Type is not relied on (tritonclient sends
none). Errors are ``{"error": "<message>"}`` with the status of ``geco_server.runtime.errors``.
Bodies are bounded by what ``--max-batch-size`` rows of the model can hold (``codec/limits.py``)
before they are parsed, and a large one decodes off the event loop (``codec/offload.py``).
How a model maps to tensors and parameters: ``oip_codec``. Metrics: transport ``oip_http``.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from geco_server.codec.limits import (
    refusal_delay,
)
from geco_server.http.body import connection_of, read_body
from geco_server.oip import metadata as oip_metadata
from geco_server.oip.dispatch import infer_rows, resolve_model, row_requests
from geco_server.oip.rest import (
    decode_body,
    response_body,
)
from geco_server.runtime.errors import ServerError, Unavailable
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

TRANSPORT = "oip_http"
HEADER_LENGTH = "inference-header-content-length"


def _error(status: int, message: str, headers: Mapping[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=dict(headers or {}))


def oip_errors(
    route: Callable[..., Awaitable[Response | dict[str, Any]]],
) -> Callable[..., Awaitable[Response | dict[str, Any]]]:
    """Answer ``ServerError`` as the protocol's ``{"error": "<message>"}``, not GeCO's object."""

    @functools.wraps(route)
    async def wrapper(*args: Any, **kwargs: Any) -> Response | dict[str, Any]:
        try:
            return await route(*args, **kwargs)
        except ServerError as exc:
            return _error(exc.status, exc.message, exc.headers())
        except Exception:
            log.exception("unexpected error on an Open Inference Protocol route")
            return _error(500, "internal error")

    return wrapper


# --- routes -------------------------------------------------------------------------------


def oip_router(service: InferenceService) -> APIRouter:
    router = APIRouter(tags=["open inference protocol"])
    limits = service.codec.limits  # once, at start: what each model's requests may hold
    decoder = service.codec.decoder

    def require_key(request: Request) -> None:
        service.check_key(request.headers.get("authorization"))

    def both(path: str, method: str = "GET") -> Callable[[Any], Any]:
        """Register a model route with and without ``/versions/{version}``."""

        def register(fn: Any) -> Any:
            add = router.get if method == "GET" else router.post
            add(f"/v2/models/{{model}}{path}")(fn)
            add(f"/v2/models/{{model}}/versions/{{version}}{path}", include_in_schema=False)(fn)
            return fn

        return register

    @router.get("/v2")
    @oip_errors
    async def server_metadata(request: Request) -> dict[str, Any]:
        """The server's name, version and supported protocol extensions."""
        require_key(request)
        return oip_metadata.server_metadata()

    @router.get("/v2/health/live")
    async def live() -> dict[str, Any]:
        """Liveness: the process serves requests."""
        return {"live": True}

    @router.get("/v2/health/ready")
    async def ready() -> JSONResponse:
        """Readiness: every model warmed up and the server not draining (else 503)."""
        if service.ready:
            return JSONResponse({"ready": True})
        return JSONResponse({"ready": False, "error": "the server is not ready"}, status_code=503)

    @router.get("/v2/models")
    @oip_errors
    async def models(request: Request) -> dict[str, Any]:
        """The served models (KServe's listing)."""
        require_key(request)
        return {
            "models": [
                {"name": name, "version": str(p.cfg.version), "ready": service.ready}
                for name, p in service.repository.policies.items()
            ]
        }

    @both("")
    @oip_errors
    async def model_metadata(request: Request, model: str, version: str | None = None) -> Any:
        """A model's inputs and outputs (the batch dimension as -1)."""
        require_key(request)
        name, policy = resolve_model(service, model, version)
        return oip_metadata.model_metadata(name, policy)

    @both("/ready")
    @oip_errors
    async def model_ready(model: str, version: str | None = None) -> Any:
        """Whether a model is ready (503 when not)."""
        name, _ = resolve_model(service, model, version)
        if service.ready and name in service.schedulers:
            return {"name": name, "ready": True}
        return JSONResponse(
            {"name": name, "ready": False, "error": f"model {name!r} is not ready"},
            status_code=503,
        )

    @both("/config")
    @oip_errors
    async def model_config(request: Request, model: str, version: str | None = None) -> Any:
        """Triton's model configuration of a model (what perf_analyzer reads)."""
        require_key(request)
        name, policy = resolve_model(service, model, version)
        return oip_metadata.model_config(name, policy, service)

    @both("/infer", method="POST")
    @oip_errors
    async def infer(request: Request, model: str, version: str | None = None) -> Response:
        """One inference: JSON, or JSON + binary tensors (``Inference-Header-Content-Length``)."""
        with service.count(TRANSPORT) as count:
            require_key(request)
            if not service.ready:
                raise Unavailable("the server is not ready")
            name, policy = resolve_model(service, model, version)
            count.model = name
            limit = service.settings.max_request_bytes
            model_limits = limits.of(name)
            encoding = request.headers.get("content-encoding")
            compressed = (encoding or "identity").strip().lower() != "identity"
            async with refusal_delay():
                body = await read_body(request, limit, model_limits.oip_body_cap(compressed))
                header, rows, params, timeout_s, names, binary_outputs = await decoder.run(
                    len(body),
                    connection_of(request),
                    decode_body,
                    service,
                    name,
                    body,
                    encoding,
                    request.headers.get(HEADER_LENGTH),
                    model_limits,
                )
            requests = row_requests(rows, params, service.settings.max_steps_limit)
            results = await infer_rows(service, name, requests, timeout_s)
            # Responses go uncompressed whatever Accept-Encoding says: a few hundred bytes.
            return response_body(
                name, str(policy.cfg.version), header.get("id"), results, names, binary_outputs
            )

    return router
