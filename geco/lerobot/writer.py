"""Episodes to a LeRobot v3.0 dataset folder, with pyarrow and PyAV (LeRobot not needed).

What is written, as LeRobot's own ``LeRobotDataset`` lays it out and reads it back:

- ``meta/info.json``: ``codebase_version`` v3.0, fps, the path templates and every feature (the
  vectors, each camera as ``video`` with its codec, and the index columns);
- ``data/chunk-000/file-000.parquet``: one row per frame, vectors as fixed-size float32 lists,
  ``timestamp`` (frame / fps), ``frame_index``, ``episode_index``, ``index``, ``task_index``;
- ``videos/<camera>/chunk-000/file-000.mp4``: each camera's frames, episodes back to back (AV1
  by SVT-AV1 where PyAV has it), and the episodes' start times in the episode table;
- ``meta/episodes/chunk-000/file-000.parquet``: per episode its tasks, length, rows and video
  span; ``meta/tasks.parquet``: the task texts (the pandas index, as LeRobot reads it);
- ``meta/stats.json``: min, max, mean, std, count and quantiles per feature.

Everything is held in memory until :meth:`LeRobotWriter.save`: one data file and one video
file per camera (fine for demonstration sets; LeRobot itself splits files near 100/200 MB).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from geco_client.lerobot.video import encode_video

VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


class LeRobotWriter:
    """``add_episode`` each episode, then ``save(root)``."""

    def __init__(
        self,
        fps: int,
        vectors: Mapping[str, int],
        cameras: Mapping[str, tuple[int, int]] | None = None,
        robot_type: str | None = None,
    ) -> None:
        """``vectors``: LeRobot key → width (``observation.state``, ``action``, …);
        ``cameras``: LeRobot key (``observation.images.<name>``) → (height, width)."""
        self.fps, self.robot_type = fps, robot_type
        self.vectors, self.cameras = dict(vectors), dict(cameras or {})
        self.tasks: list[str] = []
        self._rows: dict[str, list[np.ndarray]] = {k: [] for k in self.vectors}
        self._images: dict[str, list[np.ndarray]] = {k: [] for k in self.cameras}
        self._episodes: list[tuple[int, str]] = []  # (length, task)

    def add_episode(
        self,
        vectors: Mapping[str, np.ndarray],
        task: str,
        images: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """``vectors[key]`` ``[L, width]``, ``images[camera]`` uint8 ``[L, H, W, 3]``."""
        images = images or {}
        length = None
        checked: dict[str, np.ndarray] = {}
        for key, width in self.vectors.items():
            value = np.asarray(vectors[key], dtype=np.float32)
            length = value.shape[0] if length is None else length
            if value.shape != (length, width) or length == 0:
                raise ValueError(f"{key}: expected [L>0, {width}], got {value.shape}")
            checked[key] = value
        for key, (height, width) in self.cameras.items():
            value = np.asarray(images[key], dtype=np.uint8)
            if value.shape != (length, height, width, 3):
                raise ValueError(f"{key}: expected {[length, height, width, 3]}, got {value.shape}")
            checked[key] = value
        for key in self.vectors:
            self._rows[key].append(checked[key])
        for key in self.cameras:
            self._images[key].append(checked[key])
        if task not in self.tasks:
            self.tasks.append(task)
        self._episodes.append((int(length or 0), task))

    def save(self, root: str | os.PathLike[str], overwrite: bool = True) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._episodes:
            raise ValueError("no episodes to save")
        root = Path(root)
        if root.exists():
            if not overwrite:
                raise FileExistsError(root)
            shutil.rmtree(root)
        (root / "meta").mkdir(parents=True)
        lengths = np.array([n for n, _ in self._episodes], dtype=np.int64)
        ends = np.cumsum(lengths)
        starts = ends - lengths
        total = int(ends[-1])
        episode_index = np.repeat(np.arange(len(lengths)), lengths)
        frame_index = np.concatenate([np.arange(n) for n in lengths])
        task_index = np.repeat([self.tasks.index(t) for _, t in self._episodes], lengths)
        columns: dict[str, Any] = {}
        for key, width in self.vectors.items():
            flat = pa.array(np.concatenate(self._rows[key]).reshape(-1), type=pa.float32())
            columns[key] = pa.FixedSizeListArray.from_arrays(flat, width)
        index: dict[str, np.ndarray] = {
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index.astype(np.int64),
            "episode_index": episode_index.astype(np.int64),
            "index": np.arange(total, dtype=np.int64),
            "task_index": task_index.astype(np.int64),
        }
        columns |= {k: pa.array(v) for k, v in index.items()}
        data_file = root / DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True)
        pq.write_table(pa.table(columns), data_file)

        features: dict[str, Any] = {
            key: {"dtype": "float32", "shape": [width], "names": None}
            for key, width in self.vectors.items()
        }
        episodes: dict[str, Any] = {
            "episode_index": np.arange(len(lengths), dtype=np.int64),
            "tasks": [[t] for _, t in self._episodes],
            "length": lengths,
            "data/chunk_index": np.zeros(len(lengths), np.int64),
            "data/file_index": np.zeros(len(lengths), np.int64),
            "dataset_from_index": starts,
            "dataset_to_index": ends,
        }
        stats = {key: _stats(np.concatenate(self._rows[key])) for key in self.vectors}
        for key, (height, width) in self.cameras.items():
            frames = np.concatenate(self._images[key])
            codec = encode_video(
                root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                frames,
                self.fps,
            )
            features[key] = {
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
            episodes[f"videos/{key}/chunk_index"] = np.zeros(len(lengths), np.int64)
            episodes[f"videos/{key}/file_index"] = np.zeros(len(lengths), np.int64)
            episodes[f"videos/{key}/from_timestamp"] = starts / self.fps
            episodes[f"videos/{key}/to_timestamp"] = ends / self.fps
            stats[key] = _image_stats(frames)
        for key, values in index.items():
            features[key] = {"dtype": str(values.dtype), "shape": [1], "names": None}
            stats[key] = _stats(values.reshape(-1, 1).astype(np.float64))
        episodes["meta/episodes/chunk_index"] = np.zeros(len(lengths), np.int64)
        episodes["meta/episodes/file_index"] = np.zeros(len(lengths), np.int64)
        episodes_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        episodes_file.parent.mkdir(parents=True)
        pq.write_table(pa.table({k: pa.array(v) for k, v in episodes.items()}), episodes_file)
        _write_tasks(root / "meta" / "tasks.parquet", self.tasks)
        info = {
            "codebase_version": VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(lengths),
            "total_frames": total,
            "total_tasks": len(self.tasks),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(lengths)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.cameras else None,
            "features": features,
        }
        (root / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
        return root


def _stats(values: np.ndarray) -> dict[str, list[Any]]:
    values = values.astype(np.float64)
    out: dict[str, list[Any]] = {
        "min": values.min(0).tolist(),
        "max": values.max(0).tolist(),
        "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(),
        "count": [len(values)],
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(values, q, axis=0).tolist()
    return out


def _image_stats(frames: np.ndarray) -> dict[str, list[Any]]:
    """Per channel, in [0, 1], shaped ``[3, 1, 1]`` as LeRobot keeps camera statistics."""
    pixels = frames.reshape(-1, 3).astype(np.float64) / 255.0
    flat = _stats(pixels)
    return {k: [[[v]] for v in vs] if k != "count" else vs for k, vs in flat.items()}


def _write_tasks(file: Path, tasks: list[str]) -> None:
    """The tasks table: ``task_index`` with the task texts as the pandas index (LeRobot reads
    it with ``pandas.read_parquet`` and looks tasks up by that index)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
    }  # fmt: skip
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "__index_level_0__": pa.array(tasks, pa.large_string()),
        }
    ).replace_schema_metadata({"pandas": json.dumps(pandas)})
    pq.write_table(table, file)
