"""What a served model sees of a Meta-World episode, read off its observation spec.

A state feature of width 39 is the full goal-observable state; width 4 (:data:`PROPRIO_DIM`)
is proprioception only, the state's first four entries: hand xyz and the gripper opening
(Meta-World's layout: hand 0–2, gripper 3, objects 4–17, the previous frame 18–35, goal
36–38). An image feature ``observation/images/<camera>`` is rendered from that camera at the
feature's size (:mod:`geco_client.sim.camera`), and only for the observations that are sent:
rendering is most of a control step's cost, so a loop renders at planning calls alone.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from geco_client.sim.camera import camera_of, offscreen, render
from geco_client.sim.envs import PROPRIO_DIM, STATE_DIM, STATE_KEY, observation

STATE_WIDTHS = (STATE_DIM, PROPRIO_DIM)


@dataclass(frozen=True)
class Views:
    """The observation builder of one model: its state width and its cameras."""

    state_dim: int = STATE_DIM
    cameras: tuple[tuple[str, str, int], ...] = ()  # (feature key, camera, size)

    @classmethod
    def of_spec(cls, spec: Sequence[Mapping[str, Any]]) -> Views:
        """From a model's ``observation_spec`` (its metadata: ``key``, ``kind``, ``shape``)."""
        state_dim = STATE_DIM
        cameras: list[tuple[str, str, int]] = []
        for feature in spec:
            key, kind, shape = feature["key"], feature["kind"], tuple(feature.get("shape", ()))
            if kind == "state":
                if key != STATE_KEY or len(shape) != 1 or shape[0] not in STATE_WIDTHS:
                    raise ValueError(
                        f"state feature {key!r} {list(shape)}: Meta-World gives {STATE_KEY!r} "
                        f"of width {' or '.join(map(str, STATE_WIDTHS))}"
                    )
                state_dim = int(shape[0])
            elif kind == "image":
                if len(shape) != 3 or shape[0] != shape[1] or shape[2] != 3:
                    raise ValueError(
                        f"image feature {key!r} {list(shape)}: square RGB frames only [S, S, 3]"
                    )
                cameras.append((key, camera_of(key), int(shape[0])))
        if cameras:
            offscreen()  # effective if mujoco is not imported yet (a fresh process)
        return cls(state_dim, tuple(cameras))

    @property
    def renders(self) -> bool:
        return bool(self.cameras)

    def frame(self, env: Any, camera: str, size: int) -> np.ndarray:
        """One camera's frame of ``env`` now (a subclass may alter it, e.g. a JPEG trip)."""
        return render(env, camera, size)

    def complete(self, env: Any, obs: dict[str, Any]) -> dict[str, Any]:
        """``obs`` (built from the full state) as the model reads it: the state cut to the
        model's width, and each camera's frame of ``env`` as it is now."""
        out = dict(obs)
        if self.state_dim != STATE_DIM and STATE_KEY in out:
            out[STATE_KEY] = np.ascontiguousarray(out[STATE_KEY][: self.state_dim])
        for key, camera, size in self.cameras:
            out[key] = self.frame(env, camera, size)
        return out

    def completer(self, env: Any) -> Callable[[dict[str, Any]], dict[str, Any]] | None:
        """What completes ``env``'s sent observations (None: nothing to add or cut)."""
        if self.state_dim == STATE_DIM and not self.cameras:
            return None
        return partial(self.complete, env)

    def observe(self, env: Any, state: np.ndarray, task: str) -> dict[str, Any]:
        """The observation of ``env`` (its true state ``state``), frames rendered now."""
        return self.complete(env, observation(state, task))
