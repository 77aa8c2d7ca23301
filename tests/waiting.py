"""The one bounded wait of the test suite: poll an observable condition until it holds.

    wait_for(lambda: server.metric("geco_queue_depth", model="toy") == 1, 10, "one queued")

Tests never sleep to let something happen: they wait for what they can observe (a metric on
``/metrics``, a log line, a process or socket state, a scheduler's own fields) and fail after a
bounded time naming what they waited for and the last value they saw. ``server_harness``
re-exports it.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

#: Seconds between two evaluations of a condition.
POLL_S = 0.02


class Unmet:
    """A falsy condition value that says why: ``return Unmet(f"/readyz {status}")``."""

    def __init__(self, why: str) -> None:
        self.why = why

    def __bool__(self) -> bool:
        return False

    def __repr__(self) -> str:
        return self.why


def wait_for(
    condition: Callable[[], T],
    timeout_s: float,
    what: str,
    *,
    interval_s: float = POLL_S,
    ignore: tuple[type[BaseException], ...] = (),
) -> T:
    """Evaluate ``condition()`` until it returns a truthy value, and return that value.

    ``condition`` is evaluated at least once, and again every ``interval_s`` until
    ``timeout_s`` has passed; then an ``AssertionError`` names ``what`` and the last value.
    An exception of a type in ``ignore`` counts as a falsy value (e.g. a connection refused
    while a server starts); any other exception propagates at once (a condition may raise to
    say that what it waits for can no longer happen).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            last: object = condition()
        except ignore as exc:
            last = exc
        else:
            if last:
                return last  # type: ignore[return-value]
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"timed out after {timeout_s:g} s waiting for {what}; last value: {last!r}"
            )
        # Why a sleep: this is the poll interval of the suite's one bounded wait.
        time.sleep(interval_s)


async def async_wait_for(
    condition: Callable[[], T],
    timeout_s: float,
    what: str,
    *,
    interval_s: float = POLL_S,
) -> T:
    """``wait_for`` from a coroutine: the polling runs on a worker thread, so the event loop
    goes on running (the condition may depend on callbacks it runs)."""
    return await asyncio.to_thread(wait_for, condition, timeout_s, what, interval_s=interval_s)
