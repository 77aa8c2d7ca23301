"""API keys on every route and transport, probes configurable, keys never logged, TLS on
both ports, and no client-chosen model path.

Extends ``tests/integration/test_api_key.py`` (the native HTTP routes and openpi's WebSocket
client) and ``tests/server/grpc/test_grpc_ops.py`` (gRPC and OIP REST over TLS with a key).
Protected probes run on the served stack in process (``tests/inprocess.py``); keys on every
transport, the log and TLS on real servers.
"""

from __future__ import annotations

import ssl
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
import websockets.exceptions
import websockets.sync.client
from grpc_health.v1 import health_pb2, health_pb2_grpc
from inprocess import InProcessServer
from server_harness import ServerFactory, ServerProcess, make_certificate

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc

MODEL = "toy"
KEY = "s3cret-key-0f-the-operator"
WRONG = "wr0ng-key-a-client-guessed"
GOOD = {"Authorization": f"Api-Key {KEY}"}
STATE = [1.0, 0.0]
JSON_OBS = {STATE_KEY: STATE, PROMPT_KEY: "go to target 0"}
#: Routes a client may call without a key by default.
PROBES = ["/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", f"/v2/models/{MODEL}/ready",
          f"/v2/models/{MODEL}/versions/1/ready"]  # fmt: skip
DOCS = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}


@pytest.fixture(scope="module")
def keyed(module_server_factory: ServerFactory) -> ServerProcess:
    """A key-protected server logging at debug level (to show keys never reach the log)."""
    return module_server_factory("--log-level", "debug", api_key=KEY)


@pytest.fixture(scope="module")
def locked(
    toy_repository: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[InProcessServer]:
    """A key-protected service with the probes and /metrics protected too (in process)."""
    keys = tmp_path_factory.mktemp("locked-keys") / "keys.txt"
    keys.write_text(f"# test keys\n{KEY}\n")
    flags = ("--auth-health", "--auth-metrics", "--api-key-file", str(keys))
    served = InProcessServer.start(toy_repository, *flags, grpc=True)
    try:
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="module")
def http(keyed: ServerProcess) -> Iterator[httpx.Client]:
    with keyed.client() as client:
        yield client


def _example_body(path: str) -> Any:
    if path.endswith("/score"):
        return {"observations": [JSON_OBS]}
    if path.startswith("/v2/"):
        return {"inputs": [{"name": STATE_KEY, "datatype": "FP32", "shape": [2], "data": STATE}]}
    return JSON_OBS


def test_every_data_plane_route_needs_the_key(http: httpx.Client) -> None:
    """Every route of the OpenAPI schema (model routes with and without a version) is 401
    without a key and with a wrong one, except the probes, /metrics and the docs."""
    schema = http.get("/openapi.json").json()
    checked = 0
    for template, methods in schema["paths"].items():
        paths = [template]
        if template.startswith("/v2/models/{model}"):
            paths.append(template.replace("{model}", "{model}/versions/1"))
        for raw in paths:
            path = raw.replace("{model}", MODEL)
            if path in PROBES or path in DOCS or path == "/metrics":
                continue
            for method in methods:
                for headers in ({}, {"Authorization": f"Api-Key {WRONG}"}):
                    response = http.request(
                        method.upper(), path, json=_example_body(path), headers=headers
                    )
                    assert response.status_code == 401, (method, path, response.text)
                    error = response.json()["error"]  # OIP routes: KServe's plain string
                    assert "UNAUTHENTICATED" in str(error) or "API key" in str(error), error
                checked += 1
    assert checked >= 10
    assert http.post(f"/v2/models/{MODEL}/infer", json=_example_body("/v2/"), headers=GOOD)


@pytest.mark.parametrize("path", [*PROBES, "/metrics"])
def test_probes_and_metrics_are_open_by_default(http: httpx.Client, path: str) -> None:
    assert http.get(path).status_code == 200


@pytest.mark.parametrize("path", [*PROBES, "/metrics"])
def test_auth_health_and_auth_metrics_protect_them(locked: InProcessServer, path: str) -> None:
    with locked.client() as http:
        assert http.get(path).status_code == 401
        refused = http.get(path, headers={"Authorization": f"Bearer {WRONG}"})
        assert refused.status_code == 401 and refused.json()["error"]["code"] == "UNAUTHENTICATED"
        assert http.get(path, headers=GOOD).status_code == 200


