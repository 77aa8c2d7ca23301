"""Resource caps, each configurable with a safe default and each enforced: connections (HTTP +
WebSocket) and WebSocket message size by uvicorn on a real server; gRPC calls, gRPC message
size and rows per Open Inference Protocol request by the served stack in process
(``tests/inprocess.py``: the gRPC server on a loopback port, HTTP through starlette's
TestClient). Request bytes over HTTP and K_max are
``tests/integration/test_malformed_requests.py``'s; the client timeout is
``tests/reliability/test_faults.py``'s."""

from __future__ import annotations

import argparse
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import grpc
import pytest
import websockets.exceptions
import websockets.sync.client
from inprocess import InProcessServer
from server_harness import ServerFactory, wait_for

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc
from geco_server.runtime.settings import ServerSettings, add_arguments, settings_from

MODEL = "toy"
OBS = {STATE_KEY: [1.0, 0.0], PROMPT_KEY: "go to target 0"}


def _settings(argv: list[str], environ: dict[str, str] | None = None) -> ServerSettings:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return settings_from(parser.parse_args(argv), environ or {})


def test_caps_have_safe_defaults_and_environment_variables() -> None:
    s = ServerSettings()
    assert (s.max_connections, s.max_grpc_calls) == (512, 512)
    assert s.ws_max_size == 16 * 2**20 <= s.max_request_bytes
    assert s.client_timeout_s == 30.0 and not s.auth_health and not s.auth_metrics
    environ = {"GECO_MAX_CONNECTIONS": "7", "GECO_MAX_GRPC_CALLS": "3",
               "GECO_MAX_WS_MESSAGE_BYTES": "99", "GECO_AUTH_HEALTH": "true"}  # fmt: skip
    s = _settings([], environ)
    assert (s.max_connections, s.max_grpc_calls, s.ws_max_size, s.auth_health) == (7, 3, 99, True)
    assert _settings(["--max-ws-message-bytes", "10", "--max-request-bytes", "5"]).ws_max_size == 5


@pytest.mark.parametrize(
    "flag", ["--max-connections", "--max-grpc-calls", "--max-ws-message-bytes",
             "--client-timeout-s", "--max-queue-size", "--max-request-bytes"],
)  # fmt: skip
def test_a_cap_of_zero_is_refused_naming_the_flag(flag: str) -> None:
    with pytest.raises(ValueError, match=f"{flag} must be > 0"):
        _settings([flag, "0"])


def test_connection_cap_refuses_websocket_and_http_beyond_it(server_factory: ServerFactory) -> None:
    server = server_factory("--max-connections", "3")
    url = f"{server.ws_url}/ws/{MODEL}"
    held = [websockets.sync.client.connect(url, proxy=None) for _ in range(3)]
    try:
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            websockets.sync.client.connect(url, proxy=None)
        assert refused.value.response.status_code == 503
        assert b"RESOURCE_EXHAUSTED" in refused.value.response.body
        with server.client() as http:
            assert http.get("/readyz").status_code == 503  # the fourth connection
    finally:
        held.pop().close()
    with websockets.sync.client.connect(url, proxy=None) as ws:  # a slot is free again
        ws.recv(timeout=10)
        ws.send(msgpack_numpy.packb(OBS))
        assert "actions" in msgpack_numpy.unpackb(ws.recv(timeout=30))
    for ws in held:
        ws.close()
    with server.client() as http:
        assert http.get("/readyz").status_code == 200


@pytest.fixture
def in_process(toy_repository: Path) -> Iterator[Callable[..., InProcessServer]]:
    """``in_process(*flags)``: the served stack with gRPC, stopped after the test."""
    started: list[InProcessServer] = []

    def start(*flags: str) -> InProcessServer:
        started.append(InProcessServer.start(toy_repository, *flags, grpc=True))
        return started[-1]

    try:
        yield start
    finally:
        for server in started:
            server.stop()


def test_grpc_call_cap_is_resource_exhausted(in_process: Callable[..., InProcessServer]) -> None:
    server = in_process("--max-grpc-calls", "2")
    stub = policy_pb2_grpc.PolicyServiceStub(server.channel())
    # Two open streams hold both slots (their request iterators do not end before `release`).
    release = threading.Event()
    streams = [stub.StreamInfer(_held_open(release), timeout=30) for _ in range(2)]
    try:
        for stream in streams:
            assert next(stream).id == "0"  # each is open and answering
        with pytest.raises(grpc.RpcError) as err:
            stub.Infer(_request(), timeout=10)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        for stream in streams:
            stream.cancel()
        release.set()
    assert _retry_infer(stub).nfe >= 1


def test_websocket_message_cap_closes_that_connection_only(server_factory: ServerFactory) -> None:
    server = server_factory("--max-ws-message-bytes", "2048")
    url = f"{server.ws_url}/ws/{MODEL}"
    with websockets.sync.client.connect(url, proxy=None) as big:
        big.recv(timeout=10)
        big.send(msgpack_numpy.packb({**OBS, "pad": "x" * 4096}))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            big.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    with websockets.sync.client.connect(url, proxy=None) as ws:
        ws.recv(timeout=10)
        ws.send(msgpack_numpy.packb(OBS))
        assert "actions" in msgpack_numpy.unpackb(ws.recv(timeout=30))


def test_grpc_message_cap_and_oip_row_cap(in_process: Callable[..., InProcessServer]) -> None:
    server = in_process("--max-request-bytes", "4096", "--max-batch-size", "2")
    stub = policy_pb2_grpc.PolicyServiceStub(server.channel())
    with pytest.raises(grpc.RpcError) as err:
        stub.Infer(_request(prompt="x" * 8000), timeout=10)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stub.Infer(_request(), timeout=30).nfe >= 1
    rows = {"inputs": [
        {"name": STATE_KEY, "datatype": "FP32", "shape": [3, 2], "data": [1.0, 0.0] * 3},
        {"name": PROMPT_KEY, "datatype": "BYTES", "shape": [3], "data": ["go to target 0"] * 3},
    ]}  # fmt: skip
    with server.client() as http:
        response = http.post(f"/v2/models/{MODEL}/infer", json=rows)
    assert response.status_code == 400 and "batch size 3 is outside [1, 2]" in response.text


def _request(request_id: str = "", prompt: str = "go to target 0") -> pb.InferRequest:
    return pb.InferRequest(
        id=request_id,
        model=MODEL,
        observation={STATE_KEY: pb.Tensor(dtype="float32", shape=[2], data=b"\0" * 8)},
        prompt=prompt,
    )


def _held_open(release: threading.Event) -> Iterator[pb.InferRequest]:
    """One request, then a stream that stays open without sending more until ``release`` is
    set (bounded: 30 s)."""
    yield _request("0")
    release.wait(30)


def _retry_infer(stub: policy_pb2_grpc.PolicyServiceStub) -> pb.InferResponse:
    """The slots free up once the server sees the cancellations (within a few tries)."""

    def served() -> pb.InferResponse | None:
        try:
            return stub.Infer(_request(), timeout=10)
        except grpc.RpcError as exc:
            if exc.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
                raise
            return None

    return wait_for(served, 10, "a gRPC call slot to free up", interval_s=0.1)
