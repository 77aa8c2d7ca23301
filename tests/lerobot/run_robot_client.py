"""LeRobot's stock ``RobotClient`` command, with the Meta-World robot plugin registered.

Run in the LeRobot side environment (``make lerobot-async-venv``); takes exactly the flags of
``python -m lerobot.async_inference.robot_client``, e.g.::

    .venv-lerobot/bin/python tests/lerobot/run_robot_client.py \\
        --robot.type=metaworld --robot.task=drawer-close-v3 --robot.episodes=2 \\
        --server_address=127.0.0.1:8002 --policy_type=act \\
        --pretrained_name_or_path=geco-metaworld-mt10 --actions_per_chunk=8 \\
        --task="close the drawer" --fps=100

Each episode (``--robot.episodes``, layout seeds ``--robot.seed`` on) is one run of LeRobot's
own ``async_client``: a new ``RobotClient`` (its channel, ``Ready``, policy instructions, the
action receiver thread and the control loop). The robot ends it when the episode is over.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parents[1] / "client")]


def _torchvision_without_c_ops() -> object:
    """PyPI's torchvision is a CUDA build whose C ops do not load on the CPU torch; declaring
    the two schemas it registers fakes for lets it import (LeRobot never calls them)."""
    import torch

    lib = torch.library.Library("torchvision", "DEF")
    for op in ("nms", "qnms"):
        lib.define(f"{op}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    return lib


def main() -> int:
    keep = _torchvision_without_c_ops()  # noqa: F841  (the library must stay alive)
    import draccus
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import async_client
    from lerobot_robot_metaworld import EpisodeOver

    cfg = draccus.parse(config_class=RobotClientConfig)
    for episode in range(cfg.robot.episodes):
        robot = dataclasses.replace(cfg.robot, seed=cfg.robot.seed + episode)
        try:
            async_client(dataclasses.replace(cfg, robot=robot))
        except EpisodeOver as over:
            print(f"episode over: {over}", flush=True)
        else:
            print("the client stopped before its episode ended", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
