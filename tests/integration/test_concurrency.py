"""Many WebSocket clients at once: all answered correctly, batched, and counted exactly."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from .support import (
    MODEL,
    ServerFactory,
    assert_actions,
    json_observation,
    observation,
    openpi_policy,
)

CLIENTS = 16
REQUESTS = 10


def samples(text: str) -> list[Any]:
    return [s for family in text_string_to_metric_families(text) for s in family.samples]


def value(text: str, name: str, **labels: str) -> float:
    found = [s.value for s in samples(text) if s.name == name and s.labels == labels]
    assert len(found) == 1, (name, labels, found)
    return found[0]


def test_sixteen_websocket_clients_are_served_batched_and_counted(
    server_factory: ServerFactory,
) -> None:
    # A fresh server, so every count below is this test's. The warm-up at start-up plans one
    # chunk through the policy directly, not through the scheduler: it is in no metric.
    server = server_factory()
    before = server.metrics_text()
    assert not [s for s in samples(before) if s.name == "geco_nfe_count"]

    answers: dict[int, list[dict[str, Any]]] = {}
    failures: list[str] = []
    barrier = threading.Barrier(CLIENTS, timeout=30)

    def robot(index: int) -> None:
        try:
            with openpi_policy(server) as policy:
                assert policy.get_server_metadata()["model"] == MODEL
                barrier.wait()  # every client connected: start together
                got = []
                for j in range(REQUESTS):
                    got.append(policy.infer(observation(index, seed=1000 * index + j)))
                answers[index] = got
        except Exception as exc:  # reported below, with the client's number
            failures.append(f"client {index}: {exc!r}")

    threads = [threading.Thread(target=robot, args=(i,), daemon=True) for i in range(CLIENTS)]
    started = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    elapsed = time.monotonic() - started
    assert not any(t.is_alive() for t in threads), "a client hung"
    assert not failures, failures
    assert sorted(answers) == list(range(CLIENTS))

    for index, got in answers.items():
        assert len(got) == REQUESTS
        for j, response in enumerate(got):
            assert_actions(response["actions"])
            assert response["actions"].dtype == np.float32
            assert response["seed"] == 1000 * index + j
            assert response["model"] == MODEL
            assert 1 <= response["nfe"] <= 30

    # Correct answers, not just well-formed ones: a request's chunk depends only on its
    # observation and seed, never on which other rows shared its batch.
    with server.client() as http:
        for index in range(CLIENTS):
            live = http.post(
                f"/v1/models/{MODEL}/infer", json=json_observation(index, seed=1000 * index)
            )
            assert live.status_code == 200
            reference = live.json()
            first = answers[index][0]
            assert first["nfe"] == reference["nfe"], index
            np.testing.assert_allclose(first["actions"], reference["actions"], atol=1e-4)
    references = CLIENTS

    text = server.metrics_text()
    ok_websocket = CLIENTS * REQUESTS
    labels = {"model": MODEL}
    cold = {**labels, "start": "cold"}  # no request here sends prev_actions
    assert value(text, "geco_nfe_count", **cold) == ok_websocket + references
    assert (
        value(text, "geco_requests_total", model=MODEL, transport="websocket", outcome="ok")
        == ok_websocket
    )
    assert (
        value(text, "geco_requests_total", model=MODEL, transport="http", outcome="ok")
        == references
    )
    nfe_sum = sum(r["nfe"] for got in answers.values() for r in got)
    assert value(text, "geco_nfe_sum", **cold) >= nfe_sum
    # Batching happened: some scheduler steps computed more than one row.
    steps = value(text, "geco_batch_size_count", **labels)
    single = value(text, "geco_batch_size_bucket", model=MODEL, le="1.0")
    assert steps > single, f"no step had more than one row ({steps} steps)"
    assert value(text, "geco_queue_depth", **labels) == 0
    print(f"{ok_websocket} websocket requests from {CLIENTS} clients in {elapsed:.2f} s")
