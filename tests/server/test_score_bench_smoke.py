"""``benchmarks/serving/score_floor.py`` and ``live_under_scoring.py`` end to end, ``--quick``:
each runs against a real server and writes its figures. Nothing about speed is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 240


def _run(module: str, out: Path) -> dict:
    done = subprocess.run(
        [sys.executable, "-m", f"benchmarks.serving.{module}", "--quick", "--out", str(out)],
        capture_output=True, text=True, timeout=TIMEOUT_S, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.timeout(TIMEOUT_S + 60)
@pytest.mark.bench_smoke
def test_score_floor_quick(tmp_path: Path) -> None:
    result = _run("score_floor", tmp_path / "score_floor.json")
    assert set(result["frames_per_s"]) == {"floor", "jsonl", "parquet"}
    assert all(rate > 0 for rate in result["frames_per_s"].values())
    assert result["same_nfe_as_floor"] == {"jsonl": 1.0, "parquet": 1.0}


@pytest.mark.slow
@pytest.mark.timeout(TIMEOUT_S + 60)
@pytest.mark.bench_smoke
def test_live_under_scoring_quick(tmp_path: Path) -> None:
    result = _run("live_under_scoring", tmp_path / "live.json")
    assert result["robot_alone"]["n"] > 0 and result["robot_while_scoring"]["n"] > 0
    assert result["steps_while_scoring"]["batch"] > 0
    assert result["rows_per_step_while_scoring"]["batch"] <= 16  # --score-live-rows
