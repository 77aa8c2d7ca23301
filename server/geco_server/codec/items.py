"""A scoring body's observations, decoded one at a time, each within the model's limits.

``POST /v1/models/{m}/score`` takes up to ``--max-request-bytes`` of observations. Decoding
such a body in one call would hold the event loop (and the GIL) for seconds, so
:func:`item_source` returns an :class:`ItemSource` whose :meth:`~ItemSource.take` decodes the
next few items (at most :data:`CHUNK_ITEMS`, or :data:`CHUNK_BYTES` of the body) and returns;
the route calls it in the decode pool chunk after chunk, yielding to the loop in between.

Each item is bounded like a live request of the model (``limits.py``):

- **JSON lines**: a line at most ``json_bytes`` bytes and ``json_separators`` separators
  before it is parsed;
- **msgpack**, a list of maps: its length at most the items its bytes can hold, each item
  parsed with the model's ``max_map_len`` / ``max_array_len`` / ``max_str_len`` /
  ``max_bin_len`` and container count, :data:`~geco_server.codec.bodies.READ_SIZE` bytes at a
  time; a map of arrays (a recorded episode): at most the model's keys, each column an ndarray
  or a list of per-item values bounded the same way;
- **parquet** (a LeRobot data file, ``codec/parquet.py``): its uncompressed size, rows,
  columns and row widths from its footer and schema, then read a record batch at a time;
- **npz**: at most the model's keys as members, their inflated sizes in all at most
  ``--max-request-bytes`` (checked from the archive's directory before anything is inflated),
  each member's ``.npy`` header checked (rows, elements and bytes per row, no object dtype)
  before its data is read, then read member by member.
"""

from __future__ import annotations

import io
import math
import struct
import zipfile
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import msgpack
import numpy as np

from geco_client import msgpack_numpy
from geco_server.codec.bodies import MSGPACK_TYPES, READ_SIZE, check_json, loads
from geco_server.codec.limits import MSGPACK_LIMITS, DecodeLimits, Limit
from geco_server.codec.parquet import PARQUET_TYPES, parquet_items
from geco_server.codec.tensors import MAX_DIMS
from geco_server.runtime.errors import InvalidRequest

NDJSON = "application/x-ndjson"
NDJSON_TYPES = (NDJSON, "application/jsonl", "application/json-lines")
NPZ_TYPES = ("application/x-npz", "application/npz")
#: One chunk of decoding: at most this many items, or this many bytes of the body.
CHUNK_ITEMS = 256
CHUNK_BYTES = 1 << 20
#: Bytes of an npz archive's central directory per member (its name, zip64 extras).
ZIP_ENTRY_BYTES = 2048
_END = object()


class ItemSource:
    """Items decoded on demand: :meth:`take` the next chunk until it returns an empty list.

    ``pause``, when set, is called before each item is decoded: where the decode gives way to
    other work (the scheduler's ``yield_to_live``)."""

    def __init__(self, items: Iterator[Any], body_bytes: int) -> None:
        self._items = items
        self.body_bytes = body_bytes
        self.position = 0  # bytes of the body decoded so far (the decoders advance it)
        self.count = 0
        self.pause: Callable[[], None] | None = None

    def take(self, max_items: int = CHUNK_ITEMS) -> list[Any]:
        """The next items, at most ``max_items`` (none: all are decoded); any error refuses
        the whole body."""
        chunk: list[Any] = []
        start = self.position
        pause = self.pause
        while True:
            if pause is not None:
                pause()
            item = next(self._items, _END)
            if item is _END:
                break
            chunk.append(item)
            if len(chunk) >= max_items or self.position - start >= CHUNK_BYTES:
                break
        self.count += len(chunk)
        return chunk


