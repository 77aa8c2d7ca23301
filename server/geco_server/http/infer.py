"""``POST /v1/models/{model}/infer``: one action chunk, as JSON or msgpack-numpy.

One implementation, :class:`InferEndpoint`, behind two doors:

- the FastAPI route (``api.py``), which carries the OpenAPI schema and serves any app built
  with ``create_app`` alone;
- :class:`InferRoute`, a raw ASGI app that ``main.py`` puts in front of FastAPI, so that a
  robot's request goes from uvicorn's protocol to the service with no router, dependency
  solving, ``Request``/``Response`` objects or exception middleware on the way
  (``benchmarks/serving`` section 6 measures the difference).

Both answer with the same statuses, headers and ``{"error": …}`` bodies; any other scope, method
or path goes on to the wrapped app unchanged.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Awaitable, Callable, Hashable, Mapping, MutableMapping
from functools import partial
from typing import Any

from starlette.responses import JSONResponse

from geco_server.codec.bodies import decode_body, is_msgpack
from geco_server.codec.limits import refusal_delay
from geco_server.http.body import (
    TIMEOUT_HEADER,
    disconnected,
    encode_reply,
    read_capped,
    timeout_of,
)
from geco_server.http.thread_writes import HTTP_WORKER_SEND
from geco_server.runtime.dataplane import InferResponse
from geco_server.runtime.errors import ServerError, Unavailable
from geco_server.runtime.parameters import RequestSplitter
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
Headers = list[tuple[bytes, bytes]]

PREFIX, SUFFIX = "/v1/models/", "/infer"


def infer_model(path: str) -> str | None:
    """The model an infer path names (``/v1/models/{model}/infer``), or None for another path."""
    if not (path.startswith(PREFIX) and path.endswith(SUFFIX)):
        return None
    model = path[len(PREFIX) : -len(SUFFIX)]
    return model if model and "/" not in model else None


class InferEndpoint:
    """What an infer request does, whichever door it came in by."""

    def __init__(self, service: InferenceService) -> None:
        self.service = service
        self.limits = service.codec.limits  # once, at start: what each model's bodies hold
        self.decoder = service.codec.decoder
        limit = service.settings.max_steps_limit
        self.splitters = {  # each model's key sets, worked out once
            name: RequestSplitter(policy.cfg.observation, limit)
            for name, policy in service.repository.policies.items()
        }

    async def __call__(
        self,
        model: str,
        headers: Mapping[str, str],
        chunks: AsyncIterator[bytes],
        connection: Hashable,
        from_worker: Callable[[bytes, str], bool] | None = None,
    ) -> tuple[bytes, str] | None:
        """The reply's bytes and media type; a refusal raises its ``ServerError``.

        ``from_worker(content, media_type)``: sends the reply from the model's worker thread
        (``http/protocol.py``) if it can; None is returned when it did.
        """
        service = self.service
        with service.count("http") as count:
            service.check_key(headers.get("authorization"))
            name, _ = service.model(model)
            count.model = name
            if not service.ready:
                raise Unavailable("the server is not ready")
            content_type = headers.get("content-type")
            msgpack = is_msgpack(content_type)
            model_limits = self.limits.of(name)
            settings = service.settings
            async with refusal_delay():
                body = await read_capped(
                    chunks,
                    headers.get("content-length"),
                    settings.max_request_bytes,
                    model_limits.body_cap(msgpack=msgpack),
                    settings.client_timeout_s,
                )
                payload = await self.decoder.run(
                    len(body), connection, decode_body, body, content_type, model_limits
                )
            accept = headers.get("accept", "")
            sent: list[bool] = []

            def reply(result: InferResponse) -> None:  # the worker thread (Job.on_done)
                assert from_worker is not None
                sent.append(from_worker(*encode_reply(accept, result.fields(), msgpack)))

            result = await service.infer(
                self.splitters[name](payload),
                model=name,
                timeout_s=timeout_of(headers.get(TIMEOUT_HEADER)),
                connection=connection,
                reply=None if from_worker is None else reply,
            )
            if sent and sent[0]:
                return None
            return encode_reply(accept, result.fields(), msgpack)


class InferRoute:
    """The ASGI app: ``POST /v1/models/{model}/infer`` here, everything else to ``app``."""

    def __init__(self, service: InferenceService, app: ASGIApp) -> None:
        self.endpoint = InferEndpoint(service)
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        model = None
        if scope["type"] == "http" and scope["method"] == "POST":
            model = infer_model(scope["path"])
        if model is None:
            await self.app(scope, receive, send)
            return
        headers: dict[str, str] = {}
        for name, value in scope["headers"]:  # the first of a repeated header, as starlette
            headers.setdefault(name.decode("latin-1"), value.decode("latin-1"))
        connection = ("http", scope.get("client") or id(scope))
        extension = scope.get("extensions", {}).get(HTTP_WORKER_SEND)  # http/protocol.py's
        from_worker = None if extension is None else partial(_send_from, extension)
        try:
            reply = await self.endpoint(model, headers, _chunks(receive), connection, from_worker)
        except ServerError as exc:
            await _send(send, exc.status, _json(exc.body()), "application/json", exc.headers())
            return
        except Exception:
            log.exception("unexpected error on POST %s", scope["path"])
            await _send(send, 500, _json(ServerError("internal error").body()), "application/json")
            return
        if reply is not None:  # else the worker thread sent it
            await _send(send, 200, *reply)


async def _chunks(receive: Receive) -> AsyncIterator[bytes]:
    """The request body's chunks as uvicorn hands them over."""
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            raise disconnected()
        yield message.get("body", b"")
        if not message.get("more_body", False):
            return


def _json(body: Any) -> bytes:
    """``body`` as the FastAPI route's error replies carry it (starlette's ``JSONResponse``)."""
    return bytes(JSONResponse(body).body)


def _headers(body: bytes, media_type: str, extra: Mapping[str, str] | None = None) -> Headers:
    headers = [(b"content-length", str(len(body)).encode()), (b"content-type", media_type.encode())]
    for name, value in (extra or {}).items():
        headers.append((name.lower().encode("latin-1"), value.encode("latin-1")))
    return headers


async def _send(
    send: Send, status: int, body: bytes, media_type: str, extra: Mapping[str, str] | None = None
) -> None:
    headers = _headers(body, media_type, extra)
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _send_from(extension: Callable[[int, Headers, bytes], bool], body: bytes, media: str) -> bool:
    """A 200 reply through the protocol's worker-thread send, with ``_send``'s headers."""
    return extension(200, _headers(body, media), body)
