"""Iteration-level batching: a short request joins a long one mid-optimisation and leaves first.

The long request runs with tolerance 0 (never converges, so it uses all its steps). At the
brief's 128 steps the tiny model finishes in a few milliseconds, too short a window to send the
second request "after the first started" reliably, so the long request runs thousands of
steps (``LONG_TRIES``; both servers take a ``--max-steps-limit`` of the longest). The short
request is sent once ``/metrics`` shows the worker computing the long one (not after a fixed
head start), and the test checks the long one was still running then. Where the long one was
answered before any ``/metrics`` read saw it computing (a busy machine answered that read
late), it is sent again four times longer. In ``--batching
iteration`` the short one (1 step) joins at the next step and returns at once; in ``--batching
batch`` it has to wait for the whole long batch.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import httpx
import pytest

from .support import (
    LONG_STEPS,
    MODEL,
    AnsweredFirst,
    ServerFactory,
    ServerProcess,
    json_observation,
)

INFER = f"/v1/models/{MODEL}/infer"
#: The steps of this module's long request, tried in turn until one is seen computing: it must
#: still be running after a ``/metrics`` read has seen it and the short request has been sent
#: (CI once answered 24,000 steps, a few seconds here, before one read came back).
LONG_TRIES = (3 * LONG_STEPS, 12 * LONG_STEPS)


@dataclass
class Timed:
    status: int = 0
    nfe: int = 0
    queue_s: float = 0.0  # the server's queue_ms: submit → first compute step
    sent: float = 0.0
    done: float = 0.0

    @property
    def latency(self) -> float:
        return self.done - self.sent


def _post(client: httpx.Client, body: dict, out: Timed) -> None:
    out.sent = time.monotonic()
    response = client.post(INFER, json=body)
    out.done = time.monotonic()
    out.status = response.status_code
    if response.status_code == 200:
        body = response.json()
        out.nfe = body["nfe"]
        out.queue_s = body["queue_ms"] / 1e3


def long_then_short(server: ServerProcess) -> tuple[Timed, Timed]:
    for attempt, steps in enumerate(LONG_TRIES, 1):
        long, short = Timed(), Timed()
        with server.client() as c1, server.client() as c2:
            # Warm both connections so neither pays a connect inside the measured window.
            assert c1.get("/healthz").status_code == 200
            assert c2.get("/healthz").status_code == 200
            before = server.wait_idle(MODEL)
            long_request = json_observation(0, max_steps=steps, tolerance=0.0, seed=1)
            thread = threading.Thread(target=_post, args=(c1, long_request, long), daemon=True)
            thread.start()
            try:
                server.wait_computing(before, MODEL)
            except AnsweredFirst as exc:
                thread.join(timeout=120)
                if attempt == len(LONG_TRIES):
                    raise
                print(f"{exc}: again with {LONG_TRIES[attempt]} steps")
                continue
            _post(c2, json_observation(1, max_steps=1, seed=2), short)
            thread.join(timeout=120)
        break
    assert not thread.is_alive()
    assert (long.status, short.status) == (200, 200)
    assert (long.nfe, short.nfe) == (steps, 1)
    assert short.sent < long.done, "the long request was answered before the short one was sent"
    return long, short


@pytest.fixture(scope="module")
def servers(module_server_factory: ServerFactory) -> dict[str, ServerProcess]:
    flags = ("--max-steps-limit", str(LONG_TRIES[-1]))
    started = {
        mode: module_server_factory(*flags, "--batching", mode, wait=False)
        for mode in ("iteration", "batch")
    }
    return {mode: server.wait_ready() for mode, server in started.items()}


def test_short_request_overtakes_a_long_one_with_iteration_batching(
    servers: dict[str, ServerProcess],
) -> None:
    long, short = long_then_short(servers["iteration"])
    assert short.sent > long.sent
    assert short.done < long.done, "the short request waited for the long one"
    assert short.queue_s < 0.1 * (long.done - short.sent)
    assert short.latency < 0.5 * (long.done - short.sent), (short.latency, long.latency)
    print(f"iteration: long {long.latency * 1e3:.0f} ms, short {short.latency * 1e3:.1f} ms")


def test_short_request_waits_for_the_long_batch_with_batch_batching(
    servers: dict[str, ServerProcess],
) -> None:
    long, short = long_then_short(servers["batch"])
    # It waited in the queue for the rest of the long batch (the two answers then reach the
    # client within a hair of each other, in either order).
    remaining = long.done - short.sent
    assert short.queue_s >= 0.8 * remaining, "batch mode let a request join a running batch"
    assert short.latency >= 0.9 * remaining
    print(f"batch: long {long.latency * 1e3:.0f} ms, short {short.latency * 1e3:.1f} ms")


def test_iteration_batching_is_much_faster_for_the_short_request(
    servers: dict[str, ServerProcess],
) -> None:
    _, short_iteration = long_then_short(servers["iteration"])
    _, short_batch = long_then_short(servers["batch"])
    assert short_iteration.latency * 3 < short_batch.latency, (
        short_iteration.latency,
        short_batch.latency,
    )
