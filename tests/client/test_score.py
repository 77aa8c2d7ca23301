"""``geco-score`` on a recorded file matches posting the same file to ``/score`` directly.

The server computes a job's items in batches, whose make-up depends on how the job was cut
into requests and which were in flight together; an item's score is the same but for the
float32 rounding of its batch, so :func:`same` compares floats to that precision and every
other field (NFE, flags, counts, errors) exactly.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from integration.support import ServerProcess

from .support import API_KEY, MT10_MODEL, run_script

ITEMS = 300


def same(a: Any, b: Any) -> bool:
    """Equal, floats to float32 precision (the rounding of the batch an item was in)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return a == pytest.approx(b, rel=1e-5, abs=1e-6)
    return bool(a == b)


def recorded_episode(path: Path) -> Path:
    """ITEMS Meta-World-shaped observations (an .npz of arrays with leading dimension N),
    with one bad item (a state of the wrong width cannot be stacked, so it goes in .jsonl)."""
    rng = np.random.default_rng(0)
    states = rng.normal(scale=0.2, size=(ITEMS, 39)).astype(np.float32)
    prompts = np.array(["close the drawer", "slide the window open"] * (ITEMS // 2))
    np.savez(path, **{"observation/state": states, "prompt": prompts})
    return path


def as_jsonl(npz: Path, path: Path) -> Path:
    with np.load(npz) as data:
        lines = [
            json.dumps({"observation/state": s.tolist(), "prompt": str(p)})
            for s, p in zip(data["observation/state"], data["prompt"], strict=True)
        ]
    lines[7] = json.dumps({"observation/state": [0.0] * 5, "prompt": "close the drawer"})
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("fmt", ["npz", "jsonl"])
def test_matches_the_score_route(shared_server: ServerProcess, tmp_path: Path, fmt: str) -> None:
    recording = recorded_episode(tmp_path / "episode.npz")
    content_type = "application/x-npz"
    if fmt == "jsonl":
        recording = as_jsonl(recording, tmp_path / "episode.jsonl")
        content_type = "application/x-ndjson"
    output = tmp_path / ("results.csv" if fmt == "npz" else "results.jsonl")
    result = run_script(
        ["-m", "geco_client.score", str(recording), "--server", shared_server.base_url,
         "--output", str(output), "--seed", "11"],
        env={**os.environ, "GECO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == (1 if fmt == "jsonl" else 0), result.stderr
    assert f"{ITEMS}/{ITEMS}" in result.stderr  # the progress bar got to the end
    summary = json.loads(result.stdout)

    response = httpx.post(
        shared_server.url(f"/v1/models/{MT10_MODEL}/score?seed=11"),
        content=recording.read_bytes(),
        headers={"Content-Type": content_type, "Authorization": f"Api-Key {API_KEY}"},
        timeout=120,
    )
    lines = [json.loads(line) for line in response.text.splitlines()]
    direct, direct_summary = lines[:-1], lines[-1]["summary"]
    assert len(direct) == ITEMS and same(summary, direct_summary)
    assert summary["errors"] == (1 if fmt == "jsonl" else 0)

    if fmt == "npz":
        with output.open() as handle:
            rows = list(csv.DictReader(handle))
        assert [int(r["index"]) for r in rows] == list(range(ITEMS))
        for row, item in zip(rows, direct, strict=True):
            assert int(row["nfe"]) == item["nfe"]
            assert same(float(row["ood_score"]), item["ood_score"])
            assert row["ood"] == str(item["ood"]) and row["converged"] == str(item["converged"])
    else:
        items = [json.loads(line) for line in output.read_text().splitlines()]
        assert same(items, direct)
        assert items[7]["error"]["code"] == "INVALID_ARGUMENT"


def test_bad_input_is_named(shared_server: ServerProcess, tmp_path: Path) -> None:
    bad = tmp_path / "episode.txt"
    bad.write_text("nothing")
    result = run_script(["-m", "geco_client.score", str(bad), "--server", shared_server.base_url])
    assert result.returncode == 2 and "unknown format" in result.stderr
    garbage = tmp_path / "episode.npz"
    garbage.write_bytes(b"not a zip")
    result = run_script(
        ["-m", "geco_client.score", str(garbage), "--server", shared_server.base_url],
        env={**os.environ, "GECO_API_KEY": API_KEY},
    )
    assert result.returncode == 2 and ".npz" in result.stderr and "Traceback" not in result.stderr
