"""Every request that reaches any transport is counted once in ``geco_requests_total``.

A real server with an API key; each outcome is driven on each transport — answers, bad
bodies and frames, unknown models, missing keys — plus the caps (WebSocket sessions, HTTP
connections, gRPC calls, the queue), a deadline and a drain, and the counter's increase is
read from ``/metrics``. The Grafana panel's outcome values must all be ones the server records.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
import websockets.exceptions
import websockets.sync.client
from grpc_support import API_KEY, MODEL, infer_request, oip_request, prompt, state
from server_harness import LONG_STEPS, ServerFactory, ServerProcess, wait_for

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_server.runtime.metrics import OUTCOMES

ROOT = Path(__file__).resolve().parents[2]
KEY = (("authorization", f"Api-Key {API_KEY}"),)
#: Steps of a request that must still be computing while a test does several things: tens of
#: LONG_STEPS, so seconds on any machine; the server drains with a short grace period instead.
VERY_LONG_STEPS = 40 * LONG_STEPS


def _total(server: ServerProcess, transport: str, outcome: str, model: str) -> float:
    return server.metric(
        "geco_requests_total",
        model=model,
        transport=transport,
        outcome=outcome,
        default=0.0,
    )


def _readable_total(server: ServerProcess, transport: str, outcome: str, model: str) -> float:
    """``_total``, or NaN while the server still refuses the connection (its cap is full)."""
    try:
        return _total(server, transport, outcome, model)
    except httpx.HTTPStatusError:
        return float("nan")


def _json_obs() -> dict[str, Any]:
    return {STATE_KEY: state(0).tolist(), PROMPT_KEY: prompt(0)}


def _headers(key: bool) -> dict[str, str]:
    return {"Authorization": f"Api-Key {API_KEY}"} if key else {}


# --- one request of each case, per transport ------------------------------------------------


def http(server: ServerProcess, case: str) -> None:
    model = "nope" if case == "not_found" else MODEL
    body = {"bogus": 1} if case == "invalid" else _json_obs()
    with server.client() as client:
        client.post(
            f"/v1/models/{model}/infer", json=body, headers=_headers(case != "unauthenticated")
        )


def http_score(server: ServerProcess, case: str) -> None:
    model = "nope" if case == "not_found" else MODEL
    body = b"not json\n" if case == "invalid" else json.dumps(_json_obs()).encode() + b"\n"
    headers = {"content-type": "application/x-ndjson", **_headers(case != "unauthenticated")}
    with server.client() as client:
        client.post(f"/v1/models/{model}/score", content=body, headers=headers).read()


def websocket(server: ServerProcess, case: str) -> None:
    model = "nope" if case == "not_found" else MODEL
    headers = _headers(case != "unauthenticated")
    try:
        with websockets.sync.client.connect(
            f"{server.ws_url}/ws/{model}", additional_headers=headers, proxy=None
        ) as ws:
            ws.recv(timeout=10)  # the metadata frame
            frame = {"bogus": 1} if case == "invalid" else _json_obs()
            ws.send(msgpack_numpy.packb(frame))
            ws.recv(timeout=30)
    except websockets.exceptions.InvalidStatus:
        pass  # refused at the handshake


def _policy_request(case: str) -> pb.InferRequest:
    request = infer_request(0)
    if case == "not_found":
        request.model = "nope"
    if case == "invalid":
        request.observation[STATE_KEY].shape[:] = [3]  # two floats of data for three
    return request


def grpc_unary(server: ServerProcess, case: str) -> None:
    stub = server.policy_stub()
    metadata = () if case == "unauthenticated" else KEY
    with contextlib.suppress(grpc.RpcError):
        stub.Infer(_policy_request(case), metadata=metadata, timeout=30)


def grpc_stream(server: ServerProcess, case: str) -> None:
    stub = server.policy_stub()
    metadata = () if case == "unauthenticated" else KEY
    try:
        for _ in stub.StreamInfer(iter([_policy_request(case)]), metadata=metadata, timeout=30):
            pass
    except grpc.RpcError:
        pass


def oip_http(server: ServerProcess, case: str) -> None:
    model = "nope" if case == "not_found" else MODEL
    inputs = [
        {"name": STATE_KEY, "datatype": "FP32", "shape": [1, 2], "data": state(0).tolist()},
        {"name": PROMPT_KEY, "datatype": "BYTES", "shape": [1], "data": [prompt(0)]},
    ]
    if case == "invalid":
        inputs[0]["datatype"] = "FP64"
    with server.client() as client:
        client.post(
            f"/v2/models/{model}/infer",
            json={"inputs": inputs},
            headers=_headers(case != "unauthenticated"),
        )


def oip_grpc(server: ServerProcess, case: str) -> None:
    request = oip_request(0)
    if case == "not_found":
        request.model_name = "nope"
    if case == "invalid":
        request.inputs[0].datatype = "FP64"
    metadata = () if case == "unauthenticated" else KEY
    with contextlib.suppress(grpc.RpcError):
        server.oip_stub().ModelInfer(request, metadata=metadata, timeout=30)


TRANSPORTS: dict[str, Callable[[ServerProcess, str], None]] = {
    "http": http,
    "http_score": http_score,
    "websocket": websocket,
    "grpc": grpc_unary,
    "grpc_stream": grpc_stream,
    "oip_http": oip_http,
    "oip_grpc": oip_grpc,
}


@pytest.fixture(scope="module")
def keyed_server(module_server_factory: ServerFactory) -> ServerProcess:
    return module_server_factory(api_key=API_KEY)


@pytest.mark.parametrize("case", ["ok", "invalid", "not_found", "unauthenticated"])
@pytest.mark.parametrize("transport", list(TRANSPORTS))
def test_each_outcome_on_each_transport_is_counted_once(
    keyed_server: ServerProcess, transport: str, case: str
) -> None:
    # An unknown model, or a call refused before the model is looked at: one fixed label.
    model = "_unknown" if case in ("not_found", "unauthenticated") else MODEL
    before = _total(keyed_server, transport, case, model)
    TRANSPORTS[transport](keyed_server, case)
    wait_for(
        lambda: _total(keyed_server, transport, case, model) == before + 1,
        10.0,
        f"geco_requests_total{{transport={transport!r}, outcome={case!r}, model={model!r}}}"
        f" to go from {before} to {before + 1}",
    )


def test_caps_deadlines_and_drains_are_counted(server_factory: ServerFactory) -> None:
    server = server_factory(
        "--batching", "none", "--max-queue-size", "1", "--max-connections", "2",
        "--max-grpc-calls", "1", "--max-steps-limit", str(VERY_LONG_STEPS),
        "--shutdown-grace-s", "2",
    )  # fmt: skip
    # WebSocket sessions past --max-connections: refused at the handshake, "overloaded".
    before = _total(server, "websocket", "overloaded", MODEL)
    http_before = _total(server, "http", "overloaded", "_unknown")
    held = [
        websockets.sync.client.connect(f"{server.ws_url}/ws/{MODEL}", proxy=None) for _ in range(2)
    ]
    try:
        with pytest.raises(websockets.exceptions.InvalidStatus):
            websockets.sync.client.connect(f"{server.ws_url}/ws/{MODEL}", proxy=None)
        # HTTP past the cap: uvicorn answers 503 before the app; counted from its log line.
        assert httpx.get(server.url("/readyz"), trust_env=False).status_code == 503
    finally:
        for ws in held:
            ws.close()
    # /metrics itself needs a connection: read it once the server has seen the sockets close.
    wait_for(
        lambda: _readable_total(server, "websocket", "overloaded", MODEL) == before + 1,
        10.0,
        "the refused WebSocket handshake counted",
    )
    assert _total(server, "http", "overloaded", "_unknown") == http_before + 1

    # A long request computing, one more queued: the queue (size 1) is full, the next is
    # "overloaded"; a queued request whose deadline passes is "deadline"; a second gRPC call
    # while one is in flight is refused by the call cap.
    progress = server.progress(MODEL)
    long_body = {**_json_obs(), "max_steps": VERY_LONG_STEPS, "tolerance": 0.0}
    with server.client() as client:
        long_call = threading.Thread(
            target=lambda: client.post(f"/v1/models/{MODEL}/infer", json=long_body)
        )
        long_call.start()
        try:
            server.wait_computing(progress, MODEL)
            deadline_before = _total(server, "http", "deadline", MODEL)
            with server.client() as other:
                queued = other.post(
                    f"/v1/models/{MODEL}/infer", json={**_json_obs(), "timeout": 0.2}
                )
            assert queued.status_code == 504
            assert _total(server, "http", "deadline", MODEL) == deadline_before + 1

            stub = server.policy_stub()
            call_before = _total(server, "grpc", "overloaded", MODEL)
            first = stub.Infer.future(infer_request(0), timeout=60)
            wait_for(
                lambda: server.metric("geco_queue_depth", model=MODEL, default=0.0) == 1,
                10.0,
                "the gRPC call queued behind the long request",
            )
            with pytest.raises(grpc.RpcError) as refused:
                stub.Infer(infer_request(0), timeout=30)
            assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            # It was refused by the call cap (one call in flight) before the model was known.
            assert _total(server, "grpc", "overloaded", "_unknown") >= 1
            assert _total(server, "grpc", "overloaded", MODEL) == call_before
            queue_before = _total(server, "http", "overloaded", MODEL)
            with server.client() as other:
                assert other.post(f"/v1/models/{MODEL}/infer", json=_json_obs()).status_code == 503
            assert _total(server, "http", "overloaded", MODEL) == queue_before + 1

            # Draining: new requests are "unavailable" while the in-flight ones finish.
            server.signal(signal.SIGTERM)
            server.wait_log("draining")
            unavailable_before = _total(server, "http", "unavailable", MODEL)
            with server.client() as other:
                assert other.post(f"/v1/models/{MODEL}/infer", json=_json_obs()).status_code == 503
            assert _total(server, "http", "unavailable", MODEL) == unavailable_before + 1
            first.cancel()
        finally:
            long_call.join(timeout=60)
    assert server.wait(timeout_s=60) == 0


def test_the_dashboard_outcomes_are_the_server_outcomes() -> None:
    dashboard = json.loads((ROOT / "deploy/grafana/dashboards/geco-serve.json").read_text())
    (panel,) = (p for p in dashboard["panels"] if p.get("title") == "Requests by outcome")
    described = panel["description"]
    for outcome in OUTCOMES:
        if outcome != "cancelled":
            assert outcome in described, outcome
    assert "cancelled" in described
