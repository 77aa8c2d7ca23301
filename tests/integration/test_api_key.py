"""``--api-key-file``: every data-plane route checks the key; health and metrics stay open.

The served stack in process (``tests/inprocess.py``): HTTP through starlette's TestClient,
openpi's WebSocket as an in-memory session, as its client sends the key (``Authorization:
Api-Key …``). ``tests/security/test_access.py`` checks keys on a real server on every transport.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from inprocess import InProcessServer, WebSocketDenialResponse

from geco_client import msgpack_numpy

from .support import MODEL, assert_actions, error_of, json_observation, observation

KEY = "k"
INFER = f"/v1/models/{MODEL}/infer"


@pytest.fixture(scope="module")
def server(
    toy_repository: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[InProcessServer]:
    key_file: Path = tmp_path_factory.mktemp("keys") / "api-keys"
    key_file.write_text(f"# the test key\n{KEY}\n\nanother-key\n")
    served = InProcessServer.start(toy_repository, "--api-key-file", str(key_file))
    try:
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="module")
def client(server: InProcessServer) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


PROTECTED = [
    ("POST", INFER),
    ("GET", "/v1/models"),
    ("GET", f"/v1/models/{MODEL}"),
    ("POST", f"/v1/models/{MODEL}/score"),
]


@pytest.mark.parametrize(("method", "path"), PROTECTED)
@pytest.mark.parametrize(
    "authorization",
    [None, "Api-Key wrong", "Bearer wrong", "Api-Key", f"Basic {KEY}", KEY, f"Api-Key {KEY}x"],
)
def test_missing_or_wrong_key_is_401_unauthenticated(
    client: httpx.Client, method: str, path: str, authorization: str | None
) -> None:
    headers = {"authorization": authorization} if authorization is not None else {}
    response = client.request(method, path, json=json_observation(0), headers=headers)
    assert response.status_code == 401, response.text
    error = error_of(response)
    assert error["code"] == "UNAUTHENTICATED"
    assert KEY + "x" not in response.text  # the key presented is never echoed


@pytest.mark.parametrize("authorization", [f"Api-Key {KEY}", f"Bearer {KEY}", f"api-key {KEY}",
                                           f"BEARER {KEY}", "Api-Key another-key"])  # fmt: skip
def test_right_key_is_200(client: httpx.Client, authorization: str) -> None:
    headers = {"authorization": authorization}
    response = client.post(INFER, json=json_observation(1), headers=headers)
    assert response.status_code == 200, response.text
    assert_actions(response.json()["actions"])
    assert client.get("/v1/models", headers=headers).status_code == 200
    assert client.get(f"/v1/models/{MODEL}", headers=headers).status_code == 200


def test_unknown_model_with_a_right_key_is_still_404(client: httpx.Client) -> None:
    response = client.get("/v1/models/nope", headers={"authorization": f"Api-Key {KEY}"})
    assert response.status_code == 404


@pytest.mark.parametrize("path", ["/healthz", "/readyz", "/metrics"])
def test_health_and_metrics_stay_open(client: httpx.Client, path: str) -> None:
    assert client.get(path).status_code == 200


def test_openpi_client_without_a_key_is_refused_at_the_handshake(server: InProcessServer) -> None:
    with pytest.raises(WebSocketDenialResponse) as info, server.websocket("/"):
        pass
    assert info.value.status_code == 401
    assert b"UNAUTHENTICATED" in info.value.content


def test_openpi_client_with_a_wrong_key_is_refused(server: InProcessServer) -> None:
    refused = pytest.raises(WebSocketDenialResponse)
    with refused as info, server.websocket("/", headers={"Authorization": "Api-Key wrong"}):
        pass
    assert info.value.status_code == 401


def test_openpi_client_with_the_key_works(server: InProcessServer) -> None:
    with server.websocket("/", headers={"Authorization": f"Api-Key {KEY}"}) as ws:
        assert msgpack_numpy.unpackb(ws.receive_bytes())["model"] == MODEL
        ws.send_bytes(msgpack_numpy.packb(observation(2)))
        assert_actions(msgpack_numpy.unpackb(ws.receive_bytes())["actions"])


def test_named_model_websocket_route_checks_the_key_too(server: InProcessServer) -> None:
    path = f"/ws/{MODEL}"
    refused = pytest.raises(WebSocketDenialResponse)
    with refused as info, server.websocket(path):
        pass
    assert info.value.status_code == 401
    with server.websocket(path, headers={"Authorization": f"Bearer {KEY}"}) as ws:
        assert isinstance(ws.receive_bytes(), bytes)  # the metadata frame
