"""SIGTERM drains: readiness false, new requests 503 UNAVAILABLE, in-flight ones finish, exit 0.

One scenario (``drain`` below) runs once on its own server; each test checks one promise of
DESIGN §6 / ``main.py`` against what the scenario recorded.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest

from .support import (
    LONG_STEPS,
    LONG_STEPS_LIMIT,
    MODEL,
    ServerFactory,
    ServerProcess,
    json_observation,
    observation,
    openpi_policy,
)

INFER = f"/v1/models/{MODEL}/infer"
GRACE_S = 20
IN_FLIGHT_HTTP = 3
POLL_S = 1.0
LATE_S = 0.5  # well after SIGTERM, still well inside the drain
# Twice the harness's long request: its ~0.5 s estimate is ~0.25 s now that the worker's
# per-step overhead is lower, too close to the 0.3 s this scenario needs before SIGTERM.
DRAIN_STEPS = LONG_STEPS


@dataclass
class Drain:
    server: ServerProcess
    http: dict[str, httpx.Response] = field(default_factory=dict)
    websocket: dict[str, Any] | None = None
    errors: list[str] = field(default_factory=list)
    # (seconds after SIGTERM, status); status 0 for a refused connection
    ready_statuses: list[tuple[float, int]] = field(default_factory=list)
    infer_outcomes: list[tuple[float, int, dict[str, Any]]] = field(default_factory=list)
    idle_websocket: str = ""
    returncode: int | None = None
    exit_s: float = 0.0


@pytest.fixture(scope="module")
def drain(module_server_factory: ServerFactory) -> Drain:
    server = module_server_factory(
        "--batching", "none", "--max-batch-size", "1",
        "--max-steps-limit", str(max(LONG_STEPS_LIMIT, DRAIN_STEPS)),
        "--shutdown-grace-s", str(GRACE_S),
    )  # fmt: skip
    record = Drain(server)

    def http_long(name: str) -> None:
        try:
            with server.client() as client:
                long = json_observation(0, max_steps=DRAIN_STEPS, tolerance=0.0, seed=1)
                record.http[name] = client.post(INFER, json=long)
        except Exception as exc:
            record.errors.append(f"{name}: {exc!r}")

    def websocket_long(policy: Any) -> None:
        try:
            record.websocket = policy.infer(
                observation(0, max_steps=DRAIN_STEPS, tolerance=0.0, seed=3)
            )
        except Exception as exc:
            record.errors.append(f"websocket: {exc!r}")

    with openpi_policy(server) as busy_ws, openpi_policy(server) as idle_ws:
        # ~2 s of queued work: one request at a time, each ~0.5 s; the WebSocket one last.
        threads = [
            threading.Thread(target=http_long, args=(f"http{i}",), daemon=True)
            for i in range(IN_FLIGHT_HTTP)
        ]
        for thread in threads:
            thread.start()
        time.sleep(0.1)
        threads.append(threading.Thread(target=websocket_long, args=(busy_ws,), daemon=True))
        threads[-1].start()
        time.sleep(0.2)
        assert all(t.is_alive() for t in threads), "a long request finished before SIGTERM"

        sent = time.monotonic()
        server.signal(signal.SIGTERM)
        time.sleep(0.05)
        # A new request on an already open WebSocket connection, right after SIGTERM.
        try:
            idle_ws.infer(observation(2))
            record.idle_websocket = "answered"
        except RuntimeError as exc:  # an error text frame
            record.idle_websocket = str(exc)
        except Exception as exc:  # the server closed the connection
            record.idle_websocket = type(exc).__name__
        # New connections during the drain, for up to POLL_S (the drain lasts ~1.5 s).
        with httpx.Client(base_url=server.base_url, timeout=10.0) as fresh:
            while time.monotonic() - sent < POLL_S and any(t.is_alive() for t in threads):
                at = time.monotonic() - sent
                try:
                    record.ready_statuses.append((at, fresh.get("/readyz").status_code))
                    response = fresh.post(INFER, json=json_observation(1))
                    record.infer_outcomes.append((at, response.status_code, response.json()))
                except httpx.TransportError as exc:  # the listener is closed
                    record.infer_outcomes.append((at, 0, {"transport": type(exc).__name__}))
                    break
                time.sleep(0.05)
        for thread in threads:
            thread.join(timeout=GRACE_S)
        assert not any(t.is_alive() for t in threads), "an in-flight request hung"

    try:
        record.returncode = server.wait(timeout_s=GRACE_S + 5)
    finally:
        record.exit_s = time.monotonic() - sent
    print(f"drain record: {record}")
    return record


def test_in_flight_http_requests_complete_with_200(drain: Drain) -> None:
    assert not [e for e in drain.errors if e.startswith("http")], drain.errors
    assert sorted(drain.http) == [f"http{i}" for i in range(IN_FLIGHT_HTTP)]
    for response in drain.http.values():
        assert response.status_code == 200, response.text
        assert response.json()["nfe"] == DRAIN_STEPS


def test_process_exits_0_within_the_grace_period(drain: Drain) -> None:
    assert drain.returncode == 0, drain.server.log()[-3000:]
    assert drain.exit_s < GRACE_S
    with pytest.raises(httpx.TransportError), httpx.Client(timeout=2.0) as late:
        late.get(drain.server.url("/healthz"))


def test_no_new_request_is_served_after_sigterm(drain: Drain) -> None:
    # New work is refused: 503 or, once the listener closed, a refused connection. Only a
    # request sent before the server noticed the signal (the very first poll) may be served.
    assert drain.infer_outcomes, "no request was sent after SIGTERM"
    for _, status, body in drain.infer_outcomes[1:]:
        assert status in (0, 503), (status, body)
        if status == 503:
            assert body["error"]["code"] == "UNAVAILABLE"
    assert all(status != 200 for _, status in drain.ready_statuses[1:]), drain.ready_statuses
    assert drain.idle_websocket != "answered"
    assert "UNAVAILABLE" in drain.idle_websocket or "ConnectionClosed" in drain.idle_websocket


def test_listener_answers_503_unavailable_for_the_whole_drain(drain: Drain) -> None:
    # The in-flight requests need ~1.5 s more; LATE_S after SIGTERM the server still drains
    # them, so a new connection must get readiness 503 and a 503 UNAVAILABLE answer.
    late_ready = [status for at, status in drain.ready_statuses if at >= LATE_S]
    assert late_ready and set(late_ready) == {503}, drain.ready_statuses
    late = [(status, body) for at, status, body in drain.infer_outcomes if at >= LATE_S]
    assert late, drain.infer_outcomes
    for status, body in late:
        assert status == 503, (status, body)
        assert body["error"]["code"] == "UNAVAILABLE"


def test_in_flight_websocket_request_is_answered(drain: Drain) -> None:
    assert not [e for e in drain.errors if e.startswith("websocket")], drain.errors
    assert drain.websocket is not None and drain.websocket["nfe"] == DRAIN_STEPS
