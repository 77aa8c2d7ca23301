"""A LeRobot dataset folder as batches of observations for a model's scoring route.

Only what the model reads is read: its state features, its cameras (decoded from the mp4 files,
a few episodes at a time) and its prompt, each found through the :class:`KeyMapping` (LeRobot
``observation.state`` → the model's ``observation/state``, …). Every item also carries its
``episode_index`` and ``frame_index``, which the server echoes in the item's result.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from geco_client.lerobot.format import LeRobotFormatError
from geco_client.lerobot.mapping import KeyMapping
from geco_client.lerobot.reader import Episode, LeRobotReader


def model_sources(
    reader: LeRobotReader, spec: Sequence[dict[str, Any]], mapping: KeyMapping
) -> tuple[dict[str, str], str | None]:
    """(LeRobot key → model key for every state and camera the model reads, the model's prompt
    key or None); a model key the dataset cannot provide names ``meta/info.json``."""
    by_key = {mapping.key(source): source for source in reader.info.features}
    sources: dict[str, str] = {}
    prompt = None
    for feature in spec:
        key, kind = str(feature["key"]), str(feature["kind"])
        if kind == "prompt":
            prompt = key
            continue
        source = by_key.get(key)
        if source is None:
            raise LeRobotFormatError(
                reader.info.file,
                f"has no feature for the model's {kind} {key!r} (as mapped: "
                f"{sorted(by_key)}); rename one with --rename LEROBOT_KEY={key}",
            )
        sources[source] = key
    return sources, prompt


def dataset_batches(
    reader: LeRobotReader,
    spec: Sequence[dict[str, Any]],
    mapping: KeyMapping | None = None,
    batch: int = 256,
) -> Iterator[list[dict[str, Any]]]:
    """Lists of at most ``batch`` observations, in episode and frame order."""
    mapping = mapping or KeyMapping()
    sources, prompt = model_sources(reader, spec, mapping)
    cameras = [s for s in sources if reader.info.features[s].dtype == "video"]
    columns = [s for s in sources if s not in cameras]
    pending: list[dict[str, Any]] = []
    for group in _groups(reader.episodes, batch):
        frames = reader.frames(columns, group)
        values = {sources[s]: frames.columns[s] for s in columns}
        values |= {sources[s]: reader.camera(s, frames) for s in cameras}
        for i in range(len(frames)):
            item: dict[str, Any] = {key: column[i] for key, column in values.items()}
            if prompt is not None and reader.tasks:
                item[prompt] = reader.tasks[int(frames.task_index[i])]
            item["episode_index"] = int(frames.episode_index[i])
            item["frame_index"] = int(frames.frame_index[i])
            pending.append(item)
            if len(pending) == batch:
                yield pending
                pending = []
    if pending:
        yield pending


def _groups(episodes: Sequence[Episode], frames: int) -> Iterator[list[Episode]]:
    """Consecutive episodes of about ``frames`` frames in all (at least one each)."""
    group: list[Episode] = []
    size = 0
    for episode in episodes:
        group.append(episode)
        size += episode.length
        if size >= frames:
            yield group
            group, size = [], 0
    if group:
        yield group
