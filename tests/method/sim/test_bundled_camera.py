"""The bundled camera model ``models/geco-metaworld-mt10-camera`` served by a real server:
two MT10 tasks at close to its card's rate, from the robot side as a user runs it —
``geco-robot``, which reads the model's observation spec from the served metadata, renders
the frame at each planning call and sends it as JPEG (the client's default quality) — and
through ``geco eval --server``, raw frames."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from server_harness import ServerFactory, ServerProcess

ROOT = Path(__file__).resolve().parents[3]
MODEL = "geco-metaworld-mt10-camera"
TASKS = "drawer-close,button-press-topdown"  # model card: success 1.00 on both
RENDERING = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    tmp = tmp_path_factory.mktemp("camera-server")
    shutil.copytree(ROOT / "models" / MODEL, tmp / "repo" / MODEL)
    (tmp / "servers").mkdir()
    factory = ServerFactory(tmp / "repo", tmp / "servers")
    try:
        yield factory()
    finally:
        factory.close()


@pytest.mark.rollout
def test_geco_robot_drives_the_camera_model_with_jpeg_frames(
    server: ServerProcess, tmp_path: Path
) -> None:
    report = tmp_path / "robot.json"
    command = [sys.executable, "-m", "geco_client.sim.robot", f"ws://127.0.0.1:{server.port}",
               "--task", TASKS, "--episodes", "3", "--image-encoding", "jpeg", "--quiet",
               "--json", str(report)]  # fmt: skip
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=240,
                         env=RENDERING)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "camera corner3 64x64, state 4-D" in run.stdout  # read off the served metadata
    summary = json.loads(report.read_text())
    assert set(summary["per_task"]) == {"drawer-close-v3", "button-press-topdown-v3"}
    for task in summary["per_task"].values():
        assert task["episodes"] == 3 and task["success"] >= 2 / 3  # card: 1.00
        assert 1 <= task["mean_nfe"] <= 10  # K_max 10
    # One frame per planning call: the calls are what a replanning robot makes (every 8 steps).
    for episode in summary["episodes_detail"]:
        assert len(episode["calls"]) == -(-episode["steps"] // 8)


@pytest.mark.rollout
def test_geco_eval_through_the_server_reaches_the_cards_rate(
    server: ServerProcess, tmp_path: Path
) -> None:
    out = tmp_path / "eval"
    command = [sys.executable, "-m", "geco.cli", "eval", "--server",
               f"ws://127.0.0.1:{server.port}", "--tasks", TASKS, "--episodes", "3",
               "--batch", "3", "--no-progress", "--out", str(out)]  # fmt: skip
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=240,
                         env=RENDERING)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads((out / "eval.json").read_text())
    assert set(summary["per_task"]) == {"drawer-close-v3", "button-press-topdown-v3"}
    for task in summary["per_task"].values():
        assert task["episodes"] == 3 and task["success"] >= 2 / 3  # card: 1.00
        assert 1 <= task["mean_nfe"] <= 10  # K_max 10
