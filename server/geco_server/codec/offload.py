"""Decoding off the event loop: a small worker pool, and a budget of bytes in decode.

Every transport decodes on the event loop that also serves every other robot, so a decode
that takes milliseconds delays everyone's replies by as much. Bodies are first bounded by the
served models' specs (``limits.py``), which keeps one decode cheap; what may still cost more
than a fraction of a millisecond — a body over :data:`OFFLOAD_BYTES` (camera images, OIP
batches, scoring files) — runs in the server's :class:`Decoder`, a pool of :data:`POOL_WORKERS`
threads (``codec/served.ServedCodec.decoder``, built with the service), through
:meth:`Decoder.run`.

The GIL: msgpack, ``json`` and protobuf parse in C holding the GIL, so a thread does not make
one long C call cheaper for the loop; what it buys is that a decode made of many calls (the
msgpack decoder reading ``bodies.READ_SIZE`` bytes at a time, zlib inflating with the GIL
released, scoring items one at a time) lets the interpreter switch back to the loop every
``sys.getswitchinterval()`` (5 ms) instead of holding it to the end. ``benchmarks/serving/
stalls.py`` measures both.

:class:`DecodeBudget` keeps many big bodies from piling up in the pool: at most
``--max-request-bytes`` bytes are in decode at once, server-wide, and each connection has at
most one big decode at a time; a decode that cannot start within :data:`WAIT_S` is refused
503 / ``RESOURCE_EXHAUSTED`` (``Limit.DECODE_BUSY``), and small ones never wait.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

from geco_server.codec.limits import Limit

T = TypeVar("T")

#: Bodies up to this size decode on the loop (well under a millisecond once bounded).
OFFLOAD_BYTES = 64 * 1024
#: Worker threads of the decode pool: decoding holds the GIL, so more would only queue.
POOL_WORKERS = 2
#: Seconds a big decode waits for room in the budget before it is refused (503).
WAIT_S = 1.0


@dataclass
class _Waiter:
    size: int
    connection: Hashable
    future: asyncio.Future[None]


@dataclass
class DecodeBudget:
    """Bytes in decode at once (``total_bytes``), and one big decode per connection.

    Used from the event loop only (no locks): :meth:`acquire` waits in arrival order for room,
    up to ``wait_s``, then raises ``Overloaded``; :meth:`release` wakes whoever now fits.
    A decode larger than the whole budget runs alone.
    """

    total_bytes: int
    wait_s: float = WAIT_S
    in_decode: int = 0
    busy: set[Hashable] = field(default_factory=set)
    waiters: deque[_Waiter] = field(default_factory=deque)

    def _fits(self, size: int, connection: Hashable) -> bool:
        if connection in self.busy:
            return False
        return self.in_decode == 0 or self.in_decode + size <= self.total_bytes

    def _take(self, size: int, connection: Hashable) -> None:
        self.in_decode += size
        self.busy.add(connection)

    def _queue_for_bytes(self) -> bool:
        """Someone waits for room in the budget (not just for their own connection's turn)."""
        return any(w.connection not in self.busy for w in self.waiters if not w.future.done())

    async def acquire(self, size: int, connection: Hashable) -> None:
        if self._fits(size, connection) and not self._queue_for_bytes():
            self._take(size, connection)
            return
        waiter = _Waiter(size, connection, asyncio.get_running_loop().create_future())
        self.waiters.append(waiter)
        try:
            await asyncio.wait_for(asyncio.shield(waiter.future), self.wait_s)
        except (asyncio.TimeoutError, asyncio.CancelledError) as exc:
            if waiter.future.done() and not waiter.future.cancelled():
                if isinstance(exc, asyncio.TimeoutError):
                    return  # granted just as the wait ran out: it is ours
                self.release(size, connection)  # granted, but the request is gone
                raise
            waiter.future.cancel()
            self._forget(waiter)
            if isinstance(exc, asyncio.CancelledError):
                raise
            waiting = sum(w.size for w in self.waiters) + size
            busy = Limit.DECODE_BUSY.error("decode", waiting + self.in_decode, self.total_bytes)
            raise busy from None

    def release(self, size: int, connection: Hashable) -> None:
        self.in_decode -= size
        self.busy.discard(connection)
        for waiter in list(self.waiters):
            if waiter.future.done():
                self._forget(waiter)
            elif self._fits(waiter.size, waiter.connection):
                self._forget(waiter)
                self._take(waiter.size, waiter.connection)
                waiter.future.set_result(None)

    def _forget(self, waiter: _Waiter) -> None:
        with contextlib.suppress(ValueError):
            self.waiters.remove(waiter)


class Decoder:
    """Runs one decode: on the loop when its input is small, else in its pool, in budget.

    The pool's threads start on the first big decode; :meth:`close` ends them.
    """

    def __init__(self, budget: DecodeBudget, offload_bytes: int = OFFLOAD_BYTES) -> None:
        self.budget = budget
        self.offload_bytes = offload_bytes
        self.pool = ThreadPoolExecutor(POOL_WORKERS, thread_name_prefix="geco-decode")

    def close(self) -> None:
        """Let the decodes running finish, and start no more."""
        self.pool.shutdown(wait=False, cancel_futures=True)

    async def run(
        self, size: int, connection: Hashable, fn: Callable[..., T], *args: Any, **kwargs: Any
    ) -> T:
        """``fn(*args, **kwargs)``, which decodes ``size`` bytes for ``connection``."""
        if size <= self.offload_bytes:
            return fn(*args, **kwargs)
        await self.budget.acquire(size, connection)
        future = asyncio.get_running_loop().run_in_executor(self.pool, lambda: fn(*args, **kwargs))
        try:
            result = await asyncio.shield(future)
        except asyncio.CancelledError:
            # The request is gone but its decode runs on: the bytes stay in decode until then.
            future.add_done_callback(lambda _: self.budget.release(size, connection))
            raise
        except BaseException:
            self.budget.release(size, connection)
            raise
        self.budget.release(size, connection)
        return result
