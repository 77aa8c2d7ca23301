"""Batch offline scoring: ``POST /v1/models/toy/score`` in JSON lines, msgpack and .npz.

The served stack in process (``tests/inprocess.py``, HTTP through starlette's TestClient); the
route on a real server is ``tests/client/test_score.py``'s (``geco-score``).
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from inprocess import InProcessServer

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_client import msgpack_numpy

from .support import MODEL, NUM_LABELS, assert_actions, error_of, json_observation

N = 300
SCORE = f"/v1/models/{MODEL}/score"
NDJSON = "application/x-ndjson"
BAD_SHAPE, BAD_MISSING = 7, 150  # the items made bad in the JSON-lines body


@pytest.fixture(scope="module")
def server(toy_repository: Path) -> Iterator[InProcessServer]:
    served = InProcessServer.start(toy_repository)
    try:
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="module")
def client(server: InProcessServer) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


def _states() -> np.ndarray:
    return np.stack([label_state(i % NUM_LABELS, NUM_LABELS) for i in range(N)])


def _prompts() -> list[str]:
    return [f"go to target {i % NUM_LABELS}" for i in range(N)]


def _lines(response: httpx.Response) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    assert response.status_code == 200, response.text[:500]
    assert response.headers["content-type"].startswith(NDJSON)
    lines = [json.loads(line) for line in response.text.splitlines() if line.strip()]
    assert "summary" in lines[-1], lines[-1]
    results, summary = lines[:-1], lines[-1]["summary"]
    assert len(results) == N
    assert [r["index"] for r in results] == list(range(N))
    return results, summary


def _check_good(result: dict[str, Any]) -> None:
    assert set(result) >= {"index", "nfe", "ood_score", "ood", "converged"}, result
    assert 1 <= result["nfe"] <= 30
    assert np.isfinite(result["ood_score"])
    assert isinstance(result["ood"], bool) and isinstance(result["converged"], bool)


def _check_summary(summary: dict[str, Any], results: list[dict[str, Any]], errors: int) -> None:
    good = [r for r in results if "error" not in r]
    assert summary["count"] == N
    assert summary["errors"] == errors == N - len(good)
    nfe = np.array([r["nfe"] for r in good], dtype=float)
    assert summary["nfe"]["mean"] == pytest.approx(nfe.mean())
    assert summary["nfe"]["max"] == int(nfe.max())
    assert summary["nfe"]["p50"] == pytest.approx(np.percentile(nfe, 50))
    for key in ("p90", "p99"):
        assert nfe.min() <= summary["nfe"][key] <= nfe.max()
    assert summary["ood_rate"] == pytest.approx(np.mean([r["ood"] for r in good]))
    assert summary["converged_rate"] == pytest.approx(np.mean([r["converged"] for r in good]))
    assert sum(summary["ood_score"]["histogram"]["counts"]) == len(good)


def test_json_lines_with_bad_items_answer_every_line_in_order(client: httpx.Client) -> None:
    items: list[Any] = [json_observation(i) for i in range(N)]
    items[BAD_SHAPE][STATE_KEY] = [1.0, 2.0, 3.0]
    del items[BAD_MISSING][PROMPT_KEY]
    body = "\n".join(json.dumps(item) for item in items) + "\n"
    response = client.post(
        SCORE, content=body.encode(), headers={"content-type": NDJSON}, params={"seed": 5}
    )
    results, summary = _lines(response)
    for result in results:
        if result["index"] in (BAD_SHAPE, BAD_MISSING):
            continue
        _check_good(result)
        assert "actions" not in result
    shape_error = results[BAD_SHAPE]["error"]
    assert shape_error["code"] == "INVALID_ARGUMENT" and shape_error["key"] == STATE_KEY
    assert "shape" in shape_error["message"]
    missing_error = results[BAD_MISSING]["error"]
    assert missing_error["key"] == PROMPT_KEY and "missing" in missing_error["message"]
    _check_summary(summary, results, errors=2)


def test_msgpack_list_and_map_of_arrays_and_npz_agree(client: httpx.Client) -> None:
    states, prompts = _states(), _prompts()
    as_list = msgpack_numpy.packb(
        [{STATE_KEY: states[i], PROMPT_KEY: prompts[i]} for i in range(N)]
    )
    as_map = msgpack_numpy.packb({STATE_KEY: states, PROMPT_KEY: np.array(prompts)})
    buffer = io.BytesIO()
    np.savez(buffer, **{STATE_KEY: states, PROMPT_KEY: np.array(prompts)})
    bodies = {
        "msgpack-list": (as_list, "application/msgpack"),
        "msgpack-map": (as_map, "application/msgpack"),
        "npz": (buffer.getvalue(), "application/x-npz"),
    }
    runs = {}
    for name, (body, content_type) in bodies.items():
        response = client.post(
            SCORE, content=body, headers={"content-type": content_type}, params={"seed": 100}
        )
        results, summary = _lines(response)
        for result in results:
            _check_good(result)
        _check_summary(summary, results, errors=0)
        runs[name] = results
    # The same observations with the same seeds give the same answers in every encoding.
    reference = [(r["nfe"], r["converged"]) for r in runs["npz"]]
    for name, results in runs.items():
        assert [(r["nfe"], r["converged"]) for r in results] == reference, name
        scores = np.array([r["ood_score"] for r in results])
        np.testing.assert_allclose(scores, [r["ood_score"] for r in runs["npz"]], rtol=1e-5)


def test_return_actions_adds_each_chunk_matching_live_inference(client: httpx.Client) -> None:
    states, prompts = _states(), _prompts()
    body = msgpack_numpy.packb({STATE_KEY: states, PROMPT_KEY: prompts})
    response = client.post(
        SCORE,
        content=body,
        headers={"content-type": "application/msgpack"},
        params={"seed": 1000, "return_actions": "true", "max_steps": 5, "tolerance": 0},
    )
    results, summary = _lines(response)
    for result in results:
        assert_actions(result["actions"])
        assert result["nfe"] == 5
    assert summary["nfe"] == {"mean": 5.0, "p50": 5.0, "p90": 5.0, "p99": 5.0, "max": 5}
    # Item i was planned with seed 1000 + i: the live endpoint gives the same chunk.
    for index in (0, 1, 299):
        live = client.post(
            f"/v1/models/{MODEL}/infer",
            json=json_observation(index, seed=1000 + index, max_steps=5, tolerance=0),
        ).json()
        np.testing.assert_allclose(results[index]["actions"], live["actions"], rtol=1e-5, atol=1e-5)


def test_non_map_item_gets_an_error_line(client: httpx.Client) -> None:
    items: list[Any] = [json_observation(i) for i in range(N)]
    items[3] = [1, 2]
    body = "\n".join(json.dumps(item) for item in items)
    results, summary = _lines(client.post(SCORE, content=body, headers={"content-type": NDJSON}))
    assert results[3]["error"]["code"] == "INVALID_ARGUMENT"
    assert summary["errors"] == 1


@pytest.mark.parametrize(
    ("content", "content_type", "params", "status", "needle"),
    [
        (b"{}", "text/csv", {}, 400, "Content-Type"),
        (b"", NDJSON, {}, 400, "no observations"),
        (b"{not json\n", NDJSON, {}, 400, "line 1"),
        (b"\xc1garbage", "application/msgpack", {}, 400, "msgpack"),
        (b"not an archive", "application/x-npz", {}, 400, "npz"),
        (b'{"prompt": "x"}\n', NDJSON, {"max_steps": 0}, 400, "max_steps"),
        (b'{"prompt": "x"}\n', NDJSON, {"seed": -1}, 400, "seed"),
    ],
)
def test_whole_body_errors(
    client: httpx.Client,
    content: bytes,
    content_type: str,
    params: dict[str, Any],
    status: int,
    needle: str,
) -> None:
    response = client.post(
        SCORE, content=content, headers={"content-type": content_type}, params=params
    )
    assert response.status_code == status, response.text
    error = error_of(response)
    assert error["code"] == "INVALID_ARGUMENT"
    assert needle in error["message"]


def test_map_of_arrays_with_unequal_lengths_is_refused(client: httpx.Client) -> None:
    body = msgpack_numpy.packb({STATE_KEY: _states(), PROMPT_KEY: _prompts()[:10]})
    response = client.post(SCORE, content=body, headers={"content-type": "application/msgpack"})
    assert response.status_code == 400
    assert "leading dimension" in error_of(response)["message"]


def test_unknown_model_is_404(client: httpx.Client) -> None:
    response = client.post(
        "/v1/models/nope/score", content=b"{}\n", headers={"content-type": NDJSON}
    )
    assert response.status_code == 404
    assert error_of(response)["code"] == "NOT_FOUND"


def _npy_body() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, _states())  # a lone .npy array, not an .npz archive
    return buffer.getvalue()


@pytest.mark.parametrize(
    "body",
    [b"PK\x03\x04" + b"\x00" * 60, _npy_body()],
    ids=["corrupt-zip", "plain-npy"],
)
def test_unreadable_npz_is_400_not_500(server: InProcessServer, body: bytes) -> None:
    # A client of its own (on a real server, a 500 may also reset the connection it came on).
    with server.client() as fresh:
        response = fresh.post(SCORE, content=body, headers={"content-type": "application/x-npz"})
    assert response.status_code == 400, response.text
    assert error_of(response)["code"] == "INVALID_ARGUMENT"


def test_npz_with_an_object_array_is_refused_without_unpickling(client: httpx.Client) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **{STATE_KEY: np.array([{"x": 1}] * 3, dtype=object)})
    response = client.post(
        SCORE, content=buffer.getvalue(), headers={"content-type": "application/x-npz"}
    )
    assert response.status_code == 400
    assert "pickle" in error_of(response)["message"]
