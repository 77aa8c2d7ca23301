"""The robot's ``lerobot_features`` mapped onto a served model's observation spec.

- State: the model's state feature (``[N]`` float32) is ``observation.state``, whose ``names``
  (the robot's ``<motor>.pos`` keys, in feature order) must number N; each observation's
  values are read by those names, in that order.
- Cameras: the model's ``observation/images/<cam>`` ``[H, W, 3]`` uint8 is the robot's
  ``observation.images.<cam>`` (after the client's ``rename_map``), of exactly that shape
  (the server does not resize; the robot's camera is configured to the model's size). A robot
  camera the model does not use is ignored.
- Prompt: the observation's ``task``.
- Actions: the model's action dimensions in its own order (a joint-space model's order is its
  state names'), unless the operator gives a permutation (``--lerobot-action-order``).

A mismatch is an ``InvalidRequest`` that names both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geco_server.lerobot.decode import PolicySetup, RobotObservation
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.metadata import FeatureSpec

STATE = "observation.state"
IMAGES = "observation.images."
IMAGE_PREFIX = "observation/images/"
TASK = "task"


@dataclass(frozen=True)
class Camera:
    raw_key: str  # the key of the robot's observation (its camera's name)
    model_key: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class FeatureMap:
    state_key: str | None
    state_names: tuple[str, ...]
    cameras: tuple[Camera, ...]
    prompt_key: str | None
    action_order: tuple[int, ...] | None  # None: the model's own

    def state(self, obs: RobotObservation) -> np.ndarray:
        """The state vector, float32 in feature order (also what the similarity filter reads)."""
        values = []
        for name in self.state_names:
            value = obs.values.get(name)
            if not isinstance(value, float):
                raise InvalidRequest(
                    f"the observation's {name!r} must be a number (a state name of "
                    "observation.state)",
                    key=name,
                )
            values.append(value)
        return np.asarray(values, dtype=np.float32)

    def observation(self, obs: RobotObservation, state: np.ndarray) -> dict[str, Any]:
        """The model's observation dict of ``obs``."""
        out: dict[str, Any] = {}
        if self.state_key is not None:
            out[self.state_key] = state
        for camera in self.cameras:
            frame = obs.values.get(camera.raw_key)
            if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
                raise InvalidRequest(
                    f"camera {camera.raw_key!r} must be a uint8 array {list(camera.shape)}",
                    key=camera.raw_key,
                )
            if frame.shape != camera.shape:
                raise InvalidRequest(
                    f"camera {camera.raw_key!r} sent {list(frame.shape)}, the model takes "
                    f"{list(camera.shape)}",
                    key=camera.raw_key,
                )
            out[camera.model_key] = frame
        if self.prompt_key is not None:
            task = obs.values.get(TASK)
            if not isinstance(task, str):
                raise InvalidRequest("the observation has no 'task' (the prompt)", key=TASK)
            out[self.prompt_key] = task
        return out

    def actions(self, chunk: np.ndarray) -> np.ndarray:
        """The model's actions ``[n, D]`` in the order the robot executes them."""
        return chunk if self.action_order is None else chunk[:, self.action_order]


def parse_action_order(text: str | None, dim: int) -> tuple[int, ...] | None:
    """``--lerobot-action-order`` ("3,0,1,2"): a permutation of the model's ``dim`` actions."""
    if not text:
        return None
    try:
        order = tuple(int(item) for item in text.split(","))
    except ValueError:
        raise ValueError(
            f"--lerobot-action-order must be comma-separated indices, got {text!r}"
        ) from None
    if sorted(order) != list(range(dim)):
        raise ValueError(
            f"--lerobot-action-order must be a permutation of 0..{dim - 1}, got {text!r}"
        )
    return order


def feature_map(
    setup: PolicySetup,
    model: str,
    spec: Sequence[FeatureSpec],
    action_order: Sequence[int] | None = None,
) -> FeatureMap:
    """Map the robot's features onto model ``model``'s observation ``spec`` (its metadata's),
    or raise ``InvalidRequest`` saying how they differ."""
    renamed = {setup.rename_map.get(k, k): (k, f) for k, f in setup.features.items()}
    state_key, prompt_key = None, None
    names: tuple[str, ...] = ()
    cameras: list[Camera] = []
    for feature_spec in spec:
        if feature_spec.kind == "state":
            state_key = feature_spec.key
            found = renamed.get(STATE)
            width = feature_spec.shape[0] if feature_spec.shape else 0
            if found is None or found[1].names is None:
                raise InvalidRequest(
                    f"model {model!r} takes a state of {width} values: the robot has no "
                    f"{STATE} feature with names",
                    key=STATE,
                )
            names = found[1].names
            if len(names) != width:
                raise InvalidRequest(
                    f"model {model!r} takes a state of {width} values; the robot's {STATE} "
                    f"has {len(names)} ({', '.join(names[:8])}{'…' if len(names) > 8 else ''})",
                    key=STATE,
                )
        elif feature_spec.kind == "image":
            camera = feature_spec.key.removeprefix(IMAGE_PREFIX)
            wanted = IMAGES + camera
            found = renamed.get(wanted)
            if found is None:
                have = sorted(k for k in renamed if k.startswith(IMAGES))
                raise InvalidRequest(
                    f"model {model!r} takes camera {camera!r} ({wanted}); the robot has "
                    f"{have or 'no cameras'} (rename one with rename_map)",
                    key=wanted,
                )
            client_key, feature = found
            if tuple(feature.shape) != tuple(feature_spec.shape):
                raise InvalidRequest(
                    f"camera {camera!r} is {list(feature.shape)}, model {model!r} takes "
                    f"{list(feature_spec.shape)} (set the camera's height and width to match)",
                    key=wanted,
                )
            cameras.append(
                Camera(client_key.removeprefix(IMAGES), feature_spec.key, tuple(feature_spec.shape))
            )
        elif feature_spec.kind == "prompt":
            prompt_key = feature_spec.key
    order = tuple(action_order) if action_order is not None else None
    return FeatureMap(state_key, names, tuple(cameras), prompt_key, order)
