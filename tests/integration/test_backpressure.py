"""A full queue answers fast with 503 + Retry-After; a request past its deadline gets 504."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import httpx
from server_harness import metric_value, wait_for

from .support import (
    LONG_STEPS_LIMIT,
    MODEL,
    ServerFactory,
    error_of,
    json_observation,
    long_request,
)

INFER = f"/v1/models/{MODEL}/infer"
ONE_AT_A_TIME = ("--batching", "none", "--max-batch-size", "1")
LONG_LIMIT = ("--max-steps-limit", str(LONG_STEPS_LIMIT))


@dataclass
class Outcome:
    status: int = 0
    seconds: float = 0.0
    headers: dict[str, str] = field(default_factory=dict)
    body: dict = field(default_factory=dict)


def _flood(base_url: str, n: int, body: dict) -> list[Outcome]:
    outcomes = [Outcome() for _ in range(n)]
    barrier = threading.Barrier(n, timeout=30)

    def one(i: int) -> None:
        with httpx.Client(base_url=base_url, timeout=60) as client:
            client.get("/healthz")  # connect before the clock starts
            barrier.wait()
            started = time.monotonic()
            response = client.post(INFER, json=body)
            outcomes[i] = Outcome(
                response.status_code,
                time.monotonic() - started,
                dict(response.headers),
                response.json(),
            )

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(n)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not any(t.is_alive() for t in threads), "a flood request hung"
    return outcomes


def test_overload_answers_503_fast_with_retry_after_then_recovers(
    server_factory: ServerFactory,
) -> None:
    server = server_factory("--max-queue-size", "2", *ONE_AT_A_TIME, *LONG_LIMIT)
    flood = 12
    outcomes = _flood(server.base_url, flood, long_request())

    refused = [o for o in outcomes if o.status == 503]
    served = [o for o in outcomes if o.status == 200]
    assert len(refused) + len(served) == flood, [o.status for o in outcomes]
    # Two queued fit, and one computing once the worker has taken the first (it may not have
    # yet when the flood arrives; a fast worker may fit one more); the rest are refused.
    assert 2 <= len(served) <= 5, [o.status for o in outcomes]
    for outcome in refused:
        assert outcome.seconds < 0.5, f"503 took {outcome.seconds:.3f} s"
        retry_after = outcome.headers.get("retry-after")
        assert retry_after is not None and retry_after.isdigit() and int(retry_after) >= 1
        assert outcome.body["error"]["code"] == "RESOURCE_EXHAUSTED"
        assert "queue" in outcome.body["error"]["message"]
    slowest_refusal = max(o.seconds for o in refused)
    fastest_answer = min(o.seconds for o in served)
    assert slowest_refusal < fastest_answer
    print(
        f"overload: {len(refused)}/{flood} refused, slowest 503 in {slowest_refusal * 1e3:.1f} ms,"
        f" answers took {fastest_answer * 1e3:.0f}-{max(o.seconds for o in served) * 1e3:.0f} ms"
    )

    with server.client() as client:
        for label in range(5):
            response = client.post(INFER, json=json_observation(label))
            assert response.status_code == 200, response.text
    # A request is counted once its answer is sent, which an idle worker does from its own
    # thread: the last count may land a moment after the client has read the answer.
    wait_for(
        lambda: (
            server.metric("geco_requests_total", model=MODEL, transport="http", outcome="ok")
            == len(served) + 5
        ),
        10,
        "every answered request counted ok",
    )
    text = server.metrics_text()
    assert metric_value(text, "geco_requests_total", model=MODEL, transport="http",
                   outcome="overloaded") == len(refused)  # fmt: skip
    assert metric_value(text, "geco_queue_depth", model=MODEL) == 0


def test_request_past_its_deadline_is_504_and_never_computed(
    server_factory: ServerFactory,
) -> None:
    server = server_factory(*ONE_AT_A_TIME, *LONG_LIMIT)
    results: dict[str, httpx.Response] = {}

    def send(name: str, body: dict, headers: dict[str, str] | None = None) -> None:
        with server.client() as client:
            results[name] = client.post(INFER, json=body, headers=headers)

    before = server.progress(MODEL)
    occupant = threading.Thread(target=send, args=("occupant", long_request()), daemon=True)
    occupant.start()
    server.wait_computing(before, MODEL)  # the worker is busy with the long request now
    late = [
        threading.Thread(
            target=send, args=("body", json_observation(0, timeout=0.01)), daemon=True
        ),
        threading.Thread(
            target=send,
            args=("header", json_observation(1), {"X-Request-Timeout": "0.01"}),
            daemon=True,
        ),
        threading.Thread(
            target=send, args=("generous", json_observation(2, timeout=30.0)), daemon=True
        ),
    ]
    for thread in late:
        thread.start()
    for thread in [occupant, *late]:
        thread.join(timeout=60)
    assert not any(t.is_alive() for t in [occupant, *late])

    assert results["occupant"].status_code == 200
    assert results["generous"].status_code == 200
    for name in ("body", "header"):
        response = results[name]
        assert response.status_code == 504, (name, response.text)
        error = error_of(response)
        assert error["code"] == "DEADLINE_EXCEEDED"
        assert "deadline" in error["message"]

    text = server.metrics_text()
    assert metric_value(text, "geco_requests_total", model=MODEL, transport="http",
                   outcome="deadline") == 2  # fmt: skip
    # Dropped before compute: only the occupant and the generous request were planned.
    assert metric_value(text, "geco_nfe_count", model=MODEL) == 2
