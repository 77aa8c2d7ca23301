"""Read a LeRobot dataset folder: its episodes, tasks, frame columns and camera frames.

Rows come back in episode order, each episode's frames ``0 … length-1`` back to back, checked
against the episode table: a missing column, a row count or a vector width that disagrees with
``meta/``, a video shorter than its episode or frames of another size each raise
:class:`~geco_client.lerobot.format.LeRobotFormatError` naming the file.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geco_client.lerobot.format import (
    DatasetInfo,
    Feature,
    LeRobotFormatError,
    read_info,
)
from geco_client.lerobot.video import decode_video


def _pq() -> Any:
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ImportError(
            "LeRobot datasets need pyarrow: pip install 'geco-client[lerobot]'"
        ) from exc
    return pq


@dataclass(frozen=True)
class Episode:
    index: int
    length: int
    tasks: tuple[str, ...]
    data_file: Path
    #: camera key → (its mp4 file, the time in that file of the episode's first frame)
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)


@dataclass
class Frames:
    """The rows of some episodes: ``columns[key]`` ``[N, ...]`` plus the index columns."""

    episode_index: np.ndarray
    frame_index: np.ndarray
    timestamp: np.ndarray
    task_index: np.ndarray
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.episode_index)


class LeRobotReader:
    """One dataset folder; ``meta/`` is read when it opens, data and videos on request."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.info: DatasetInfo = read_info(root)
        self.root = self.info.root
        self.tasks: list[str] = self._read_tasks()
        self.episodes: list[Episode] = self._read_episodes()
        if not self.episodes:
            raise LeRobotFormatError(self._episodes_file(), "lists no episodes")

    # --- meta/ ----------------------------------------------------------------------------

    def _episodes_file(self) -> Path:
        return self.root / ("meta/episodes" if self.info.v3 else "meta/episodes.jsonl")

    def _read_tasks(self) -> list[str]:
        if self.info.v3:
            file = self.root / "meta" / "tasks.parquet"
            table = self._table(file)
            names = table.column_names
            text = (
                "task" if "task" in names else next((n for n in names if n != "task_index"), None)
            )
            if "task_index" not in names or text is None:
                raise LeRobotFormatError(file, f"needs task_index and task columns, has {names}")
            rows = list(
                zip(
                    table.column("task_index").to_pylist(),
                    table.column(text).to_pylist(),
                    strict=True,
                )
            )
        else:
            file = self.root / "meta" / "tasks.jsonl"
            records = _jsonl(file, ("task_index", "task"))
            rows = [(r["task_index"], r["task"]) for r in records]
        tasks: dict[int, str] = {int(i): str(t) for i, t in rows}
        if sorted(tasks) != list(range(len(tasks))):
            raise LeRobotFormatError(file, f"task_index must run 0 … {len(tasks) - 1}")
        return [tasks[i] for i in range(len(tasks))]

    def _read_episodes(self) -> list[Episode]:
        cameras = [k for k, f in self.info.features.items() if f.dtype == "video"]
        episodes = []
        if not self.info.v3:
            file = self.root / "meta" / "episodes.jsonl"
            for record in _jsonl(file, ("episode_index", "length")):
                index = int(record["episode_index"])
                chunk = index // self.info.chunks_size
                data = self.info.data_path.format(episode_chunk=chunk, episode_index=index)
                videos = {
                    key: (self.root / str(self.info.video_path).format(
                        episode_chunk=chunk, video_key=key, episode_index=index
                    ), 0.0)
                    for key in cameras
                }  # fmt: skip
                tasks = tuple(str(t) for t in record.get("tasks", ()))
                episodes.append(
                    Episode(index, int(record["length"]), tasks, self.root / data, videos)
                )
            return sorted(episodes, key=lambda e: e.index)
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(self._episodes_file(), "holds no episode parquet files")
        wanted = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index"]
        for key in cameras:
            wanted += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
        for file in files:
            table = self._table(file, wanted)
            for row in table.to_pylist():
                data = self.info.data_path.format(
                    chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
                )
                videos = {}
                for key in cameras:
                    video = str(self.info.video_path).format(
                        video_key=key,
                        chunk_index=row[f"videos/{key}/chunk_index"],
                        file_index=row[f"videos/{key}/file_index"],
                    )
                    videos[key] = (self.root / video, float(row[f"videos/{key}/from_timestamp"]))
                tasks = tuple(str(t) for t in row["tasks"] or ())
                index = int(row["episode_index"])
                episodes.append(Episode(index, int(row["length"]), tasks, self.root / data, videos))
        return sorted(episodes, key=lambda e: e.index)

    def _table(self, file: Path, columns: Sequence[str] | None = None) -> Any:
        pq = _pq()
        if not file.is_file():
            raise LeRobotFormatError(file, "missing")
        try:
            schema = pq.read_schema(file)
            if columns is not None:
                missing = [c for c in columns if c not in schema.names]
                if missing:
                    raise LeRobotFormatError(file, f"lacks the column(s) {missing}")
            return pq.read_table(file, columns=list(columns) if columns is not None else None)
        except LeRobotFormatError:
            raise
        except Exception as exc:  # pyarrow's ArrowInvalid, OSError, …
            raise LeRobotFormatError(file, f"not a readable parquet file ({exc})") from exc

    # --- data/ ----------------------------------------------------------------------------

    def frames(self, keys: Iterable[str], episodes: Sequence[Episode] | None = None) -> Frames:
        """The rows of ``episodes`` (default: all) with the columns ``keys`` (vector
        features, as float32 ``[N, dim]``; ``image`` cameras as uint8 ``[N, H, W, 3]``)."""
        episodes = list(self.episodes if episodes is None else episodes)
        keys = list(keys)
        for key in keys:
            if key not in self.info.features:
                raise LeRobotFormatError(self.info.file, f"has no feature {key!r}")
        index_columns = ["episode_index", "frame_index", "timestamp", "task_index"]
        keys = [k for k in dict.fromkeys(keys) if k not in index_columns]
        parts: dict[str, list[np.ndarray]] = {k: [] for k in index_columns + keys}
        by_file: dict[Path, list[Episode]] = {}
        for episode in episodes:
            by_file.setdefault(episode.data_file, []).append(episode)
        for file, group in by_file.items():
            table = self._table(file, index_columns + keys)
            episode_column = table.column("episode_index").to_numpy()
            frame_column = table.column("frame_index").to_numpy()
            for episode in group:
                rows = np.flatnonzero(episode_column == episode.index)
                rows = rows[np.argsort(frame_column[rows], kind="stable")]
                if len(rows) != episode.length or not np.array_equal(
                    frame_column[rows], np.arange(episode.length)
                ):
                    raise LeRobotFormatError(
                        file,
                        f"episode {episode.index} has {len(rows)} rows (frame_index "
                        f"{_span(frame_column[rows])}); the episode table says frames "
                        f"0 … {episode.length - 1}",
                    )
                part = table.take(rows)
                for column in index_columns:
                    parts[column].append(part.column(column).to_numpy())
                for key in keys:
                    parts[key].append(self._values(part.column(key), self.info.features[key], file))
        joined = {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}
        return Frames(
            episode_index=joined["episode_index"].astype(np.int64),
            frame_index=joined["frame_index"].astype(np.int64),
            timestamp=joined["timestamp"].astype(np.float64),
            task_index=joined["task_index"].astype(np.int64),
            columns={k: joined[k] for k in keys},
        )

    @staticmethod
    def _values(column: Any, feature: Feature, file: Path) -> np.ndarray:
        n = len(column)
        if feature.dtype == "image":
            return _images(column.to_pylist(), feature, file)
        if feature.dtype == "video":
            raise LeRobotFormatError(file, f"{feature.key!r} is a video: read it with camera()")
        width = int(np.prod(feature.shape))
        combined = column.combine_chunks()
        flat = combined.flatten() if hasattr(combined, "flatten") else combined
        values = np.asarray(flat.to_numpy(zero_copy_only=False), dtype=np.float32)
        if values.size != n * width or column.null_count:
            raise LeRobotFormatError(
                file,
                f"column {feature.key!r} holds {values.size} values in {n} rows; "
                f"meta/info.json says shape {list(feature.shape)} per row",
            )
        return (
            values.reshape(n, *feature.shape) if len(feature.shape) > 1 else values.reshape(n, -1)
        )

    # --- videos/ --------------------------------------------------------------------------

    def camera(self, key: str, frames: Frames) -> np.ndarray:
        """The uint8 ``[N, H, W, 3]`` frames of camera ``key`` for the rows of ``frames``,
        each the video frame nearest its timestamp (decoding each mp4 file once)."""
        feature = self.info.features.get(key)
        if feature is None or not feature.is_camera:
            raise LeRobotFormatError(self.info.file, f"has no camera {key!r}")
        if feature.dtype == "image":
            return self.frames([key], self._episodes_of(frames)).columns[key]
        height, width = _hw(feature.shape)
        out = np.empty((len(frames), height, width, 3), dtype=np.uint8)
        decoded: tuple[Path, np.ndarray, np.ndarray] | None = None
        tolerance = 0.5 / self.info.fps
        for episode in self._episodes_of(frames):
            if key not in episode.videos:
                raise LeRobotFormatError(
                    self._episodes_file(), f"no {key} video for episode {episode.index}"
                )
            file, start = episode.videos[key]
            if decoded is None or decoded[0] != file:
                if not file.is_file():
                    raise LeRobotFormatError(file, "missing")
                decoded = (file, *decode_video(file))
            _, images, times = decoded
            if images.shape[1:3] != (height, width):
                raise LeRobotFormatError(
                    file,
                    f"frames are {images.shape[2]}x{images.shape[1]} (WxH); meta/info.json says "
                    f"{key} is {width}x{height}",
                )
            rows = np.flatnonzero(frames.episode_index == episode.index)
            wanted = start + frames.timestamp[rows]
            nearest = np.clip(np.searchsorted(times, wanted), 1, len(times) - 1)
            nearest = np.where(
                np.abs(times[nearest - 1] - wanted) <= np.abs(times[nearest] - wanted),
                nearest - 1,
                nearest,
            ) if len(times) > 1 else np.zeros(len(rows), dtype=np.int64)  # fmt: skip
            gap = np.abs(times[nearest] - wanted)
            if (gap > tolerance).any():
                bad = int(np.argmax(gap > tolerance))
                if wanted[bad] > times[-1]:
                    raise LeRobotFormatError(
                        file,
                        f"video shorter than its episode: episode {episode.index} frame "
                        f"{int(frames.frame_index[rows[bad]])} needs {wanted[bad]:.3f} s, the "
                        f"video ends at {times[-1]:.3f} s",
                    )
                raise LeRobotFormatError(
                    file, f"no frame within {tolerance:.3f} s of {wanted[bad]:.3f} s "
                    f"(episode {episode.index})"
                )  # fmt: skip
            out[rows] = images[nearest]
        return out

    def _episodes_of(self, frames: Frames) -> list[Episode]:
        present = set(np.unique(frames.episode_index).tolist())
        return [e for e in self.episodes if e.index in present]


