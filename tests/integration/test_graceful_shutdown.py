"""SIGTERM drains: readiness false, new requests 503 UNAVAILABLE, in-flight ones finish, exit 0.

One scenario (``drain`` below) runs once on its own server; each test checks one promise of
``main.py``'s drain against what the scenario recorded.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest
from server_harness import WorkerProgress, wait_for
from waiting import Unmet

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
#: The drain lasts while the four long requests compute, one after the other. After SIGTERM a
#: new client polls this many times at each stage of it: at once, then each time one more of
#: the in-flight requests has been answered, until none is left.
POLLS_PER_STAGE = 3
#: Polls that must land inside the drain (a request still in flight after their answer).
MIN_DRAIN_POLLS = 3
DRAIN_STEPS = LONG_STEPS


@dataclass
class Drain:
    server: ServerProcess
    http: dict[str, httpx.Response] = field(default_factory=dict)
    websocket: dict[str, Any] | None = None
    errors: list[str] = field(default_factory=list)
    # (seconds after SIGTERM, status, whether a request was still in flight after the answer);
    # status 0 for a refused connection
    ready_statuses: list[tuple[float, int, bool]] = field(default_factory=list)
    infer_outcomes: list[tuple[float, int, dict[str, Any], bool]] = field(default_factory=list)
    idle_websocket: str = ""
    returncode: int | None = None
    exit_s: float = 0.0


def _wait_held(server: ServerProcess, before: WorkerProgress, queued: int) -> None:
    """Until one long request computes and ``queued`` wait behind it, none answered yet."""

    def held() -> bool:
        now = server.progress(MODEL)
        if now.answered != before.answered:
            raise AssertionError(f"a long request finished before SIGTERM ({before} -> {now})")
        return now.steps > before.steps and server.metric(
            "geco_queue_depth", model=MODEL, default=0.0
        ) == (queued)

    wait_for(held, 10, f"one long request computing and {queued} queued")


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
        # Queued work: one request computes at a time; the WebSocket one waits last.
        before = server.wait_idle(MODEL)
        threads = [
            threading.Thread(target=http_long, args=(f"http{i}",), daemon=True)
            for i in range(IN_FLIGHT_HTTP)
        ]
        for thread in threads:
            thread.start()
        _wait_held(server, before, IN_FLIGHT_HTTP - 1)
        threads.append(threading.Thread(target=websocket_long, args=(busy_ws,), daemon=True))
        threads[-1].start()
        _wait_held(server, before, IN_FLIGHT_HTTP)

        def in_flight() -> bool:
            return any(t.is_alive() for t in threads)

        sent = time.monotonic()
        server.signal(signal.SIGTERM)
        server.wait_log("received SIGTERM: draining")  # the server has noticed
        # A new request on an already open WebSocket connection, right after SIGTERM.
        try:
            idle_ws.infer(observation(2))
            record.idle_websocket = "answered"
        except RuntimeError as exc:  # an error text frame
            record.idle_websocket = str(exc)
        except Exception as exc:  # the server closed the connection: with which code
            code = getattr(getattr(exc, "rcvd", None), "code", None)
            record.idle_websocket = f"{type(exc).__name__} {code}"
        # New connections at every stage of the drain, until it is over.
        with httpx.Client(base_url=server.base_url, timeout=10.0) as fresh:

            def poll() -> bool:
                """One readiness probe and one request; False once the listener is closed."""
                at = time.monotonic() - sent
                try:
                    status = fresh.get("/readyz").status_code
                    record.ready_statuses.append((at, status, in_flight()))
                    response = fresh.post(INFER, json=json_observation(1))
                    record.infer_outcomes.append(
                        (at, response.status_code, response.json(), in_flight())
                    )
                except httpx.TransportError as exc:
                    record.infer_outcomes.append(
                        (at, 0, {"transport": type(exc).__name__}, in_flight())
                    )
                    return False
                return True

            def next_answer(answered: float) -> float | bool | Unmet:
                """The server's answer count once past ``answered``; True once no request is
                in flight any more (the drain is over)."""
                if not in_flight():
                    return True
                now = server.progress(MODEL).answered
                return now if now > answered else Unmet(f"{now:g} answered")

            answered: float | bool = before.answered
            for _ in range(len(threads)):  # one stage per in-flight request
                if answered is True or not all(poll() for _ in range(POLLS_PER_STAGE)):
                    break
                answered = wait_for(
                    lambda a=answered: next_answer(a),
                    GRACE_S,
                    "one more in-flight request to be answered",
                    ignore=(httpx.HTTPError,),  # the listener closes after the last one
                )
        for thread in threads:
            thread.join(timeout=GRACE_S)
        assert not in_flight(), "an in-flight request hung"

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
    # New work is refused: 503 or, once the listener closed, a refused connection. Every
    # request here was sent after the server logged that it had noticed the signal.
    assert drain.infer_outcomes, "no request was sent after SIGTERM"
    for _, status, body, _ in drain.infer_outcomes:
        assert status in (0, 503), (status, body)
        if status == 503:
            assert body["error"]["code"] == "UNAVAILABLE"
    assert all(status != 200 for _, status, _ in drain.ready_statuses), drain.ready_statuses
    # An open session idle at SIGTERM is closed 1012 (service restart), not answered an error:
    # the client reconnects elsewhere and sends again.
    assert drain.idle_websocket.startswith("ConnectionClosed") and drain.idle_websocket.endswith(
        " 1012"
    ), drain.idle_websocket


def test_listener_answers_503_unavailable_for_the_whole_drain(drain: Drain) -> None:
    # While a request is still in flight the listener stays open: a new connection gets
    # readiness 503 and a 503 UNAVAILABLE answer, never a refused connection.
    ready = [status for _, status, draining in drain.ready_statuses if draining]
    assert len(ready) >= MIN_DRAIN_POLLS and set(ready) == {503}, drain.ready_statuses
    during = [(status, body) for _, status, body, draining in drain.infer_outcomes if draining]
    assert len(during) >= MIN_DRAIN_POLLS, drain.infer_outcomes
    for status, body in during:
        assert status == 503, (status, body)
        assert body["error"]["code"] == "UNAVAILABLE"


def test_in_flight_websocket_request_is_answered(drain: Drain) -> None:
    assert not [e for e in drain.errors if e.startswith("websocket")], drain.errors
    assert drain.websocket is not None and drain.websocket["nfe"] == DRAIN_STEPS
