"""The bundled camera model ``models/geco-metaworld-mt10-camera`` served by a real server:
two MT10 tasks at close to its card's rate, the robot side (``geco eval --server``, through
``geco_client``) rendering a frame and sending it at each planning call."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from server_harness import ServerFactory

ROOT = Path(__file__).resolve().parents[3]
MODEL = "geco-metaworld-mt10-camera"
TASKS = "drawer-close,button-press-topdown"  # model card: success 1.00 on both (30 episodes)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_bundled_camera_model_succeeds_through_the_server(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    shutil.copytree(ROOT / "models" / MODEL, repo / MODEL)
    (tmp_path / "servers").mkdir()
    factory = ServerFactory(repo, tmp_path / "servers")
    try:
        server = factory()
        out = tmp_path / "eval"
        command = [sys.executable, "-m", "geco.cli", "eval", "--server",
                   f"ws://127.0.0.1:{server.port}", "--tasks", TASKS, "--episodes", "3",
                   "--batch", "3", "--no-progress", "--out", str(out)]  # fmt: skip
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=240,
                             env=env)  # fmt: skip
    finally:
        factory.close()
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads((out / "eval.json").read_text())
    assert set(summary["per_task"]) == {"drawer-close-v3", "button-press-topdown-v3"}
    for task in summary["per_task"].values():
        assert task["episodes"] == 3 and task["success"] >= 2 / 3  # card: 1.00
        assert 1 <= task["mean_nfe"] <= 10  # K_max 10
