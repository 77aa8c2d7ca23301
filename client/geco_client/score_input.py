"""What ``geco-score`` sends: a recorded file or a LeRobot dataset folder cut into pieces.

A :class:`Piece` is a run of consecutive items of the job, ``start`` its first item's index.
``piece.body(done)`` is one request body holding the piece's items from ``done`` on, so a
piece cut short (its replica restarted mid-answer) is sent again for what it still owes:

- ``.jsonl``/``.ndjson``: the file's lines, as they are;
- ``.msgpack``: a list of observations (each item's bytes as they are), or a map of arrays
  with leading dimension N (sliced, encoded again);
- ``.npz``: arrays with leading dimension N (sliced, saved again, uncompressed);
- ``.parquet``: the table's rows (sliced with pyarrow, written again), with the dataset's task
  texts;
- a LeRobot dataset folder: the decoded frames of ``geco_client.lerobot.scoring``, as msgpack.

A file this module cannot read (or a parquet file without pyarrow) is one *opaque* piece: the
whole file, sent as it is (the server says what is wrong with it), its item count learnt from
the answer. Sent again, it is sent whole, and the answer's items already had are skipped.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from geco_client import msgpack_numpy
from geco_client.lerobot.format import LeRobotFormatError, is_lerobot_dataset
from geco_client.lerobot.mapping import KeyMapping

CONTENT_TYPES = {
    ".jsonl": "application/x-ndjson",
    ".ndjson": "application/x-ndjson",
    ".msgpack": "application/msgpack",
    ".npz": "application/x-npz",
    ".parquet": "application/vnd.apache.parquet",
}
MSGPACK = CONTENT_TYPES[".msgpack"]
PARQUET = CONTENT_TYPES[".parquet"]
#: An episode's prompt, by episode index (what the episode-level test is run with).
Prompts = dict[int, str]


@dataclass(frozen=True)
class Piece:
    """Items ``start`` to ``start + count`` of the job (``count`` None: an opaque body, which
    holds the job's items from 0 on and is always sent whole)."""

    start: int
    count: int | None
    content_type: str
    encode: Callable[[int], bytes] = field(repr=False)
    query: Mapping[str, Any] = field(default_factory=dict)

    def body(self, done: int) -> tuple[bytes, int]:
        """The body for this piece's items from its ``done``-th on, and the job index of the
        body's first item (its answer's item ``i`` is the job's item ``first + i``)."""
        if self.count is None:
            return self.encode(0), 0
        return self.encode(done), self.start + done


class ScoreInput:
    """A scoring job's items: how many (None: unknown until answered) and its pieces."""

    total: int | None = None

    def pieces(self, start: int, size: int) -> Iterator[Piece]:
        """Pieces of at most ``size`` items covering items ``start`` onwards, in order."""
        raise NotImplementedError

    def prompts(self, prompt_key: str | None) -> Prompts:
        """The prompt of each episode its items name (by ``episode_index``), once
        :meth:`pieces` has run through; empty when the items carry no episode."""
        return {}


def read_input(path: Path, mapping: KeyMapping | None = None, batch: int = 256) -> ScoreInput:
    """The job for a recorded file or a LeRobot dataset folder at ``path``; a ValueError
    names what is wrong with the path itself."""
    if path.is_dir():
        if not is_lerobot_dataset(path):
            raise ValueError(f"{path}: a folder must be a LeRobot dataset (meta/info.json)")
        return DatasetInput(path, mapping, batch)
    content_type = CONTENT_TYPES.get(path.suffix.lower())
    if content_type is None:
        raise ValueError(f"{path}: unknown format; use one of {', '.join(CONTENT_TYPES)}")
    data = path.read_bytes()
    query: dict[str, Any] = {}
    if content_type == PARQUET:
        tasks = dataset_tasks(path)
        query["tasks"] = json.dumps(tasks) if tasks is not None else None
    tasks = json.loads(query["tasks"]) if query.get("tasks") else None
    try:
        source = _file_input(content_type, data, tasks)
    except (ValueError, TypeError, KeyError, OSError, EOFError, ImportError, zipfile.BadZipFile):
        source = FileInput()  # the server names what is wrong with it
        source.data = data
    source.content_type, source.query = content_type, query
    return source


def _file_input(content_type: str, data: bytes, tasks: list[str] | None) -> FileInput:
    if content_type == MSGPACK:
        return _MsgpackList(data) if data[:1] and _is_msgpack_array(data[0]) else _Columns(data)
    if content_type == PARQUET:
        return _Parquet(data, tasks)
    if content_type == "application/x-npz":
        return _Npz(data)
    return _JsonLines(data)


def dataset_tasks(path: Path) -> list[str] | None:
    """The task texts of the LeRobot dataset holding the data file ``path`` (None: none)."""
    for folder in path.resolve().parents:
        if is_lerobot_dataset(folder):
            from geco_client.lerobot.reader import LeRobotReader

            try:
                return LeRobotReader(folder).tasks
            except LeRobotFormatError:
                return None
    return None


# --- files ---------------------------------------------------------------------------------


class FileInput(ScoreInput):
    """A recorded file; as such, one opaque piece (the subclasses read and slice it)."""

    data: bytes = b""
    content_type: str = ""
    query: Mapping[str, Any] = {}

    def pieces(self, start: int, size: int) -> Iterator[Piece]:
        if self.total is None:
            yield Piece(start, None, self.content_type, lambda _: self.data, self.query)
            return
        for first in range(start, self.total, size):
            last = min(first + size, self.total)
            encode = self._encoder(first, last)
            yield Piece(first, last - first, self.content_type, encode, self.query)

    def _encoder(self, first: int, last: int) -> Callable[[int], bytes]:
        return lambda done: self.encode(first + done, last)

    def encode(self, first: int, last: int) -> bytes:
        """A body of items ``first`` to ``last``."""
        raise NotImplementedError

    def prompts(self, prompt_key: str | None) -> Prompts:
        if prompt_key is None or self.total is None:
            return {}
        episodes, prompts = self.column("episode_index"), self.column(prompt_key)
        out: Prompts = {}
        if episodes is None or prompts is None:
            return out
        for episode, prompt in zip(episodes, prompts, strict=False):
            if isinstance(prompt, str) and _is_index(episode):
                out.setdefault(int(episode), prompt)
        return out

    def column(self, key: str) -> Sequence[Any] | None:
        """Every item's value of ``key`` (None where an item has none)."""
        return None


class _JsonLines(FileInput):
    def __init__(self, data: bytes) -> None:
        self.lines = [line for line in data.split(b"\n") if line.strip()]
        self.total = len(self.lines)

    def encode(self, first: int, last: int) -> bytes:
        return b"\n".join(self.lines[first:last]) + b"\n"

    def column(self, key: str) -> Sequence[Any] | None:
        values = []
        for line in self.lines:
            try:
                item = json.loads(line)
            except ValueError:
                item = None
            values.append(item.get(key) if isinstance(item, dict) else None)
        return values


def _is_msgpack_array(first: int) -> bool:
    return 0x90 <= first <= 0x9F or first in (0xDC, 0xDD)


class _MsgpackList(FileInput):
    """A msgpack list of observations: each item's bytes found once, sent as they are."""

    def __init__(self, data: bytes) -> None:
        unpacker = msgpack.Unpacker(max_buffer_size=len(data) or 1)
        unpacker.feed(data)
        count = unpacker.read_array_header()
        self.offsets = [unpacker.tell()]
        for _ in range(count):
            unpacker.skip()
            self.offsets.append(unpacker.tell())
        if self.offsets[-1] != len(data):
            raise ValueError("trailing bytes after the msgpack list")
        self.data, self.total = data, count

    def encode(self, first: int, last: int) -> bytes:
        items = self.data[self.offsets[first] : self.offsets[last]]
        return _array_header(last - first) + items

    def column(self, key: str) -> Sequence[Any] | None:
        items = msgpack_numpy.unpackb(self.data)
        return [item.get(key) if isinstance(item, dict) else None for item in items]


def _array_header(count: int) -> bytes:
    if count < 16:
        return bytes([0x90 | count])
    if count < 1 << 16:
        return b"\xdc" + count.to_bytes(2, "big")
    return b"\xdd" + count.to_bytes(4, "big")


class _Columns(FileInput):
    """A map of arrays (or per-item lists) with a common leading dimension N."""

    def __init__(self, data: bytes) -> None:
        columns = msgpack_numpy.unpackb(data)
        if not isinstance(columns, dict) or not columns:
            raise ValueError("not a map of arrays")
        lengths = {len(v) for v in columns.values() if isinstance(v, list | np.ndarray)}
        if len(lengths) != 1 or not all(isinstance(v, list | np.ndarray) for v in columns.values()):
            raise ValueError("columns of different lengths")
        self.columns, self.total = columns, lengths.pop()

    def encode(self, first: int, last: int) -> bytes:
        return msgpack_numpy.packb({k: v[first:last] for k, v in self.columns.items()})

    def column(self, key: str) -> Sequence[Any] | None:
        values = self.columns.get(key)
        return None if values is None else [_plain(v) for v in values]


class _Npz(FileInput):
    def __init__(self, data: bytes) -> None:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            self.arrays = {name: archive[name] for name in archive.files}
        lengths = {a.shape[0] if a.ndim else None for a in self.arrays.values()}
        if len(lengths) != 1 or None in lengths:
            raise ValueError("arrays of different leading dimensions")
        self.total = int(lengths.pop() or 0)

    def encode(self, first: int, last: int) -> bytes:
        buffer = io.BytesIO()
        np.savez(buffer, **{k: v[first:last] for k, v in self.arrays.items()})
        return buffer.getvalue()

    def column(self, key: str) -> Sequence[Any] | None:
        values = self.arrays.get(key)
        return None if values is None else [_plain(v) for v in values]


class _Parquet(FileInput):
    """A table of one observation per row (a LeRobot data file), sliced with pyarrow."""

    def __init__(self, data: bytes, tasks: list[str] | None) -> None:
        import pyarrow.parquet as pq

        self.table = pq.read_table(io.BytesIO(data))
        self.total, self.tasks = self.table.num_rows, tasks

    def encode(self, first: int, last: int) -> bytes:
        import pyarrow.parquet as pq

        buffer = io.BytesIO()
        pq.write_table(self.table.slice(first, last - first), buffer)
        return buffer.getvalue()

    def column(self, key: str) -> Sequence[Any] | None:
        names = set(self.table.column_names)
        if key == "episode_index" or (key not in ("task", "prompt") and key in names):
            return self.table.column(key).to_pylist() if key in names else None
        for text in ("task", "prompt"):  # the server's prompt: a text column, else task_index
            if text in names:
                return self.table.column(text).to_pylist()
        if "task_index" in names and self.tasks is not None:
            tasks = self.tasks
            return [
                tasks[i] if isinstance(i, int) and 0 <= i < len(tasks) else None
                for i in self.table.column("task_index").to_pylist()
            ]
        return None


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def _is_index(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and bool(value >= 0)


# --- a LeRobot dataset folder --------------------------------------------------------------


class DatasetInput(ScoreInput):
    """A LeRobot dataset folder, read and decoded here ``batch`` frames at a time (the
    model's state, cameras and prompt), each batch one msgpack piece. :meth:`bind` gives it
    the model's observation spec before :meth:`pieces` runs."""

    def __init__(self, root: Path, mapping: KeyMapping | None, batch: int) -> None:
        from geco_client.lerobot.format import read_info

        if batch < 1:
            raise ValueError(f"--batch must be ≥ 1, got {batch}")
        self.root, self.mapping, self.batch = root, mapping, batch
        self.total = read_info(root).total_frames or None
        self.spec: list[dict[str, Any]] | None = None
        self._prompts: Prompts = {}

    def bind(self, spec: list[dict[str, Any]]) -> None:
        self.spec = spec

    def pieces(self, start: int, size: int) -> Iterator[Piece]:
        """Every frame is read (the reader goes a few episodes at a time), those before
        ``start`` only for their prompts; ``size`` is ignored: pieces are ``batch`` frames."""
        from geco_client.lerobot.reader import LeRobotReader
        from geco_client.lerobot.scoring import dataset_batches

        assert self.spec is not None, "bind() the model's observation spec first"
        prompt_key = next((f["key"] for f in self.spec if f["kind"] == "prompt"), None)
        offset = 0
        reader = LeRobotReader(self.root)
        for items in dataset_batches(reader, self.spec, self.mapping, self.batch):
            if prompt_key is not None:
                for item in items:
                    if isinstance(item.get(prompt_key), str):
                        self._prompts.setdefault(item["episode_index"], item[prompt_key])
            first, offset = offset, offset + len(items)
            todo = items[max(0, start - first) :]
            if todo:
                yield Piece(max(first, start), len(todo), MSGPACK, _items_encoder(todo))

    def prompts(self, prompt_key: str | None) -> Prompts:
        return self._prompts


def _items_encoder(items: list[dict[str, Any]]) -> Callable[[int], bytes]:
    return lambda done: msgpack_numpy.packb(items[done:])
