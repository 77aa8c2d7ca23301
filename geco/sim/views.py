"""What a checkpoint sees of a Meta-World episode, read off its observation features.

A state feature of width 39 is the full goal-observable state; width 4 (:data:`PROPRIO_DIM`)
is proprioception only, the state's first four entries: hand xyz and the gripper opening
(Meta-World's layout: hand 0–2, gripper 3, objects 4–17, the previous frame 18–35, goal
36–38). An image feature ``observation/images/<camera>`` is rendered from that camera at the
feature's size (``geco.sim.camera``), optionally through a JPEG round trip, only when a
planning call asks for it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geco.config import ObservationFeature
from geco.sim.camera import camera_of, jpeg_roundtrip, offscreen, render
from geco.sim.envs import PROPRIO_DIM, STATE_DIM, STATE_KEY
from geco.sim.shifts import observe

STATE_WIDTHS = (STATE_DIM, PROPRIO_DIM)


@dataclass(frozen=True)
class Views:
    """The observation builder of one checkpoint: its state width and its cameras."""

    state_dim: int = STATE_DIM
    cameras: tuple[tuple[str, str, int], ...] = ()  # (feature key, camera, size)
    jpeg_quality: int | None = None  # encode + decode each frame before the policy sees it
    jpeg_subsampling: str = "4:2:0"  # its chroma subsampling (geco.sim.camera.SUBSAMPLING)

    @classmethod
    def of(
        cls, features: Sequence[Any], jpeg_quality: int | None = None, subsampling: str = "4:2:0"
    ) -> Views:
        """From a checkpoint's observation features (``ObservationFeature`` or its dict)."""
        feats = [
            f if isinstance(f, ObservationFeature) else ObservationFeature.model_validate(f)
            for f in features
        ]
        state_dim = STATE_DIM
        cameras: list[tuple[str, str, int]] = []
        for f in feats:
            if f.kind == "state":
                if f.key != STATE_KEY or f.shape[0] not in STATE_WIDTHS:
                    raise ValueError(
                        f"state feature {f.key!r} {list(f.shape)}: Meta-World gives "
                        f"{STATE_KEY!r} of width {' or '.join(map(str, STATE_WIDTHS))}"
                    )
                state_dim = f.shape[0]
            elif f.kind == "image":
                if f.shape[0] != f.shape[1]:
                    raise ValueError(f"image feature {f.key!r}: square frames only, {f.shape}")
                cameras.append((f.key, camera_of(f.key), f.shape[0]))
        if cameras:
            offscreen()  # effective if mujoco is not imported yet (a fresh process)
        return cls(state_dim, tuple(cameras), jpeg_quality, subsampling)

    @property
    def renders(self) -> bool:
        return bool(self.cameras)

    def observe(self, env: Any, state: np.ndarray, task: str, shift: str) -> dict[str, Any]:
        """The observation of ``env`` (its true state ``state``) under ``shift``."""
        obs = observe(state, task, shift)
        if self.state_dim != STATE_DIM:
            obs[STATE_KEY] = np.ascontiguousarray(obs[STATE_KEY][: self.state_dim])
        for key, camera, size in self.cameras:
            frame = render(env, camera, size)
            if self.jpeg_quality is not None:
                frame = jpeg_roundtrip(frame, self.jpeg_quality, self.jpeg_subsampling)
            obs[key] = frame
        return obs
