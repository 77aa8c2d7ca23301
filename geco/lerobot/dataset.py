"""A LeRobot dataset folder as the arrays ``geco.data.EpisodeDataset`` trains on.

Rows are kept in episode order, so ``episode_ends`` are the episodes' boundaries and a training
chunk never crosses into the next episode. Camera videos are decoded once, here, into uint8
arrays that training indexes (nothing is decoded per step). The task text of each frame becomes
the prompt; the prompts are listed in order of first appearance, as ``DatasetWriter`` does.
Normalisation is fitted on these arrays by ``geco train`` (``meta/stats.json`` is not used).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from geco.config import ObservationFeature
from geco.errors import DatasetError
from geco_client.lerobot.format import LeRobotFormatError
from geco_client.lerobot.mapping import KeyMapping
from geco_client.lerobot.reader import LeRobotReader


def read_lerobot(
    root: Path, mapping: KeyMapping | None = None
) -> tuple[list[ObservationFeature], int, tuple[str, ...], dict[str, np.ndarray], dict[str, Any]]:
    """(features, action_dim, prompts, arrays, info) of the folder ``root``; ``arrays`` as in
    ``data.safetensors`` (``actions``, ``episode_ends``, one per feature, ``prompt_index``)."""
    mapping = mapping or KeyMapping()
    try:
        return _read(root, mapping)
    except LeRobotFormatError as exc:
        raise DatasetError(exc.path, exc.problem) from exc
    except ImportError as exc:
        hint = "LeRobot datasets: pip install 'geco-serve[lerobot]'"
        raise DatasetError(root, f"{exc} ({hint})") from None


def _read(
    root: Path, mapping: KeyMapping
) -> tuple[list[ObservationFeature], int, tuple[str, ...], dict[str, np.ndarray], dict[str, Any]]:
    started = time.perf_counter()
    reader = LeRobotReader(root)
    selected = mapping.select(reader.info)
    vectors = [
        s for s in selected if s.kind != "image" or reader.info.features[s.source].dtype == "image"
    ]
    frames = reader.frames([s.source for s in vectors])
    read_s = time.perf_counter() - started
    arrays: dict[str, np.ndarray] = {}
    features: list[ObservationFeature] = []
    action_dim = 0
    for s in selected:
        if s.kind == "action":
            arrays["actions"] = np.ascontiguousarray(frames.columns[s.source], dtype=np.float32)
            action_dim = s.shape[0]
        elif s.kind == "state":
            arrays[s.key] = np.ascontiguousarray(frames.columns[s.source], dtype=np.float32)
            features.append(
                ObservationFeature(key=s.key, kind="state", dtype="float32", shape=s.shape)
            )
    decode_started = time.perf_counter()
    for s in selected:
        if s.kind == "image":
            column = frames.columns.get(s.source)
            arrays[s.key] = column if column is not None else reader.camera(s.source, frames)
            features.append(
                ObservationFeature(key=s.key, kind="image", dtype="uint8", shape=s.shape)
            )
    decode_s = time.perf_counter() - decode_started
    prompts: tuple[str, ...] = ()
    prompt_key = mapping.prompt_key()
    if prompt_key is not None and reader.tasks:
        bad = (frames.task_index < 0) | (frames.task_index >= len(reader.tasks))
        if bad.any():
            raise LeRobotFormatError(
                reader.episodes[0].data_file,
                f"task_index {int(frames.task_index[bad][0])} is not in meta/ "
                f"(tasks 0 … {len(reader.tasks) - 1})",
            )
        first = dict.fromkeys(frames.task_index.tolist())  # first appearance order
        prompts = tuple(reader.tasks[i] for i in first)
        position = {task: i for i, task in enumerate(first)}
        arrays["prompt_index"] = np.array([position[t] for t in frames.task_index], np.int64)
        features.append(ObservationFeature(key=prompt_key, kind="prompt", dtype="string", shape=()))
    lengths = [e.length for e in reader.episodes]
    arrays["episode_ends"] = np.cumsum(lengths).astype(np.int64)
    info = {
        "source": "lerobot",
        "root": str(root),
        "codebase_version": reader.info.version,
        "fps": reader.info.fps,
        "mapping": {s.source: s.key for s in selected} | ({"task": prompt_key} if prompts else {}),
        "read_seconds": round(read_s, 3),
        "decode_seconds": round(decode_s, 3),
    }
    return features, action_dim, prompts, arrays, info