def _hw(shape: tuple[int, ...]) -> tuple[int, int]:
    if len(shape) == 3 and shape[0] == 3 and shape[2] != 3:
        return shape[1], shape[2]
    return shape[0], shape[1]


def _span(values: np.ndarray) -> str:
    return f"{int(values.min())} … {int(values.max())}" if len(values) else "none"


def _images(cells: list[Any], feature: Feature, file: Path) -> np.ndarray:
    """``image`` cameras: each cell a ``{"bytes", "path"}`` struct of a PNG/JPEG file."""
    try:
        from PIL import Image
    except ImportError as exc:
        raise ImportError("LeRobot image features need Pillow: pip install pillow") from exc
    height, width = _hw(feature.shape)
    out = np.empty((len(cells), height, width, 3), dtype=np.uint8)
    for i, cell in enumerate(cells):
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if data is None and isinstance(cell, dict) and cell.get("path"):
            data = (file.parent / cell["path"]).read_bytes()
        if data is None:
            raise LeRobotFormatError(file, f"{feature.key!r} row {i} holds no image")
        image = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        if image.shape != (height, width, 3):
            raise LeRobotFormatError(
                file,
                f"{feature.key!r} row {i} is {image.shape}; meta/info.json says {feature.shape}",
            )
        out[i] = image
    return out


def _jsonl(file: Path, required: Sequence[str]) -> list[dict[str, Any]]:
    if not file.is_file():
        raise LeRobotFormatError(file, "missing")
    records = []
    for number, line in enumerate(file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise LeRobotFormatError(file, f"line {number} is not JSON ({exc})") from exc
        missing = [k for k in required if k not in record]
        if missing:
            raise LeRobotFormatError(file, f"line {number} lacks {missing}")
        records.append(record)
    return records
