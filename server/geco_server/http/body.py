"""What every HTTP route shares: reading a capped body, the timeout header, the reply encoding."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Hashable
from typing import Any

from fastapi import Request
from starlette.requests import ClientDisconnect

from geco_server.codec.bodies import MSGPACK, encode_json, encode_msgpack, is_msgpack
from geco_server.codec.limits import ByteCap
from geco_server.runtime.errors import BodyTimeout, InvalidRequest, PayloadTooLarge

TIMEOUT_HEADER = "x-request-timeout"


async def read_body(request: Request, limit: int, cap: ByteCap | None = None) -> bytes:
    """The body, refused with 413 as soon as it passes ``limit`` bytes (never buffered past it),
    and with 408 if it has not all arrived within ``--client-timeout-s`` (a stalled sender).

    ``cap``: a smaller bound derived from the model's spec (``codec/limits.py``); a body past
    it is refused 400 naming that limit, as soon as it is declared or read past it.
    """
    timeout_s = request.app.state.service.settings.client_timeout_s
    declared = request.headers.get("content-length")
    try:
        return await read_capped(request.stream(), declared, limit, cap, timeout_s)
    except ClientDisconnect:
        raise disconnected() from None


async def body_chunks(request: Request) -> AsyncIterator[bytes]:
    """``request``'s body chunks; a client gone mid-upload ends it quietly (``disconnected``)."""
    try:
        async for chunk in request.stream():
            yield chunk
    except ClientDisconnect:
        raise disconnected() from None


async def read_capped(
    chunks: AsyncIterator[bytes],
    declared: str | None,
    limit: int,
    cap: ByteCap | None,
    timeout_s: float,
) -> bytes:
    """What :func:`read_body` does, on any stream of body chunks (``declared``: the
    Content-Length header, if any)."""
    size = int(declared) if declared is not None and declared.isdigit() else None
    if size is not None and size > limit:
        raise PayloadTooLarge(f"body of {declared} bytes exceeds the limit of {limit} bytes")
    if cap is not None and cap.limit < limit:
        if size is not None and size > cap.limit:
            raise cap.error(size)
    else:
        cap = None
    try:
        return await asyncio.wait_for(_join_capped(chunks, limit, cap), timeout_s)
    except asyncio.TimeoutError:
        raise BodyTimeout(f"the request body did not arrive within {timeout_s:g} s") from None


def disconnected() -> InvalidRequest:
    # Nobody is left to answer; an InvalidRequest ends the request quietly (no 500, no
    # traceback in the log), which a client vanishing mid-upload is not worth.
    return InvalidRequest("the client disconnected before its body arrived")


async def _join_capped(chunks: AsyncIterator[bytes], limit: int, cap: ByteCap | None) -> bytes:
    parts, size = [], 0
    async for chunk in chunks:
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"body exceeds the limit of {limit} bytes")
        if cap is not None and size > cap.limit:
            raise cap.error(size)
        parts.append(chunk)
    return b"".join(parts)


def connection_of(request: Request) -> Hashable:
    """The connection a request came on, for the per-connection decode budget."""
    return ("http", request.scope.get("client") or id(request))


def timeout_of(raw: str | None) -> float | None:
    """The deadline an ``X-Request-Timeout`` header value asks for (None: none)."""
    if raw is None:
        return None
    try:
        value = float(raw)
    except ValueError as exc:
        raise InvalidRequest(f"header X-Request-Timeout must be seconds, got {raw!r}") from exc
    if not (value > 0 and math.isfinite(value)):
        raise InvalidRequest(f"header X-Request-Timeout must be finite and > 0, got {raw!r}")
    return value


def encode_reply(accept: str, body: Any, msgpack_request: bool) -> tuple[bytes, str]:
    """The reply's bytes and media type: what ``Accept`` asks, else the request's encoding."""
    if is_msgpack(accept) or (msgpack_request and "json" not in accept):
        return encode_msgpack(body), MSGPACK
    return encode_json(body), "application/json"
