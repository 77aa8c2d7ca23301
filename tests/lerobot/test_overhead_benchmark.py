"""``benchmarks/serving/lerobot_overhead.py`` end to end on a few calls: its paths side by side
and their differences, here (LeRobot's classes as ``lerobot_peer`` writes them) and through a
side environment's own classes and stock ``RobotClient`` (skipped without it)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from served import ROOT

from benchmarks.serving.lerobot_side import Side

pytestmark = [pytest.mark.slow, pytest.mark.bench_smoke, pytest.mark.timeout(300)]


def _run(tmp_path: Path, *flags: str) -> dict[str, object]:
    out = tmp_path / "overhead.json"
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.serving.lerobot_overhead", "--requests", "6",
         "--block", "3", "--warmup", "2", "--json", str(out), *flags],
        cwd=ROOT, capture_output=True, text=True, timeout=270,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "added by serving LeRobot's protocol at p50" in done.stdout
    figures: dict[str, object] = json.loads(out.read_text())
    return figures


def test_geco_v1_and_the_protocol_side_by_side(tmp_path: Path) -> None:
    figures = _run(tmp_path, "--in-process")
    assert set(figures["paths"]) == {"geco_v1", "protocol"}  # type: ignore[arg-type]
    assert "protocol-geco_v1" in figures["differences"]  # type: ignore[operator]
    assert all(ms > 0 for ms in figures["server_ms_per_call"].values())  # type: ignore[attr-defined]


def test_the_stock_client_beside_them(side: Side, tmp_path: Path) -> None:
    figures = _run(tmp_path, "--lerobot", side.line)
    assert set(figures["paths"]) == {"geco_v1", "protocol", "stock"}  # type: ignore[arg-type]
    assert figures["lerobot"] == side.release
    assert {"protocol-geco_v1", "stock-protocol"} <= set(figures["differences"])  # type: ignore[arg-type]