def item_source(
    body: bytes,
    content_type: str | None,
    limits: DecodeLimits,
    max_body_bytes: int,
    tasks: Sequence[str] | None = None,
    prompt_key: str | None = "prompt",
    keys: Sequence[str] | None = None,
) -> ItemSource:
    """The decoder of ``body`` by its Content-Type (400 for one scoring does not take).
    ``tasks``, ``prompt_key`` and ``keys``: a parquet table's task texts, where they go, and the
    model's observation keys (``codec/parquet.py``)."""
    kind = (content_type or "").split(";")[0].strip().lower()
    if kind in PARQUET_TYPES:
        source = ItemSource(iter(()), len(body))
        source._items = parquet_items(source, body, limits, max_body_bytes, tasks, prompt_key, keys)
        return source
    if kind in NDJSON_TYPES:
        factory = _json_lines
    elif kind in MSGPACK_TYPES:
        factory = _msgpack_items
    elif kind in NPZ_TYPES:
        factory = _npz_items
    else:
        raise InvalidRequest(
            f"unsupported Content-Type {content_type!r} for scoring; use {NDJSON}, "
            f"application/msgpack, application/x-npz or {PARQUET_TYPES[0]}"
        )
    source = ItemSource(iter(()), len(body))
    source._items = factory(source, body, limits, max_body_bytes)
    return source


# --- JSON lines -----------------------------------------------------------------------------


def _json_lines(
    source: ItemSource, body: bytes, limits: DecodeLimits, max_body_bytes: int
) -> Iterator[Any]:
    bound = limits.max_items(len(body))
    lines = 0  # counted a piece at a time first: too many lines are refused unparsed
    for piece in range(0, len(body), CHUNK_BYTES):
        lines += body.count(b"\n", piece, piece + CHUNK_BYTES)
        if lines > bound:
            raise Limit.ITEMS.error("the scoring body", lines, bound, limits.model, unit="lines")
    start, number, items = 0, 0, 0
    while start < len(body):
        end = body.find(b"\n", start)
        end = len(body) if end < 0 else end
        line = body[start:end].rstrip(b"\r")
        start = source.position = end + 1
        number += 1
        what = f"line {number}"
        if len(line) > limits.json_bytes:
            raise Limit.BYTES.error(what, len(line), limits.json_bytes, limits.model)
        if not line.strip():
            continue
        items += 1
        if items > bound:
            raise Limit.ITEMS.error("the scoring body", items, bound, limits.model)
        check_json(line, what, limits.json_bytes, limits.json_separators, limits.model)
        yield loads(line, what)


# --- msgpack --------------------------------------------------------------------------------


class _Pieces:
    """``body`` as a file msgpack's ``Unpacker`` reads a piece at a time."""

    def __init__(self, source: ItemSource, body: bytes) -> None:
        self._view, self._source = memoryview(body), source

    def read(self, size: int) -> bytes:
        offset = self._source.position
        piece = self._view[offset : offset + size]
        self._source.position = offset + len(piece)
        return bytes(piece)


class _Containers:
    """msgpack hooks that refuse one value building more than ``limit`` lists and maps."""

    def __init__(self, limit: int) -> None:
        self.limit, self.built = limit, 0

    def __call__(self, container: Any) -> Any:
        self.built += 1
        if self.built > self.limit:
            raise msgpack_numpy.LimitError("containers", self.built, self.limit)
        return container


def _is_list(first: int) -> bool:
    return 0x90 <= first <= 0x9F or first in (0xDC, 0xDD)


def _header(body: bytes) -> str:
    first = body[0] if body else 0xC1
    if _is_list(first):
        return "list"
    if 0x80 <= first <= 0x8F or first in (0xDE, 0xDF):
        return "map"
    if first == 0xC1:  # never a valid msgpack first byte
        raise InvalidRequest("body is not valid msgpack-numpy: not a msgpack message")
    raise InvalidRequest("msgpack body must be a list of observations or a map of arrays")


