"""Requests that make every metric of the dashboard and the alert rules move: answers over
HTTP, WebSocket and the Open Inference Protocol REST API, some of them out of distribution,
and a bad request (outcome ``invalid``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import httpx
import websockets.sync.client
from prometheus_client.parser import text_string_to_metric_families
from server_harness import wait_for

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_client import msgpack_numpy

from .processes import Server
from .prometheus import Prometheus
from .shipped import MODEL

NUM_LABELS = 3
#: A state far from the three training states (on the unit circle): the field does not
#: vanish there, so the server flags the answer OOD.
FAR_STATE = [6.0, -6.0]
ROUNDS = 2
SCRAPE_WAIT_S = 30.0


@dataclass
class Traffic:
    """What was sent, by transport, and what the server answered."""

    sent: dict[str, int] = field(default_factory=dict)
    ood_flags: int = 0
    invalid: int = 0


def _json_obs(label: int, **extra: object) -> dict[str, object]:
    state = label_state(label % NUM_LABELS, NUM_LABELS).tolist()
    return {STATE_KEY: state, PROMPT_KEY: f"go to target {label % NUM_LABELS}", **extra}


def _count(traffic: Traffic, transport: str, n: int = 1) -> None:
    traffic.sent[transport] = traffic.sent.get(transport, 0) + n


def _one_round(server: Server, traffic: Traffic, round_: int) -> None:
    with httpx.Client(base_url=server.base_url, timeout=30.0, trust_env=False) as client:
        for i in range(6):
            body = _json_obs(i, seed=100 * round_ + i)
            if i == 5:
                body[STATE_KEY] = FAR_STATE
            reply = client.post(f"/v1/models/{MODEL}/infer", json=body)
            reply.raise_for_status()
            traffic.ood_flags += bool(reply.json()["ood"])
            _count(traffic, "http")
        bad = client.post(f"/v1/models/{MODEL}/infer", json={PROMPT_KEY: "go to target 0"})
        assert bad.status_code == 400, bad.text
        traffic.invalid += 1
        _count(traffic, "http")
        for i in range(2):
            oip = {
                "inputs": [
                    {"name": STATE_KEY, "shape": [1, 2], "datatype": "FP32",
                     "data": label_state(i, NUM_LABELS).tolist()},
                    {"name": PROMPT_KEY, "shape": [1], "datatype": "BYTES",
                     "data": [f"go to target {i}"]},
                ]
            }  # fmt: skip
            client.post(f"/v2/models/{MODEL}/infer", json=oip).raise_for_status()
            _count(traffic, "oip_http")
    with websockets.sync.client.connect(f"{server.ws_url}/ws/{MODEL}", open_timeout=10) as ws:
        msgpack_numpy.unpackb(ws.recv(timeout=10))  # the metadata frame
        for i in range(4):
            obs = _json_obs(i, seed=7 + i)
            obs[STATE_KEY] = label_state(i % NUM_LABELS, NUM_LABELS)
            ws.send(msgpack_numpy.packb(obs))
            answer = msgpack_numpy.unpackb(ws.recv(timeout=30))
            assert "actions" in answer, answer
            traffic.ood_flags += bool(answer["ood"])
            _count(traffic, "websocket")


def _scraped_total(prometheus: Prometheus) -> float:
    """Requests counted in what Prometheus has scraped: 0 before its first scrape of a
    ``geco_requests_total`` series (the query's result is empty until then)."""
    result = prometheus.query("sum(geco_requests_total)")
    return float(result[0]["value"][1]) if result else 0.0


def _server_total(server: Server) -> float:
    """Requests the server has counted: the sum of its ``geco_requests_total`` samples."""
    values = [
        sample.value
        for family in text_string_to_metric_families(server.metrics_text())
        for sample in family.samples
        if sample.name == "geco_requests_total"
    ]
    assert values, "the server's /metrics has no geco_requests_total sample"
    return sum(values)


def _scrapes(prometheus: Prometheus, server: Server) -> float:
    """Scrapes of ``server`` Prometheus has stored (one ``up`` sample each)."""
    instance = f"127.0.0.1:{server.http_port}"
    result = prometheus.query(f'count_over_time(up{{instance="{instance}"}}[1h])')
    return float(result[0]["value"][1]) if result else 0.0


def send_traffic(server: Server, prometheus: Prometheus) -> Traffic:
    traffic = Traffic()
    for round_ in range(ROUNDS):
        _one_round(server, traffic, round_)
        total = _server_total(server)
        wait_for(
            lambda total=total: _scraped_total(prometheus) >= total,
            SCRAPE_WAIT_S,
            f"Prometheus to scrape {total} requests",
            interval_s=0.25,
        )
        # Two more scrapes (1 s apart): each series has samples on both sides of the round.
        scrapes = _scrapes(prometheus, server)
        wait_for(
            lambda scrapes=scrapes: _scrapes(prometheus, server) >= scrapes + 2,
            SCRAPE_WAIT_S,
            "two more scrapes",
            interval_s=0.25,
        )
    assert traffic.ood_flags > 0, "no answer was flagged OOD: the OOD panels would be empty"
    return traffic
