"""Scoring LeRobot data (the fixture LeRobot's own code wrote) on a real server: a data parquet
file scores exactly as the same frames sent as JSON lines, ``geco-score`` on the dataset folder
exactly as the parquet file, every result names its episode and frame, and the summary has the
per-episode table."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from integration.support import ServerProcess

pytest.importorskip("pyarrow")
pytest.importorskip("av")

import pyarrow.parquet as pq

from geco_client.lerobot.reader import LeRobotReader
from geco_client.lerobot.scoring import dataset_batches
from geco_client.summary import episode_stop_call, episode_table

from .support import API_KEY, MT10_MODEL, run_script
from .test_score import same

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot" / "v3"
DATA = FIXTURE / "data" / "chunk-000" / "file-000.parquet"
TASKS = ["close the drawer", "slide the window open"]
HEADERS = {"Authorization": f"Api-Key {API_KEY}"}
pytestmark = pytest.mark.timeout(90)


def _post(server: ServerProcess, body: bytes, content_type: str, **params: Any) -> list[Any]:
    response = httpx.post(
        server.url(f"/v1/models/{MT10_MODEL}/score"),
        content=body,
        params=params,
        headers={**HEADERS, "Content-Type": content_type},
        timeout=60,
    )
    assert response.status_code == 200, response.text[:400]
    return [json.loads(line) for line in response.text.splitlines() if line.strip()]


def _json_lines() -> bytes:
    """The parquet file's frames as JSON lines of the model's keys (the task as its text)."""
    rows = pq.read_table(DATA).to_pylist()
    return b"".join(
        json.dumps({
            "observation/state": row["observation.state"],
            "prompt": TASKS[row["task_index"]],
            "episode_index": row["episode_index"],
            "frame_index": row["frame_index"],
        }).encode() + b"\n"
        for row in rows
    )  # fmt: skip


@pytest.fixture(scope="module")
def parquet_lines(shared_server: ServerProcess) -> list[Any]:
    return _post(
        shared_server, DATA.read_bytes(), "application/vnd.apache.parquet",
        seed=5, tasks=json.dumps(TASKS),
    )  # fmt: skip


def test_a_parquet_file_scores_as_the_same_frames_in_json_lines(
    shared_server: ServerProcess, parquet_lines: list[Any]
) -> None:
    lines = _post(shared_server, _json_lines(), "application/x-ndjson", seed=5)
    assert lines == parquet_lines
    results, summary = parquet_lines[:-1], parquet_lines[-1]["summary"]
    assert len(results) == 45 and summary["errors"] == 0
    assert [(r["episode_index"], r["frame_index"]) for r in results] == [
        (e, f) for e, n in enumerate((12, 15, 18)) for f in range(n)
    ]
    table = summary["episodes"]
    assert [(row["episode_index"], row["frames"]) for row in table] == [(0, 12), (1, 15), (2, 18)]
    for row in table:
        scores = [r["ood_score"] for r in results if r["episode_index"] == row["episode_index"]]
        assert row["ood_score_max"] == max(scores)
        assert row["ood_score_mean"] == pytest.approx(np.mean(scores))
    # The episode-level test's column is there exactly when the model carries a calibrated one.
    model = httpx.get(shared_server.url(f"/v1/models/{MT10_MODEL}"), headers=HEADERS).json()
    stop_call = episode_stop_call((model.get("ood") or {}).get("episode"))
    for row in table:
        if stop_call is None:
            assert "detector_stop_call" not in row
        else:
            scores = [r["ood_score"] for r in results if r["episode_index"] == row["episode_index"]]
            task = TASKS[0] if row["episode_index"] != 1 else TASKS[1]
            assert row["detector_stop_call"] == stop_call(scores, task)


def test_geco_score_streams_the_dataset_folder(
    shared_server: ServerProcess, parquet_lines: list[Any], tmp_path: Path
) -> None:
    output = tmp_path / "scores.parquet"
    result = run_script(
        ["-m", "geco_client.score", str(FIXTURE), "--server", shared_server.base_url,
         "--seed", "5", "--batch", "16", "--output", str(output)],
        env={**os.environ, "GECO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "45/45" in result.stderr
    assert same(json.loads(result.stdout), parquet_lines[-1]["summary"])
    rows = pq.read_table(output).to_pylist()
    fields = ("index", "episode_index", "frame_index", "nfe", "ood_score", "ood", "converged")
    assert same(
        [{k: r[k] for k in fields} for r in rows],
        [{k: r[k] for k in fields} for r in parquet_lines[:-1]],
    )


def test_geco_score_sends_a_data_file_with_its_tasks(
    shared_server: ServerProcess, parquet_lines: list[Any], tmp_path: Path
) -> None:
    output = tmp_path / "scores.jsonl"
    result = run_script(
        ["-m", "geco_client.score", str(DATA), "--server", shared_server.base_url,
         "--seed", "5", "--output", str(output)],
        env={**os.environ, "GECO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert same([json.loads(line) for line in output.read_text().splitlines()], parquet_lines[:-1])


def test_parquet_refusals_are_named(shared_server: ServerProcess) -> None:
    url = shared_server.url(f"/v1/models/{MT10_MODEL}/score")
    headers = {**HEADERS, "Content-Type": "application/vnd.apache.parquet"}
    untasked = httpx.post(url, content=DATA.read_bytes(), headers=headers, timeout=30)
    assert untasked.status_code == 400
    assert "tasks query parameter" in untasked.json()["error"]["message"]
    garbage = httpx.post(url, content=b"PAR1 not really", headers=headers, timeout=30)
    assert garbage.status_code == 400
    assert "not a readable parquet file" in garbage.json()["error"]["message"]


def test_dataset_batches_decode_the_cameras_a_model_reads() -> None:
    from geco.data import EpisodeDataset

    spec = [
        {"key": "observation/images/top", "kind": "image"},
        {"key": "observation/state", "kind": "state"},
        {"key": "prompt", "kind": "prompt"},
    ]
    items = [i for batch in dataset_batches(LeRobotReader(FIXTURE), spec, batch=10) for i in batch]
    ds = EpisodeDataset(FIXTURE)
    assert len(items) == len(ds) == 45
    np.testing.assert_array_equal(
        np.stack([i["observation/images/top"] for i in items]), ds.columns["observation/images/top"]
    )
    assert [i["prompt"] for i in items] == [ds.meta.prompts[int(p)] for p in ds.columns["prompt"]]
    assert {k for k in items[0]} == {*(f["key"] for f in spec), "episode_index", "frame_index"}


def test_the_episode_table_runs_the_episode_level_test() -> None:
    episode = pytest.importorskip("geco_client.episode")
    kinds = {"first": (1.0, 1.0), "cold": (1.0, 1.0), "warm": (1.0, 1.0)}
    test = episode.EpisodeTest(threshold=2.0, drift=0.5, kinds=kinds)
    stop_call = episode_stop_call(test.wire())
    assert stop_call is not None
    quiet, loud = [1.0] * 6, [1.0, 1.0, 4.0, 4.0, 4.0, 1.0]  # z = 0, then 3 a call
    rows = [
        {"episode_index": e, "frame_index": f, "ood_score": s, "nfe": 3, "ood": False}
        for e, scores in enumerate((quiet, loud))
        for f, s in enumerate(scores)
    ]
    table = episode_table(rows, stop_call, {0: "close the drawer", 1: "close the drawer"})
    # CUSUM: S = 0, 0, 2.5 (> h = 2 at call 2) for the loud episode; never for the quiet one.
    assert [r["detector_stop_call"] for r in table] == [None, 2]
    # Frames after the first are cold replans, judged with the cold statistics: where cold
    # replans typically score 4, the loud episode is familiar; a model with no cold statistics
    # judges the first frame only.
    for cold in ({"cold": (4.0, 1.0)}, {}):
        other = episode.EpisodeTest(threshold=2.0, drift=0.5, kinds={"first": (1.0, 1.0), **cold})
        hook = episode_stop_call(other.wire())
        assert hook is not None and hook(loud, "close the drawer") is None
    assert episode_stop_call(None) is None and episode_stop_call({"kind": "cusum"}) is None