def test_auth_health_protects_the_grpc_probes(locked: InProcessServer) -> None:
    channel = locked.channel()
    health = health_pb2_grpc.HealthStub(channel)
    oip = grpc_inference_pb2_grpc.GRPCInferenceServiceStub(channel)
    good = (("authorization", f"Api-Key {KEY}"),)
    for call in (
        lambda m: health.Check(health_pb2.HealthCheckRequest(), metadata=m, timeout=5),
        lambda m: oip.ServerLive(oip_pb.ServerLiveRequest(), metadata=m, timeout=5),
        lambda m: oip.ModelReady(oip_pb.ModelReadyRequest(name=MODEL), metadata=m, timeout=5),
    ):
        with pytest.raises(grpc.RpcError) as err:
            call(())
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert call(good) is not None


def test_keys_are_never_logged_nor_echoed(keyed: ServerProcess, http: httpx.Client) -> None:
    infer = f"/v1/models/{MODEL}/infer"
    for header in (f"Api-Key {WRONG}", f"Bearer {WRONG}", WRONG, f"Api-Key {KEY}"):
        response = http.post(infer, json=JSON_OBS, headers={"Authorization": header})
        assert WRONG not in response.text and KEY not in response.text
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        websockets.sync.client.connect(
            keyed.ws_url, additional_headers={"Authorization": f"Api-Key {WRONG}"}, proxy=None
        )
    assert WRONG.encode() not in refused.value.response.body
    stub = policy_pb2_grpc.PolicyServiceStub(keyed.channel())
    request = pb.InferRequest(
        model=MODEL,
        observation={STATE_KEY: pb.Tensor(dtype="float32", shape=[2], data=b"\0" * 8)},
        prompt="go to target 0",
    )
    with pytest.raises(grpc.RpcError) as err:
        stub.Infer(request, metadata=(("authorization", f"Api-Key {WRONG}"),), timeout=5)
    assert WRONG not in (err.value.details() or "")
    assert stub.Infer(request, metadata=(("authorization", f"Api-Key {KEY}"),), timeout=10).nfe
    log = keyed.log()
    assert "DEBUG" in log  # the server did log at debug level
    assert KEY not in log and WRONG not in log


def test_websocket_over_tls_with_the_key(server_factory: ServerFactory, tmp_path: Any) -> None:
    cert, key = make_certificate(tmp_path)
    server = server_factory(tls=(cert, key), api_key=KEY)
    context = ssl.create_default_context(cafile=str(cert))
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        websockets.sync.client.connect(server.ws_url, ssl=context, proxy=None)
    assert refused.value.response.status_code == 401
    with websockets.sync.client.connect(
        server.ws_url, ssl=context, additional_headers=GOOD, proxy=None
    ) as ws:
        assert msgpack_numpy.unpackb(ws.recv(timeout=10))["model"] == MODEL
        ws.send(msgpack_numpy.packb({**JSON_OBS, "seed": 3}))
        assert msgpack_numpy.unpackb(ws.recv(timeout=30))["seed"] == 3
    with pytest.raises(Exception):  # noqa: B017  (a plaintext client gets no answer at all)
        websockets.sync.client.connect(
            server.ws_url.replace("wss", "ws"), additional_headers=GOOD, open_timeout=5,
            proxy=None,
        )  # fmt: skip


HOSTILE_NAMES = ["..", "../toy", "..%2Ftoy", "%2e%2e", "/etc/passwd", "toy%2F..%2Ftoy", "~root",
                 "toy%00", "C:\\models", "models/toy", "\u202etoy"]  # fmt: skip


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_clients_cannot_name_a_path_outside_the_repository(
    http: httpx.Client, keyed: ServerProcess, name: str
) -> None:
    """A model is a name among the loaded ones, never a path: everything else is 404."""
    quoted = httpx.URL(f"/v1/models/{name}/infer")
    response = http.post(quoted, json=JSON_OBS, headers=GOOD)
    assert response.status_code == 404, response.text
    stub = policy_pb2_grpc.PolicyServiceStub(keyed.channel())
    request = pb.InferRequest(model=name, prompt="x")
    with pytest.raises(grpc.RpcError) as err:
        stub.Infer(request, metadata=(("authorization", f"Api-Key {KEY}"),), timeout=5)
    assert err.value.code() in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.INVALID_ARGUMENT)
    listing = http.get("/v1/models", headers=GOOD).json()
    assert [m["model"] for m in listing["models"]] == [MODEL]
