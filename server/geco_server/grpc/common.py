"""What every gRPC service of the server shares: status mapping, unary error handling, deadlines.

Every ``ServerError`` becomes its own status (``runtime/errors.py``: INVALID_ARGUMENT,
NOT_FOUND, RESOURCE_EXHAUSTED, DEADLINE_EXCEEDED, UNAUTHENTICATED, UNAVAILABLE) with the
client-facing message; the request key at fault, when there is one, rides in the
``geco-error-key`` trailer. Anything else is logged and answered INTERNAL "internal error":
never UNKNOWN, never a traceback. Interceptors (keys, call cap, strict decoding) are in
``interceptors.py``, the in-order stream pipeline in ``streams.py``.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import grpc

from geco_server.runtime.errors import DeadlineExceeded, ServerError

log = logging.getLogger(__name__)

Req = TypeVar("Req")
Resp = TypeVar("Resp")

ERROR_KEY_TRAILER = "geco-error-key"


def status_code(exc: ServerError) -> grpc.StatusCode:
    return getattr(grpc.StatusCode, exc.grpc_code, grpc.StatusCode.INTERNAL)


def trailers(exc: ServerError) -> tuple[tuple[str, str], ...]:
    out: list[tuple[str, str]] = []
    if exc.key and exc.key.isascii() and exc.key.isprintable():
        out.append((ERROR_KEY_TRAILER, exc.key))
    retry = exc.headers().get("Retry-After")
    if retry:
        out.append(("retry-after", retry))
    return tuple(out)


async def abort(context: grpc.aio.ServicerContext, exc: ServerError) -> None:
    extra = trailers(exc)
    if extra:
        context.set_trailing_metadata(extra)
    await context.abort(status_code(exc), exc.message)


def unary_handler(
    method: Callable[[Any, Req, grpc.aio.ServicerContext], Awaitable[Resp]],
    on_error: Callable[[Any, ServerError, grpc.aio.ServicerContext], None] | None = None,
) -> Callable[[Any, Req, grpc.aio.ServicerContext], Awaitable[Resp]]:
    """Wrap a unary servicer method: ``ServerError`` to its status, anything else INTERNAL.
    ``on_error(servicer, error, context)`` sees each ``ServerError`` first (to count it)."""

    @functools.wraps(method)
    async def wrapper(self: Any, request: Req, context: grpc.aio.ServicerContext) -> Resp:
        try:
            return await method(self, request, context)
        except ServerError as exc:
            if on_error is not None:
                on_error(self, exc, context)
            await abort(context, exc)
        except (asyncio.CancelledError, grpc.aio.AbortError):
            raise
        except Exception:
            log.exception("unexpected error in %s", method.__qualname__)
            await context.abort(grpc.StatusCode.INTERNAL, "internal error")
        raise AssertionError("unreachable: abort raises")

    return wrapper


def remaining_s(context: grpc.aio.ServicerContext) -> float | None:
    """Seconds left of the call's deadline (None without one); DEADLINE_EXCEEDED if none left."""
    remaining = context.time_remaining()
    if remaining is None:
        return None
    if remaining <= 0:
        raise DeadlineExceeded("the call's deadline passed before it was served")
    return remaining