def _msgpack_items(
    source: ItemSource, body: bytes, limits: DecodeLimits, max_body_bytes: int
) -> Iterator[Any]:
    form = _header(body)
    options = limits.msgpack()
    counter = _Containers(options.pop("max_containers"))
    if form == "map":  # columns: an ndarray's data holds every row
        options["max_bin_len"] = len(body)
        buffer = len(body)
    else:
        buffer = min(len(body), limits.msgpack_bytes + 2 * READ_SIZE)
    unpacker = msgpack.Unpacker(
        _Pieces(source, body),
        read_size=max(1, min(READ_SIZE, buffer)),
        max_buffer_size=max(1, buffer),
        raw=False,
        strict_map_key=True,
        use_list=True,
        list_hook=counter,
        object_hook=counter,
        **options,
    )
    bound = limits.max_items(len(body))
    with _refusing(limits, "the scoring body"):
        if form == "list":
            count = unpacker.read_array_header()
            if count > bound:
                raise Limit.ITEMS.error("the scoring body", count, bound, limits.model)
            for index in range(count):
                with _refusing(limits, f"item {index}"):
                    counter.built = 0
                    yield msgpack_numpy.decode_tree(unpacker.unpack(), max_dims=MAX_DIMS)
        else:
            rows = limits.max_rows(len(body))
            yield from _unstack(_columns(unpacker, counter, body, limits, rows))
        _check_end(unpacker, len(body))


def _columns(
    unpacker: msgpack.Unpacker,
    counter: _Containers,
    body: bytes,
    limits: DecodeLimits,
    bound: int,
) -> dict[str, Any]:
    """A map of columns, each an ndarray or a list of per-item values."""
    count = unpacker.read_map_header()
    if count > limits.entries:
        raise Limit.MAP.error("the scoring body", count, limits.entries, limits.model)
    columns: dict[str, Any] = {}
    for _ in range(count):
        counter.built = 0
        key = unpacker.unpack()
        if not isinstance(key, str):
            raise InvalidRequest(f"column names must be strings, got {key!r:.40}")
        offset = unpacker.tell()
        if offset < len(body) and _is_list(body[offset]):
            rows = unpacker.read_array_header()
            if rows > bound:
                raise Limit.ITEMS.error(f"column {key!r}", rows, bound, limits.model)
            values = []
            for index in range(rows):
                with _refusing(limits, f"column {key!r} item {index}"):
                    counter.built = 0
                    values.append(msgpack_numpy.decode_tree(unpacker.unpack(), max_dims=MAX_DIMS))
            columns[key] = values
        else:
            with _refusing(limits, f"column {key!r}"):
                columns[key] = msgpack_numpy.decode_tree(unpacker.unpack(), max_dims=MAX_DIMS)
    return columns


def _check_end(unpacker: msgpack.Unpacker, size: int) -> None:
    if unpacker.tell() != size:
        raise InvalidRequest("body is not valid msgpack-numpy: trailing bytes after the message")


class _refusing:
    """msgpack's and msgpack-numpy's errors as 400s naming ``what``; limits as ``Limit``."""

    def __init__(self, limits: DecodeLimits, what: str) -> None:
        self.limits, self.what = limits, what

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: Any, error: BaseException | None, traceback: Any) -> None:
        if error is None or isinstance(error, InvalidRequest | GeneratorExit):
            return
        limit = error if isinstance(error, msgpack_numpy.LimitError) else None
        if limit is None and isinstance(error, ValueError):
            limit = msgpack_numpy.limit_error(error)
        if limit is not None:
            row = MSGPACK_LIMITS[limit.what]
            raise row.error(self.what, limit.size, limit.limit, self.limits.model) from None
        if isinstance(error, msgpack.OutOfData):
            raise InvalidRequest("body is not valid msgpack-numpy: incomplete input") from None
        if isinstance(error, msgpack.exceptions.BufferFull):
            limit_bytes = self.limits.msgpack_bytes
            raise Limit.BYTES.error(self.what, limit_bytes + 1, limit_bytes, self.limits.model)
        if isinstance(error, msgpack.exceptions.StackError):
            raise InvalidRequest("body is not valid msgpack-numpy: it nests too deeply") from None
        if isinstance(error, ValueError | TypeError):  # CodecError, FormatError, …
            raise InvalidRequest(f"body is not valid msgpack-numpy: {error}") from None
        return


