"""``--api-key-file``: every data-plane route checks the key; health and metrics stay open."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets.exceptions
import websockets.sync.client

from .support import (
    MODEL,
    ServerFactory,
    ServerProcess,
    assert_actions,
    error_of,
    json_observation,
    observation,
    openpi_policy,
)

KEY = "k"
INFER = f"/v1/models/{MODEL}/infer"


@pytest.fixture(scope="module")
def server(
    module_server_factory: ServerFactory, tmp_path_factory: pytest.TempPathFactory
) -> ServerProcess:
    key_file: Path = tmp_path_factory.mktemp("keys") / "api-keys"
    key_file.write_text(f"# the test key\n{KEY}\n\nanother-key\n")
    return module_server_factory("--api-key-file", str(key_file))


@pytest.fixture(scope="module")
def client(server: ServerProcess) -> Iterator[httpx.Client]:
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


def test_openpi_client_without_a_key_is_refused_at_the_handshake(server: ServerProcess) -> None:
    with pytest.raises(websockets.exceptions.InvalidStatus) as info, openpi_policy(server):
        pass
    assert info.value.response.status_code == 401
    assert b"UNAUTHENTICATED" in info.value.response.body


def test_openpi_client_with_a_wrong_key_is_refused(server: ServerProcess) -> None:
    refused = pytest.raises(websockets.exceptions.InvalidStatus)
    with refused as info, openpi_policy(server, api_key="wrong"):
        pass
    assert info.value.response.status_code == 401


def test_openpi_client_with_the_key_works(server: ServerProcess) -> None:
    with openpi_policy(server, api_key=KEY) as policy:
        assert policy.get_server_metadata()["model"] == MODEL
        response = policy.infer(observation(2))
        assert_actions(response["actions"])


def test_named_model_websocket_route_checks_the_key_too(server: ServerProcess) -> None:
    url = f"{server.ws_url}/ws/{MODEL}"
    refused = pytest.raises(websockets.exceptions.InvalidStatus)
    with refused as info, websockets.sync.client.connect(url, open_timeout=10):
        pass
    assert info.value.response.status_code == 401
    headers = {"Authorization": f"Bearer {KEY}"}
    with websockets.sync.client.connect(url, additional_headers=headers, open_timeout=10) as ws:
        assert isinstance(ws.recv(timeout=10), bytes)  # the metadata frame
