"""LeRobot's stock ``RobotClient`` command, with the Meta-World robot plugin registered.

Run in a LeRobot side environment (``benchmarks/serving/lerobot_side.py``: 0.4.x in
``.venv-lerobot``, 0.3.x in ``.venv-lerobot03``); takes exactly the flags of that release's
``python -m lerobot.async_inference.robot_client`` (0.4.x) or ``python -m
lerobot.scripts.server.robot_client`` (0.3.x), e.g.::

    .venv-lerobot/bin/python tests/lerobot/run_robot_client.py \\
        --robot.type=metaworld --robot.task=drawer-close-v3 --robot.episodes=2 \\
        --server_address=127.0.0.1:8002 --policy_type=act \\
        --pretrained_name_or_path=geco-metaworld-mt10 --actions_per_chunk=8 \\
        --task="close the drawer" --fps=100

Each episode (``--robot.episodes``, layout seeds ``--robot.seed`` on) is one run of LeRobot's
own ``async_client``: a new ``RobotClient`` (its channel, ``Ready``, policy instructions, the
action receiver thread and the control loop). The robot ends it when the episode is over.

0.3.x has no robot plugins: its ``async_client`` accepts only ``SUPPORTED_ROBOTS`` (the SO-100
and SO-101 arms) and its ``make_robot_from_config`` only the built-in types, so here both
learn the ``metaworld`` type too (everything else of the client is LeRobot's as shipped).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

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


def client_modules() -> tuple[ModuleType, ModuleType]:
    """This release's ``(configs, robot_client)`` modules, the Meta-World robot known to it."""
    try:
        from lerobot.async_inference import configs, robot_client  # 0.4.x
    except ImportError:
        from lerobot.scripts.server import configs, robot_client  # 0.3.x

        _teach_metaworld(robot_client)
    return configs, robot_client


def _teach_metaworld(robot_client: ModuleType) -> None:
    from lerobot_robot_metaworld import MetaWorldRobot

    if "metaworld" not in robot_client.SUPPORTED_ROBOTS:
        robot_client.SUPPORTED_ROBOTS.append("metaworld")
    builtin = robot_client.make_robot_from_config

    def make_robot_from_config(config: Any) -> Any:
        return MetaWorldRobot(config) if config.type == "metaworld" else builtin(config)

    robot_client.make_robot_from_config = make_robot_from_config


def main() -> int:
    keep = _torchvision_without_c_ops()  # noqa: F841  (the library must stay alive)
    import draccus

    configs, robot_client = client_modules()
    from lerobot_robot_metaworld import EpisodeOver

    cfg = draccus.parse(config_class=configs.RobotClientConfig)
    for episode in range(cfg.robot.episodes):
        robot = dataclasses.replace(cfg.robot, seed=cfg.robot.seed + episode)
        try:
            robot_client.async_client(dataclasses.replace(cfg, robot=robot))
        except EpisodeOver as over:
            print(f"episode over: {over}", flush=True)
        else:
            print("the client stopped before its episode ended", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