# --- npz ------------------------------------------------------------------------------------


def _npz_items(
    source: ItemSource, body: bytes, limits: DecodeLimits, max_body_bytes: int
) -> Iterator[Any]:
    try:
        _check_directory(body, limits)
        loaded = np.load(io.BytesIO(body), allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise InvalidRequest("body is a single .npy array; send an .npz archive of arrays")
        with loaded as archive:
            assert archive.zip is not None
            infos = archive.zip.infolist()
            if len(infos) > limits.entries:
                raise Limit.COUNT.error(
                    "the archive", len(infos), limits.entries, limits.model, things="members"
                )
            inflated = sum(info.file_size for info in infos)
            if inflated > max_body_bytes:
                raise Limit.BYTES.error(
                    "the inflated archive", inflated, max_body_bytes, limits.model
                )
            bound = limits.max_rows(max_body_bytes)
            columns: dict[str, Any] = {}
            for info in infos:
                _check_member(archive, info.filename, limits, bound)
                key = info.filename.removesuffix(".npy")
                columns[key] = archive[key]
                source.position += info.compress_size
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, struct.error) as exc:
        raise InvalidRequest(f"body is not a readable .npz archive (no pickle): {exc}") from exc
    yield from _unstack(columns)


def _check_directory(body: bytes, limits: DecodeLimits) -> None:
    """The archive's member count and directory size, from its end record, before ``zipfile``
    reads the directory (an entry a few dozen bytes each, read in Python)."""
    end = body.rfind(b"PK\x05\x06", max(0, len(body) - 65_557))
    if end < 0 or end + 22 > len(body):
        return  # not a zip archive: numpy says so
    entries, directory = struct.unpack_from("<HI", body, end + 10)
    if entries > limits.entries:
        raise Limit.COUNT.error(
            "the archive", entries, limits.entries, limits.model, things="members"
        )
    if directory > limits.entries * ZIP_ENTRY_BYTES:
        raise Limit.BYTES.error(
            "the archive's directory", directory, limits.entries * ZIP_ENTRY_BYTES, limits.model
        )


def _check_member(archive: Any, member: str, limits: DecodeLimits, bound: int) -> None:
    """One member's ``.npy`` header against the model's limits, before its data is read."""
    with archive.zip.open(member) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:  # 3.0 only adds UTF-8 names of structured fields, which no feature has
            raise InvalidRequest(f"member {member!r}: .npy format {version} is not supported")
    what = f"member {member.removesuffix('.npy')!r}"
    if dtype.hasobject:
        raise InvalidRequest(f"{what} holds Python objects, which cannot be read without pickle")
    if shape and shape[0] > bound:
        raise Limit.ITEMS.error(what, shape[0], bound, limits.model)
    per_row = math.prod(shape[1:]) if shape else 1
    if per_row > limits.max_elements:
        raise Limit.ELEMENTS.error(what, per_row, limits.max_elements, limits.model)
    row_bytes = per_row * dtype.itemsize
    if row_bytes > limits.max_bin_bytes:
        raise Limit.BYTES.error(f"{what}: a row", row_bytes, limits.max_bin_bytes, limits.model)


# --- columns to items -----------------------------------------------------------------------


def _unstack(columns: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """A map of arrays with a common leading dimension N → N observation maps."""
    arrays = {k: np.asarray(v) for k, v in columns.items()}
    lengths = {k: a.shape[0] if a.ndim else None for k, a in arrays.items()}
    if not arrays or None in lengths.values() or len(set(lengths.values())) != 1:
        raise InvalidRequest(f"every array needs the same leading dimension N, got {lengths}")
    n = int(next(iter(lengths.values())) or 0)
    for i in range(n):
        item = {}
        for key, array in arrays.items():
            value = array[i]
            item[key] = str(value) if array.dtype.kind in "US" else value
        yield item
