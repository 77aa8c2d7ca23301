"""``/score`` as batch work, the served stack in process (``tests/inprocess.py``): each item's
NFE and OOD score are what the same item gets as a live call with the same seed (what the
route answered when every item was a live call), in order, across several decode chunks, bad
items answered in place; the per-class metrics appear for both classes."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from inprocess import InProcessServer

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_server.codec.items import CHUNK_ITEMS

MODEL = "toy"
N = CHUNK_ITEMS + 44  # two chunks, so two batch jobs
SEED = 11
BAD = (5, CHUNK_ITEMS + 3)  # a bad shape in each chunk
BAD_PLAN = 9  # prepares, but its warm start is refused when it is planned


@pytest.fixture(scope="module")
def client(toy_repository: Path) -> Iterator[httpx.Client]:
    served = InProcessServer.start(toy_repository, "--score-live-rows", "4")
    try:
        with served.client() as c:
            yield c
    finally:
        served.stop()


def _item(i: int) -> dict[str, Any]:
    return {STATE_KEY: label_state(i % 3, 3).tolist(), PROMPT_KEY: f"go to target {i % 3}"}


def _scored(client: httpx.Client, items: list[dict[str, Any]]) -> list[dict[str, Any]]:
    body = "".join(json.dumps(item) + "\n" for item in items).encode()
    response = client.post(
        f"/v1/models/{MODEL}/score",
        content=body,
        headers={"content-type": "application/x-ndjson"},
        params={"seed": SEED},
    )
    assert response.status_code == 200, response.text[:300]
    lines = [json.loads(line) for line in response.text.splitlines()]
    assert "summary" in lines[-1]
    return lines[:-1]


def test_each_item_scores_as_the_same_live_call_in_order(client: httpx.Client) -> None:
    items = [_item(i) for i in range(N)]
    for i in BAD:
        items[i][STATE_KEY] = [1.0]
    items[BAD_PLAN]["prev_actions"] = [[1.0]]
    results = _scored(client, items)
    assert [r["index"] for r in results] == list(range(N))
    for i in BAD:
        assert results[i]["error"]["key"] == STATE_KEY
    assert results[BAD_PLAN]["error"]["key"] == "prev_actions"
    for i in (0, 1, 2, 4, 6, 8, 10, CHUNK_ITEMS - 1, CHUNK_ITEMS, CHUNK_ITEMS + 4, N - 1):
        live = client.post(f"/v1/models/{MODEL}/infer", json={**_item(i), "seed": SEED + i})
        assert live.status_code == 200, live.text
        answer = live.json()
        assert results[i]["nfe"] == answer["nfe"], i
        assert results[i]["ood_score"] == pytest.approx(answer["ood_score"], rel=1e-5), i
        assert results[i]["ood"] == answer["ood"] and results[i]["converged"] == answer["converged"]


def test_a_scored_line_is_the_text_encode_json_gives_it(client: httpx.Client) -> None:
    from geco_server.codec.bodies import encode_json

    body = json.dumps(_item(0)) + "\n"
    response = client.post(
        f"/v1/models/{MODEL}/score",
        content=body.encode(),
        headers={"content-type": "application/x-ndjson"},
        params={"seed": SEED},
    )
    first = response.text.splitlines()[0]
    assert first.encode() == encode_json(json.loads(first))


def _sample(text: str, name: str, **labels: str) -> float:
    for line in text.splitlines():
        match = re.match(rf"^{name}\{{([^}}]*)\}} (\S+)$", line)
        if match and all(f'{k}="{v}"' in match[1] for k, v in labels.items()):
            return float(match[2])
    raise AssertionError(f"no sample {name} {labels}")


def test_per_class_metrics_appear(client: httpx.Client) -> None:
    _scored(client, [_item(i) for i in range(20)])
    live = client.post(f"/v1/models/{MODEL}/infer", json={**_item(0), "seed": 1})
    assert live.status_code == 200
    text = client.get("/metrics").text
    for work in ("live", "batch"):
        assert _sample(text, "geco_batch_size_by_class_count", model=MODEL, **{"class": work}) > 0
        assert _sample(text, "geco_queue_depth_by_class", model=MODEL, **{"class": work}) == 0
    assert _sample(text, "geco_batch_items_total", model=MODEL) >= 20
    # Every step counts in geco_batch_size too; its split by class adds up to it.
    total = _sample(text, "geco_batch_size_count", model=MODEL)
    by_class = sum(
        _sample(text, "geco_batch_size_by_class_count", model=MODEL, **{"class": w})
        for w in ("live", "batch")
    )
    assert total == by_class


def test_a_request_is_never_refused_its_own_later_chunks(toy_repository: Path) -> None:
    """A batch queue of one job: the request it admitted gets every chunk computed (each later
    chunk waits for the earlier one), not refusals for the items past its first chunk."""
    served = InProcessServer.start(toy_repository, "--max-queue-size", "1")
    try:
        with served.client() as c:
            items = [_item(i) for i in range(3 * CHUNK_ITEMS + 5)]
            results = _scored(c, items)
    finally:
        served.stop()
    assert [r["index"] for r in results] == list(range(len(items)))
    assert [r for r in results if "error" in r] == []
