"""HTTP infer in JSON and msgpack (request, response, Accept), models, health, docs."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from server_harness import metric_value

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy

from .support import (
    ACTION_DIM,
    HORIZON,
    MODEL,
    ServerProcess,
    assert_actions,
    error_of,
    json_observation,
    observation,
)

MSGPACK = "application/msgpack"
INFER = f"/v1/models/{MODEL}/infer"


@pytest.fixture(scope="module")
def client(default_server: ServerProcess) -> Iterator[httpx.Client]:
    with default_server.client() as c:
        yield c


def _check_response(body: dict, *, arrays: bool) -> np.ndarray:
    actions = body["actions"]
    if arrays:
        assert isinstance(actions, np.ndarray) and actions.dtype == np.float32
    else:
        assert isinstance(actions, list)
    for key in ("nfe", "ood_score", "ood", "converged", "queue_ms"):
        assert key in body, key
    assert body["model"] == MODEL and body["version"] == "1"
    assert body["policy_timing"]["infer_ms"] > 0
    assert body["server_timing"]["infer_ms"] > 0
    return assert_actions(actions)


def _msgpack_body(label: int = 0, **params: object) -> bytes:
    return msgpack_numpy.packb(observation(label, **params))


@pytest.mark.parametrize(
    ("request_type", "accept", "response_type"),
    [
        ("json", None, "application/json"),
        ("json", MSGPACK, MSGPACK),
        ("json", "application/x-msgpack", MSGPACK),
        ("msgpack", None, MSGPACK),
        ("msgpack", "*/*", MSGPACK),
        ("msgpack", "application/json", "application/json"),
    ],
)
def test_infer_in_both_encodings_with_accept_negotiation(
    client: httpx.Client, request_type: str, accept: str | None, response_type: str
) -> None:
    headers = {"accept": accept} if accept else {}
    if request_type == "json":
        response = client.post(INFER, json=json_observation(1, seed=7), headers=headers)
    else:
        headers["content-type"] = MSGPACK
        response = client.post(INFER, content=_msgpack_body(1, seed=7), headers=headers)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].split(";")[0] == response_type
    if response_type == MSGPACK:
        body = msgpack_numpy.unpackb(response.content)
        _check_response(body, arrays=True)
    else:
        body = response.json()
        _check_response(body, arrays=False)
    assert body["seed"] == 7


def test_json_and_msgpack_agree_for_the_same_seed(client: httpx.Client) -> None:
    as_json = client.post(INFER, json=json_observation(2, seed=99)).json()
    as_msgpack = msgpack_numpy.unpackb(
        client.post(
            INFER, content=_msgpack_body(2, seed=99), headers={"content-type": MSGPACK}
        ).content
    )
    np.testing.assert_allclose(
        np.asarray(as_json["actions"], np.float32), as_msgpack["actions"], rtol=0, atol=1e-6
    )
    assert as_json["nfe"] == as_msgpack["nfe"]


def test_return_trace_over_http(client: httpx.Client) -> None:
    body = client.post(INFER, json=json_observation(0, return_trace=True)).json()
    assert len(body["residual_norms"]) == body["nfe"]
    plain = client.post(INFER, json=json_observation(0, return_trace=False)).json()
    assert "residual_norms" not in plain


def test_list_models(client: httpx.Client) -> None:
    response = client.get("/v1/models")
    assert response.status_code == 200
    body = response.json()
    assert body["default"] == MODEL
    assert [m["model"] for m in body["models"]] == [MODEL]
    assert body["failed"] == {}


def test_get_model_metadata(client: httpx.Client) -> None:
    response = client.get(f"/v1/models/{MODEL}")
    assert response.status_code == 200
    meta = response.json()
    assert meta["model"] == MODEL
    assert {f["key"] for f in meta["observation_spec"]} == {STATE_KEY, PROMPT_KEY}
    assert meta["action_spec"]["horizon"] == HORIZON
    assert meta["action_spec"]["dim"] == ACTION_DIM
    assert meta["sampler"]["max_steps"] == 30


@pytest.mark.parametrize(
    ("method", "path"),
    [("GET", "/v1/models/nope"), ("POST", "/v1/models/nope/infer")],
)
def test_unknown_model_is_404_not_found(client: httpx.Client, method: str, path: str) -> None:
    response = client.request(method, path, json=json_observation(0))
    assert response.status_code == 404
    error = error_of(response)
    assert error["code"] == "NOT_FOUND"
    assert "'nope'" in error["message"] and MODEL in error["message"]


def test_healthz_and_readyz(client: httpx.Client) -> None:
    health = client.get("/healthz")
    assert health.status_code == 200
    assert health.text.strip() == "OK"
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json() == {"ready": True, "models": [MODEL]}


def test_openapi_and_docs_are_served(client: httpx.Client) -> None:
    spec = client.get("/openapi.json")
    assert spec.status_code == 200
    paths = spec.json()["paths"]
    for path in ("/v1/models", "/v1/models/{model}", "/v1/models/{model}/infer", "/healthz"):
        assert path in paths, sorted(paths)
    content = paths["/v1/models/{model}/infer"]["post"]["requestBody"]["content"]
    assert {"application/json", MSGPACK} <= set(content)
    docs = client.get("/docs")
    assert docs.status_code == 200
    assert "text/html" in docs.headers["content-type"]
    assert "openapi.json" in docs.text


def test_metrics_is_prometheus_text(client: httpx.Client) -> None:
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    assert "geco_requests_total" in response.text
    assert 'geco_model_info{model="toy",objective="geco",version="1"} 1.0' in response.text


def test_unknown_model_names_do_not_become_metric_labels(client: httpx.Client) -> None:
    for i in range(3):
        assert (
            client.post(f"/v1/models/bogus-{i}/infer", json=json_observation(0)).status_code == 404
        )
    text = client.get("/metrics").text
    # A client must not mint metric series: the requests are counted under a fixed label.
    assert 'model="bogus-' not in text
    assert 'outcome="not_found"' in text


def test_metrics_count_answers_that_ran_out_of_steps(default_server: ServerProcess) -> None:
    with default_server.client() as client:
        exhausted = "geco_budget_exhausted_total"
        # No series until the server's first exhausted budget: none yet.
        before = metric_value(client.get("/metrics").text, exhausted, model=MODEL, default=0.0)
        # tolerance 0 never converges: the answer uses its whole budget of 3 steps.
        body = client.post(INFER, json=json_observation(0, max_steps=3, tolerance=0.0)).json()
        assert (body["nfe"], body["converged"]) == (3, False)
        # a huge tolerance converges at once: not counted.
        body = client.post(INFER, json=json_observation(0, tolerance=1e6)).json()
        assert body["converged"] is True
        text = client.get("/metrics").text
    assert metric_value(text, exhausted, model=MODEL) == before + 1
    assert metric_value(text, "geco_queue_capacity", model=MODEL) == 256  # the default
