"""``geco-robot`` and ``geco eval --server``: Meta-World episodes in MuJoCo against the server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from integration.support import ServerProcess

from .support import API_KEY, run_script, urls

TASKS = "drawer-close,button-press-topdown"  # model card: success 1.0 on both (50 episodes)


def robot(*args: str, timeout_s: float = 180.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "GECO_API_KEY": API_KEY}
    return run_script(["-m", "geco_client.sim.robot", *args], timeout_s, env=env)


@pytest.mark.parametrize("transport", ["ws", "grpc"])
@pytest.mark.rollout
def test_episodes_of_two_mt10_tasks(
    shared_server: ServerProcess, transport: str, tmp_path: Path
) -> None:
    out = tmp_path / "robot.json"
    result = robot(urls(shared_server)[transport], "--task", TASKS, "--episodes", "3",
                   "--json", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "nfe" in result.stdout and " ms " in result.stdout  # live per-call lines
    report = json.loads(out.read_text())
    assert set(report["per_task"]) == {"drawer-close-v3", "button-press-topdown-v3"}
    for task in report["per_task"].values():
        assert task["episodes"] == 3 and task["success"] >= 2 / 3  # card: 1.0
        assert 1 <= task["mean_nfe"] <= 10  # K_max 10
    for episode in report["episodes_detail"]:
        calls = episode["calls"]
        assert [c["step"] for c in calls] == list(range(0, 8 * len(calls), 8))
        assert len(calls) == -(-episode["steps"] // 8)


@pytest.mark.parametrize(
    ("transport", "flags"),
    [("ws", ["--warm-start"]), ("grpc", ["--real-time", "--latency-ms", "20"])],
)
@pytest.mark.rollout
def test_warm_start_and_real_time_modes_succeed(
    shared_server: ServerProcess, transport: str, flags: list[str], tmp_path: Path
) -> None:
    out = tmp_path / "robot.json"
    result = robot(urls(shared_server)[transport], "--task", TASKS, "--episodes", "3",
                   "--json", str(out), "--quiet", *flags)  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    for task in report["per_task"].values():
        assert task["episodes"] == 3 and task["success"] >= 2 / 3  # card: 1.0 (warm too)
    calls = [c for episode in report["episodes_detail"] for c in episode["calls"]]
    first = {episode["calls"][0]["step"] for episode in report["episodes_detail"]}
    assert first == {0}
    later = [c for episode in report["episodes_detail"] for c in episode["calls"][1:]]
    assert later and all(c["warm_started"] for c in later)  # every replanning call is warm
    if "--real-time" in flags:
        # 20 ms of extra latency at 80 Hz control is about two control steps per call.
        assert max(c["inference_delay"] for c in calls) >= 1


@pytest.mark.rollout
def test_watchdog_stops_an_out_of_distribution_task(
    shared_server: ServerProcess, tmp_path: Path
) -> None:
    """By default ``--stop-on-ood`` runs the model's calibrated episode test: it fires at the
    call where the CUSUM over the episode's served scores first exceeds h, recomputed here
    from the calls' scores and the metadata's parameters."""
    from geco_client import connect
    from geco_client.episode import Call, EpisodeTest, call_kind, first_alarm
    from geco_client.sim.envs import PROMPTS

    url = urls(shared_server)["ws"]
    with connect(url, API_KEY) as policy:
        test = EpisodeTest.from_wire(policy.get_server_metadata()["ood"]["episode"])
    out = tmp_path / "ood.json"
    result = robot(url, "--task", "hammer,dial-turn", "--episodes", "2", "--warm-start",
                   "--stop-on-ood", "--json", str(out), "--quiet")  # fmt: skip
    assert result.returncode == 0, result.stderr
    for episode in json.loads(out.read_text())["episodes_detail"]:
        stop, calls = episode["ood_stop"], episode["calls"]
        assert stop is not None and stop["mode"] == "episode", episode["task"]
        kinds = [
            call_kind(j == 0, c["warm_started"], inference_delay=c["inference_delay"])
            for j, c in enumerate(calls)
        ]
        seen = [
            Call(c["ood_score"], k, PROMPTS[episode["task"]])
            for c, k in zip(calls, kinds, strict=True)
        ]
        assert first_alarm(seen, test) == stop["call"] == len(calls) - 1
        assert stop["statistic"] > test.threshold and stop["threshold"] is None
        assert stop["step"] == calls[-1]["step"] == episode["steps"]  # stopped before executing
        assert not episode["success"]


@pytest.mark.rollout
def test_the_episode_test_leaves_in_distribution_episodes_running(
    shared_server: ServerProcess, tmp_path: Path
) -> None:
    # Budget 5 % of ID episodes: over 6 episodes at most one stop (0.3 expected, + 1 tolerance).
    out = tmp_path / "id.json"
    result = robot(urls(shared_server)["grpc"], "--task", TASKS, "--episodes", "3",
                   "--warm-start", "--stop-on-ood", "--json", str(out), "--quiet")  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert sum(t["ood_stops"] for t in report["per_task"].values()) <= 1
    assert report["success"] >= 2 / 3


@pytest.mark.rollout
def test_client_threshold_replaces_the_server_flag(
    shared_server: ServerProcess, tmp_path: Path
) -> None:
    out = tmp_path / "threshold.json"
    result = robot(urls(shared_server)["http"], "--task", "hammer", "--episodes", "1",
                   "--episode-steps", "24", "--stop-on-ood", "--ood-threshold", "1e9",
                   "--json", str(out), "--quiet")  # fmt: skip
    assert result.returncode == 0, result.stderr
    episode = json.loads(out.read_text())["episodes_detail"][0]
    assert episode["ood_stop"] is None and episode["steps"] == 24
    result = robot(
        urls(shared_server)["http"],
        "--task",
        "drawer-close",
        "--episodes",
        "1",
        "--stop-on-ood",
        "--ood-threshold=-1e9",  # any score (a contrast score may be negative) is above it
        "--json",
        str(out),
        "--quiet",
    )
    episode = json.loads(out.read_text())["episodes_detail"][0]
    stop = episode["ood_stop"]
    assert stop["call"] == 0 and stop["threshold"] == -1e9 and stop["mode"] == "call"
    assert episode["steps"] == 0 and stop["step"] == 0


def test_errors_are_reported_without_a_traceback(shared_server: ServerProcess) -> None:
    result = run_script(
        ["-m", "geco_client.sim.robot", urls(shared_server)["ws"], "--episodes", "1"],
        env={k: v for k, v in os.environ.items() if k != "GECO_API_KEY"},
    )
    assert result.returncode == 2 and "missing API key" in result.stderr
    assert "Traceback" not in result.stderr
    result = robot(urls(shared_server)["ws"], "--task", "no-such-task")
    assert result.returncode == 2 and "unknown task" in result.stderr


def _offscreen_rendering() -> str | None:
    """Why MuJoCo cannot render offscreen here (None when it can)."""
    probe = (
        "import os; os.environ.setdefault('MUJOCO_GL', 'egl'); import mujoco; "
        'm = mujoco.MjModel.from_xml_string(\'<mujoco><worldbody><geom size=".1"/>'
        "</worldbody></mujoco>'); r = mujoco.Renderer(m, 32, 32); r.render(); r.close()"
    )
    try:
        done = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "the offscreen rendering probe timed out"
    if done.returncode:
        return "MuJoCo offscreen rendering (EGL) is not available: " + done.stderr.decode()[-300:]
    return None


@pytest.mark.rollout
def test_render_writes_a_gif_with_captions(shared_server: ServerProcess, tmp_path: Path) -> None:
    why = _offscreen_rendering()
    if why:
        pytest.skip(why)
    from PIL import Image

    video = tmp_path / "rollout.gif"
    result = robot(urls(shared_server)["ws"], "--task", "drawer-close", "--episodes", "1",
                   "--episode-steps", "10", "--render", str(video), "--size", "96x72",
                   "--render-every", "2", "--quiet")  # fmt: skip
    assert result.returncode == 0, result.stderr
    with Image.open(video) as gif:
        assert gif.size == (96, 72) and gif.n_frames == 5
        gif.seek(2)
        frame = gif.convert("RGB")
    assert frame.getpixel((1, 1)) == (0, 0, 0)  # the caption band
    scene = np.asarray(frame)[40:].reshape(-1, 3)
    assert len(np.unique(scene, axis=0)) > 10  # a rendered scene, not a blank frame


@pytest.mark.rollout
def test_geco_eval_runs_through_the_client(shared_server: ServerProcess) -> None:
    env = {**os.environ, "GECO_API_KEY": API_KEY}
    # --batch 1: one episode at a time, as the shared server queues a single request.
    command = [
        "-m",
        "geco.cli",
        "eval",
        "--server",
        urls(shared_server)["grpc"],
        "--tasks",
        "drawer-close",
        "--episodes",
        "2",
        "--batch",
        "1",
        "--no-progress",
    ]
    result = run_script(command, env=env)
    assert result.returncode == 0, result.stderr
    assert "| drawer-close-v3 | 1.00 |" in result.stdout
