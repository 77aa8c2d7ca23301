"""Facts about LeRobot's on-disk format: ``meta/info.json`` and the versions understood.

v3.0 keeps many episodes per file: ``data/chunk-XXX/file-YYY.parquet``, one mp4 per camera and
file under ``videos/<key>/``, the episode table in ``meta/episodes/chunk-XXX/file-YYY.parquet``
(with each episode's rows and video timestamps) and ``meta/tasks.parquet``. v2.0 and v2.1 keep
one parquet file and one mp4 per camera per episode, with ``meta/episodes.jsonl`` and
``meta/tasks.jsonl``. Every version keeps ``meta/info.json``: the fps, the path templates and
the features (``dtype``, ``shape``; ``video`` and ``image`` for cameras).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

INFO_FILE = Path("meta") / "info.json"
#: Versions with one file per episode (``meta/*.jsonl``) and with many (``meta/*.parquet``).
V2_VERSIONS = ("v2.0", "v2.1")
V3_VERSIONS = ("v3.0",)
#: Columns every frame row has besides the features' own.
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
CAMERA_DTYPES = ("video", "image")


class LeRobotFormatError(ValueError):
    """A LeRobot dataset that cannot be read: names the file and the problem."""

    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass(frozen=True)
class Feature:
    key: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def is_camera(self) -> bool:
        return self.dtype in CAMERA_DTYPES


@dataclass(frozen=True)
class DatasetInfo:
    root: Path
    version: str
    fps: float
    features: dict[str, Feature]
    data_path: str
    video_path: str | None
    chunks_size: int
    total_episodes: int
    total_frames: int

    @property
    def file(self) -> Path:
        return self.root / INFO_FILE

    @property
    def v3(self) -> bool:
        return self.version in V3_VERSIONS

    def cameras(self) -> list[str]:
        return [k for k, f in self.features.items() if f.is_camera]


def is_lerobot_dataset(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a folder with LeRobot's ``meta/info.json``."""
    return (Path(path) / INFO_FILE).is_file()


def read_info(root: str | os.PathLike[str]) -> DatasetInfo:
    """``meta/info.json``, checked: a known version, the fields the reader needs."""
    root = Path(root)
    file = root / INFO_FILE
    if not file.is_file():
        raise LeRobotFormatError(file, "missing: not a LeRobot dataset folder")
    try:
        raw = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LeRobotFormatError(file, f"not readable JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise LeRobotFormatError(file, "must hold a JSON object")
    version = raw.get("codebase_version")
    if version not in V2_VERSIONS + V3_VERSIONS:
        known = ", ".join(V2_VERSIONS + V3_VERSIONS)
        raise LeRobotFormatError(file, f"unknown codebase_version {version!r}; read are {known}")
    missing = [k for k in ("fps", "features", "data_path") if k not in raw]
    if missing:
        raise LeRobotFormatError(file, f"lacks {', '.join(missing)}")
    features = {}
    for key, spec in dict(raw["features"]).items():
        if not isinstance(spec, dict) or "dtype" not in spec or "shape" not in spec:
            raise LeRobotFormatError(file, f"feature {key!r} needs a dtype and a shape")
        features[key] = Feature(key, str(spec["dtype"]), _shape(spec["shape"], file, key))
    if any(f.dtype == "video" for f in features.values()) and not raw.get("video_path"):
        raise LeRobotFormatError(file, "has video features but no video_path")
    return DatasetInfo(
        root=root,
        version=str(version),
        fps=float(raw["fps"]),
        features=features,
        data_path=str(raw["data_path"]),
        video_path=raw.get("video_path"),
        chunks_size=int(raw.get("chunks_size", 1000)),
        total_episodes=int(raw.get("total_episodes", 0)),
        total_frames=int(raw.get("total_frames", 0)),
    )


def _shape(value: Any, file: Path, key: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise LeRobotFormatError(file, f"feature {key!r}: shape {value!r} is not a list") from None
