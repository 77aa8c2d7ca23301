"""Which LeRobot keys become which observation keys.

The default mapping:

- ``observation.state`` → the state feature ``observation/state``;
- every camera ``observation.images.<cam>`` (``video`` or ``image``) → the image feature
  ``observation/images/<cam>``, ``[H, W, 3]`` uint8;
- ``action`` → the actions;
- each frame's task text (``task_index`` into the tasks table) → the ``prompt`` feature.

An observation key is the LeRobot key with ``.`` read as ``/`` unless ``rename`` says otherwise.
``KeyMapping`` changes any of it: other or more state keys, a subset of the cameras (by key or by
the short name after ``observation.images.``), renames, no prompt.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from geco_client.lerobot.format import DatasetInfo, LeRobotFormatError

CAMERA_PREFIX = "observation.images."


@dataclass(frozen=True)
class Selected:
    """One LeRobot feature the mapping keeps: its key there and here, its kind and shape."""

    source: str
    key: str
    kind: str  # "state", "image" or "action"
    shape: tuple[int, ...]


@dataclass(frozen=True)
class KeyMapping:
    state: tuple[str, ...] = ("observation.state",)
    action: str = "action"
    cameras: tuple[str, ...] | None = None  # None: every camera
    rename: Mapping[str, str] = field(default_factory=dict)
    prompt: str | None = "prompt"

    @classmethod
    def from_flags(
        cls,
        state: Sequence[str] | None = None,
        action: str | None = None,
        cameras: Sequence[str] | None = None,
        rename: Sequence[str] = (),
        prompt: bool = True,
    ) -> KeyMapping:
        """From command-line values: ``rename`` as ``LEROBOT_KEY=KEY`` strings."""
        pairs = {}
        for item in rename:
            source, sep, key = item.partition("=")
            if not sep or not source or not key:
                raise ValueError(f"--rename {item!r}: expected LEROBOT_KEY=KEY")
            pairs[source] = key
        return cls(
            state=tuple(state) if state else cls.state,
            action=action or cls.action,
            cameras=tuple(cameras) if cameras is not None else None,
            rename=pairs,
            prompt="prompt" if prompt else None,
        )

    def key(self, source: str) -> str:
        return self.rename.get(source, source.replace(".", "/"))

    def prompt_key(self) -> str | None:
        if self.prompt is None:
            return None
        return self.rename.get("task", self.prompt)

    def camera_sources(self, info: DatasetInfo) -> list[str]:
        available = info.cameras()
        if self.cameras is None:
            return available
        chosen = []
        for name in self.cameras:
            source = name if name in info.features else CAMERA_PREFIX + name
            if source not in available:
                raise LeRobotFormatError(
                    info.file, f"has no camera {name!r}; its cameras are {available}"
                )
            chosen.append(source)
        return chosen

    def select(self, info: DatasetInfo) -> list[Selected]:
        """The features kept, state(s) then cameras then the action, checked against
        ``info`` (a missing key or a wrong shape names ``meta/info.json``)."""
        chosen: list[Selected] = []
        for source in self.state:
            feature = info.features.get(source)
            if feature is None:
                raise LeRobotFormatError(info.file, f"has no state feature {source!r}")
            if len(feature.shape) != 1 or feature.is_camera:
                raise LeRobotFormatError(
                    info.file, f"state {source!r} must be a vector, has shape {feature.shape}"
                )
            chosen.append(Selected(source, self.key(source), "state", feature.shape))
        for source in self.camera_sources(info):
            shape = info.features[source].shape
            if len(shape) == 3 and shape[0] == 3 and shape[2] != 3:  # (C, H, W) in old infos
                shape = (shape[1], shape[2], shape[0])
            if len(shape) != 3 or shape[2] != 3:
                raise LeRobotFormatError(
                    info.file, f"camera {source!r} must be [H, W, 3], has shape {shape}"
                )
            chosen.append(Selected(source, self.key(source), "image", shape))
        action = info.features.get(self.action)
        if action is None:
            raise LeRobotFormatError(info.file, f"has no action feature {self.action!r}")
        if len(action.shape) != 1:
            raise LeRobotFormatError(
                info.file, f"action {self.action!r} must be a vector, has shape {action.shape}"
            )
        chosen.append(Selected(self.action, "actions", "action", action.shape))
        keys = [s.key for s in chosen] + [k for k in [self.prompt_key()] if k]
        repeated = sorted({k for k in keys if keys.count(k) > 1})
        if repeated:
            raise ValueError(f"the mapping gives two features the key(s) {repeated}")
        return chosen
