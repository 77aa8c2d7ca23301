"""The HTTP application (FastAPI) over one ``InferenceService``; ``main.py`` puts openpi's raw
ASGI WebSocket route (``websocket/openpi.py``) in front of it."""

from __future__ import annotations

import logging
import re
from collections.abc import Awaitable, Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from geco_server import __version__
from geco_server.http.api import http_router
from geco_server.http.scoring import scoring_router
from geco_server.oip.http import oip_router
from geco_server.runtime.errors import InvalidRequest, ServerError
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

#: Probes that answer without a key unless ``--auth-health`` (orchestrators rarely carry one).
HEALTH_PATHS = re.compile(
    r"/(healthz|readyz|v2/health/(live|ready)|v2/models/[^/]+(/versions/[^/]+)?/ready)/?"
)
METRICS_PATHS = re.compile(r"/metrics/?")


def probe_auth_middleware(
    service: InferenceService,
) -> Callable[[Request, Callable[[Request], Awaitable[Response]]], Awaitable[Response]]:
    """An HTTP middleware: the API key on health probes and /metrics when configured so.

    Every data-plane route checks the key itself; this adds the check, before routing, for the
    probes the operator chose to protect with ``--auth-health`` / ``--auth-metrics``.
    """
    settings = service.settings

    async def check_probe_key(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        path = request.url.path
        guarded = (settings.auth_health and HEALTH_PATHS.fullmatch(path)) or (
            settings.auth_metrics and METRICS_PATHS.fullmatch(path)
        )
        if guarded:
            try:
                service.check_key(request.headers.get("authorization"))
            except ServerError as exc:
                return JSONResponse(exc.body(), status_code=exc.status)
        return await call_next(request)

    return check_probe_key


def create_app(service: InferenceService) -> FastAPI:
    app = FastAPI(
        title="GeCO Serve",
        version=__version__,
        description="GeCO policy server: action chunks with adaptive NFE and an OOD score.",
    )
    app.state.service = service

    @app.exception_handler(ServerError)
    async def server_error(request: Request, exc: ServerError) -> JSONResponse:
        return JSONResponse(exc.body(), status_code=exc.status, headers=exc.headers())

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        where = ".".join(str(p) for p in first.get("loc", ()))
        error = InvalidRequest(f"{where}: {first.get('msg')}", key=where or None)
        return JSONResponse(error.body(), status_code=400)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # Unknown routes and methods answer in the same {"error": …} shape as everything else.
        code = {404: "NOT_FOUND", 405: "UNIMPLEMENTED"}.get(exc.status_code, "INVALID_ARGUMENT")
        body = {"error": {"code": code, "message": str(exc.detail)}}
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse(ServerError("internal error").body(), status_code=500)

    if service.api_keys and (service.settings.auth_health or service.settings.auth_metrics):
        app.middleware("http")(probe_auth_middleware(service))
    app.include_router(http_router(service))
    app.include_router(scoring_router(service))
    app.include_router(oip_router(service))
    return app
