"""Bidirectional streams answered in order, a few requests computed at once, ended on drain."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import grpc

Req = TypeVar("Req")
Resp = TypeVar("Resp")

#: Requests a stream may have in flight at once (answers still go back in order); a client
#: that sends further ahead is held back by HTTP/2 flow control.
STREAM_WINDOW = 4


class StreamRegistry:
    """The open streams, so a drain can end the idle ones at once."""

    def __init__(self) -> None:
        self._queues: set[asyncio.Queue[Any]] = set()
        self.draining = False

    def drain(self) -> None:
        self.draining = True
        for queue in self._queues:
            queue.put_nowait(_DRAIN)

    def add(self, queue: asyncio.Queue[Any]) -> None:
        self._queues.add(queue)

    def discard(self, queue: asyncio.Queue[Any]) -> None:
        self._queues.discard(queue)


_DRAIN = object()
_END = object()


async def ordered_stream(
    requests: AsyncIterator[Req],
    handle: Callable[[Req], Awaitable[Resp]],
    registry: StreamRegistry,
    context: grpc.aio.ServicerContext,
) -> AsyncIterator[Resp]:
    """Answer a stream's requests in order, up to ``STREAM_WINDOW`` of them computed at once.

    ``handle`` turns one request into its answer (errors included: it must not raise for a bad
    request). When the server drains, the stream ends with UNAVAILABLE once the answers
    already owed are sent, so a robot reconnects to another replica.
    """
    queue: asyncio.Queue[Any] = asyncio.Queue()
    window = asyncio.Semaphore(STREAM_WINDOW)
    stopped_for_drain = False
    registry.add(queue)

    async def read() -> None:
        nonlocal stopped_for_drain
        try:
            async for request in requests:
                if registry.draining:
                    stopped_for_drain = True
                    break
                await window.acquire()
                queue.put_nowait(asyncio.ensure_future(handle(request)))
        finally:
            queue.put_nowait(_END)

    reader = asyncio.ensure_future(read())
    try:
        while True:
            item = await queue.get()
            if item is _END and not stopped_for_drain:
                return  # the client closed its side and every answer is sent
            if item is _END or (item is _DRAIN and not reader.done()):
                break
            if item is _DRAIN:
                continue
            try:
                answer = await item
            finally:
                window.release()
            yield answer
        # Draining: answer what was already taken, then send the client elsewhere.
        while not queue.empty():
            item = queue.get_nowait()
            if isinstance(item, asyncio.Future):
                yield await item
        await context.abort(
            grpc.StatusCode.UNAVAILABLE, "the server is shutting down; reconnect to another replica"
        )
    finally:
        registry.discard(queue)
        reader.cancel()
        while not queue.empty():
            item = queue.get_nowait()
            if isinstance(item, asyncio.Future):
                item.cancel()
