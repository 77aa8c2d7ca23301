"""LeRobot's own ``RobotClient`` drives a Meta-World robot against a real ``geco-serve``: whole
episodes through its control loop, with a camera, errors as its user sees them, for both
release lines (0.4.4 and 0.3.3, each in its side environment), and four 0.4.4 robots at once.
Each line's tests skip, saying which ``make`` target builds its environment, without it."""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path

import grpc
import numpy as np
import pytest
from served import LeRobotServer
from wire import Robot

from benchmarks.serving import lerobot_side
from benchmarks.serving.lerobot_side import Side
from geco_client.proto.lerobot import services_pb2
from geco_server.lerobot.replies import timed_actions

pytestmark = [pytest.mark.slow, pytest.mark.rollout, pytest.mark.timeout(600)]

#: Tasks the bundled model solves on every evaluation layout of its card.
TASKS = ("drawer-close-v3", "button-press-topdown-v3", "window-open-v3", "door-open-v3")


def batched_steps(server: LeRobotServer) -> float:
    """Scheduler steps so far that computed more than one row."""
    process = server.process
    model = "geco-metaworld-mt10"
    total = process.metric("geco_batch_size_count", default=0.0, model=model)
    return total - process.metric("geco_batch_size_bucket", default=0.0, model=model, le="1.0")


def test_the_reply_is_read_by_lerobots_own_classes(side: Side, tmp_path: Path) -> None:
    reply = tmp_path / "reply.pkl"
    reply.write_bytes(
        timed_actions(
            side.helpers,
            np.arange(8, dtype=np.float32).reshape(2, 4),
            [3, 4],
            [1.0, 1.5],
        )
    )
    check = f"""
import pickle, sys, torch
sys.path.insert(0, {str(lerobot_side.RUNNER.parent)!r})
from run_robot_client import _torchvision_without_c_ops
keep = _torchvision_without_c_ops()
from {side.helpers} import TimedAction
chunk = pickle.loads(open({str(reply)!r}, "rb").read())
assert all(type(a) is TimedAction for a in chunk), chunk
assert [a.get_timestep() for a in chunk] == [3, 4]
action = chunk[1].get_action()
assert action.dtype == torch.float32 and action.device.type == "cpu" and action.shape == (4,)
assert action[2].item() == 6.0
print("ok")
"""
    out = subprocess.run(
        [str(side.python), "-c", check], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_an_episode_through_the_stock_control_loop(
    side: Side, lerobot_server: LeRobotServer, tmp_path: Path
) -> None:
    run = lerobot_side.run(side, lerobot_server.target, tmp_path, "drawer-close-v3")
    assert run.returncode == 0, run.log[-4000:]
    assert len(run.episodes) == 1 and run.episodes[0]["success"], run.episodes
    nfe = lerobot_server.process.metric("geco_nfe_count", model="geco-metaworld-mt10", start="warm")
    assert nfe > 0, "replans were warm-started from the unexecuted rest"


def test_a_camera_robot_for_the_camera_model(
    side: Side, lerobot_server: LeRobotServer, tmp_path: Path
) -> None:
    run = lerobot_side.run(
        side,
        lerobot_server.target,
        tmp_path,
        "drawer-close-v3",
        model="geco-metaworld-mt10-camera",
        state_dim=4,
        camera="corner3",
    )
    assert run.returncode == 0, run.log[-4000:]
    assert len(run.episodes) == 1 and run.episodes[0]["success"], run.episodes


def test_four_robots_at_once_while_another_keeps_calling_ready(
    side_04: Side, lerobot_server: LeRobotServer, tmp_path: Path
) -> None:
    before = batched_steps(lerobot_server)
    stop = threading.Event()
    readies = [0]
    errors: list[str] = []  # a refused or late Ready is reported, and the robot goes on

    def keep_calling_ready() -> None:
        other = Robot(lerobot_server.target)
        try:
            while not stop.wait(0.02):
                try:
                    other.stub.Ready(services_pb2.Empty(), timeout=30)
                except grpc.RpcError as exc:
                    errors.append(f"{exc.code()}: {exc.details()}")
                    continue
                readies[0] += 1
        finally:
            other.close()

    spammer = threading.Thread(target=keep_calling_ready, daemon=True)
    spammer.start()
    try:
        processes = [
            (
                tmp_path / task,
                lerobot_side.start(side_04, lerobot_server.target, tmp_path / task, task),
            )
            for task in TASKS
        ]
        runs = {path.name: lerobot_side.finish(p, path, timeout_s=480) for path, p in processes}
    finally:
        stop.set()
        spammer.join(timeout=30)
    for task, run in runs.items():
        assert run.returncode == 0, (task, run.log[-3000:])
        assert run.episodes and run.episodes[0]["task"] == task, (task, run.episodes)
        assert run.episodes[0]["success"], (task, run.episodes, "its own actions, undisturbed")
    assert readies[0] > 10, f"another robot called Ready throughout; its errors: {errors[:3]}"
    assert batched_steps(lerobot_server) > before, "some scheduler steps computed several robots"


def test_an_unknown_model_stops_the_client_at_start(
    side: Side, lerobot_server: LeRobotServer, tmp_path: Path
) -> None:
    run = lerobot_side.run(
        side,
        lerobot_server.target,
        tmp_path,
        "drawer-close-v3",
        model="lerobot/act_so100_test",
        timeout_s=240,
    )
    assert run.returncode == 1 and not run.episodes
    assert "Failed to connect to policy server" in run.log
    assert "never downloaded" in run.log and "NOT_FOUND" in run.log
