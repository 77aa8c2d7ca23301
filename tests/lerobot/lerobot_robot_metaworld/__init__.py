"""A LeRobot ``Robot`` around a Meta-World MuJoCo task: the robot a stock ``RobotClient`` drives.

Runs in the LeRobot side environment (``make lerobot-async-venv``), where importing this package
registers the robot type ``metaworld`` with LeRobot's ``RobotConfig`` (as a third-party plugin
``lerobot_robot_*`` does). Its observation is LeRobot-style: one ``<name>.pos`` float per state
entry (39 for the full goal-observable state, or 4: hand xyz and gripper), plus one camera
frame ``[S, S, 3]`` uint8 when ``camera`` is set; its action is ``x.pos, y.pos, z.pos,
gripper.pos`` (Meta-World's end-effector deltas and gripper effort, clipped to [-1, 1]).

An episode is one layout seed (``geco_client.sim.envs.TaskEnv``, the env ``geco-robot`` uses):
it ends at success or after ``episode_steps`` actions. Its outcome is appended to
``result_file`` as a JSON line, then ``send_action`` raises :class:`EpisodeOver`, which ends
the stock control loop (as an operator's Ctrl-C would).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

from geco_client.sim.camera import offscreen, release, render
from geco_client.sim.envs import EVAL_SEED_BASE, TaskEnv

#: The names of Meta-World's 39 state entries (hand, gripper, two objects' position and
#: quaternion, the previous frame of those 18, the goal).
_OBJECTS = [f"obj{o}_{a}" for o in (1, 2) for a in ("x", "y", "z", "qw", "qx", "qy", "qz")]
STATE_NAMES = (
    "hand_x", "hand_y", "hand_z", "gripper", *_OBJECTS,
    *(f"prev_{n}" for n in ("hand_x", "hand_y", "hand_z", "gripper", *_OBJECTS)),
    "goal_x", "goal_y", "goal_z",
)  # fmt: skip
ACTION_NAMES = ("x", "y", "z", "gripper")


class EpisodeOver(Exception):
    """The episode ended (success or its step limit); its outcome is in ``result_file``."""


@RobotConfig.register_subclass("metaworld")
@dataclass(kw_only=True)
class MetaWorldRobotConfig(RobotConfig):
    task: str = "drawer-close-v3"
    seed: int = EVAL_SEED_BASE  # the first episode's layout seed
    episodes: int = 1  # run_robot_client.py runs this many, seeds seed, seed + 1, …
    episode_steps: int = 200
    state_dim: int = 39  # 39, or 4 (proprioception only)
    camera: str = ""  # a Meta-World camera (corner3 …) or none
    image_size: int = 64
    result_file: str = ""


class MetaWorldRobot(Robot):
    config_class = MetaWorldRobotConfig
    name = "metaworld"

    def __init__(self, config: MetaWorldRobotConfig) -> None:
        super().__init__(config)
        if config.state_dim not in (4, 39):
            raise ValueError(f"state_dim must be 39 or 4, got {config.state_dim}")
        self.config = config
        self.env: TaskEnv | None = None
        self.state: np.ndarray | None = None
        self.steps = 0
        if config.camera:
            offscreen()

    @property
    def observation_features(self) -> dict[str, Any]:
        features: dict[str, Any] = {
            f"{name}.pos": float for name in STATE_NAMES[: self.config.state_dim]
        }
        if self.config.camera:
            size = self.config.image_size
            features[self.config.camera] = (size, size, 3)
        return features

    @property
    def action_features(self) -> dict[str, type]:
        return {f"{name}.pos": float for name in ACTION_NAMES}

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    def connect(self, calibrate: bool = True) -> None:
        self.env = TaskEnv(self.config.task)
        self.state = self.env.reset(self.config.seed)
        self.steps = 0

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        return None

    def configure(self) -> None:
        return None

    def get_observation(self) -> dict[str, Any]:
        assert self.env is not None and self.state is not None
        names = STATE_NAMES[: self.config.state_dim]
        obs: dict[str, Any] = {
            f"{n}.pos": float(v) for n, v in zip(names, self.state, strict=False)
        }
        if self.config.camera:
            obs[self.config.camera] = render(self.env, self.config.camera, self.config.image_size)
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        assert self.env is not None
        vector = np.array([action[f"{n}.pos"] for n in ACTION_NAMES], dtype=np.float32)
        self.state, success = self.env.step(vector)
        self.steps += 1
        if success or self.steps >= self.config.episode_steps:
            self._record(success)
            raise EpisodeOver(f"{self.config.task} seed {self.config.seed}: success={success}")
        return action

    def _record(self, success: bool) -> None:
        if not self.config.result_file:
            return
        line = {
            "task": self.config.task,
            "seed": self.config.seed,
            "success": bool(success),
            "steps": self.steps,
        }
        with Path(self.config.result_file).open("a") as out:
            out.write(json.dumps(line) + "\n")

    def disconnect(self) -> None:
        if self.env is not None:
            release(self.env)
            self.env.close()
            self.env = None
