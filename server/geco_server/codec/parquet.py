"""A scoring body that is a parquet file: a LeRobot ``data/…/*.parquet`` file, or any table of
one observation per row.

Columns become observation keys as ``geco_client.lerobot.mapping`` maps them: a LeRobot key's
``.`` reads as ``/`` (``observation.state`` → ``observation/state``, ``observation.images.top``
→ ``observation/images/top``). A camera stored in the table (LeRobot's ``image`` features, a
``{"bytes", "path"}`` struct) passes on its PNG/JPEG bytes, which the model decodes like any
encoded image; cameras kept in mp4 files are not in a data file (score the dataset folder with
``geco-score``, which decodes them). The prompt is a ``task`` or ``prompt`` text column, or
``task_index`` looked up in the ``tasks`` list the request names. ``episode_index`` and
``frame_index`` ride along to each item's result; columns that map to no key of the model
(``action``, ``index``, ``timestamp``, …) are not read.

Bounded like an npz body: the file's uncompressed size (from its footer) at most
``--max-request-bytes``, its rows at most what that many bytes can hold, at most the model's
keys as columns, each row of a column at most the model's largest tensor; then read a record
batch at a time. Needs pyarrow (``geco-serve[lerobot]``); without it a parquet body is refused.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence
from typing import Any, Protocol

import numpy as np

from geco_server.codec.limits import DecodeLimits, Limit
from geco_server.runtime.errors import InvalidRequest


class Progress(Protocol):
    """Where a decoder reports how far into the body it has read (``codec/items.ItemSource``)."""

    position: int


PARQUET_TYPES = ("application/vnd.apache.parquet", "application/x-parquet", "application/parquet")
#: Columns passed on to each result rather than to the model.
CARRIED = ("episode_index", "frame_index")
DROPPED = ("index", "timestamp")
BATCH_ROWS = 256


def parquet_items(
    source: Progress,
    body: bytes,
    limits: DecodeLimits,
    max_body_bytes: int,
    tasks: Sequence[str] | None = None,
    prompt_key: str | None = "prompt",
    keys: Sequence[str] | None = None,
) -> Iterator[dict[str, Any]]:
    """The table's rows as observations; with ``keys`` (the model's observation keys), only
    the columns that map to one of them (a data file's ``action`` and the like are not read)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - the extra is missing
        raise InvalidRequest(
            "this server cannot read parquet bodies (pip install 'geco-serve[lerobot]')"
        ) from None
    try:
        handle = pq.ParquetFile(io.BytesIO(body))
    except (pa.ArrowException, OSError) as exc:
        raise InvalidRequest(f"body is not a readable parquet file: {exc}") from None
    meta = handle.metadata
    inflated = sum(meta.row_group(i).total_byte_size for i in range(meta.num_row_groups))
    if inflated > max_body_bytes:
        raise Limit.BYTES.error("the uncompressed table", inflated, max_body_bytes, limits.model)
    bound = limits.max_rows(max_body_bytes)
    if meta.num_rows > bound:
        raise Limit.ITEMS.error("the table", meta.num_rows, bound, limits.model)
    names = [n for n in handle.schema_arrow.names if n not in DROPPED]
    if keys is not None:
        names = [n for n in names if _wanted(n, names, set(keys), prompt_key)]
    if len(names) > limits.entries + len(CARRIED) + 1:
        raise Limit.COUNT.error(
            "the table", len(names), limits.entries + len(CARRIED) + 1, limits.model,
            things="columns",
        )  # fmt: skip
    if "task_index" in names and not {"task", "prompt"} & set(names) and prompt_key and not tasks:
        raise InvalidRequest(
            "the table's prompts are task_index values: name their texts with the tasks "
            "query parameter (a JSON list, as meta/tasks of the dataset), or add a task column"
        )
    try:
        for batch in handle.iter_batches(batch_size=BATCH_ROWS, columns=names):
            yield from _rows(batch, limits, tasks, prompt_key)
            source.position += batch.nbytes
    except (pa.ArrowException, OSError) as exc:
        raise InvalidRequest(f"body is not a readable parquet file: {exc}") from None


def _wanted(name: str, names: Sequence[str], keys: set[str], prompt_key: str | None) -> bool:
    if name in CARRIED:
        return True
    if name in ("task", "prompt") or (name == "task_index" and "task" not in names):
        return prompt_key is not None
    return name.replace(".", "/") in keys


def _rows(
    batch: Any, limits: DecodeLimits, tasks: Sequence[str] | None, prompt_key: str | None
) -> Iterator[dict[str, Any]]:
    n = batch.num_rows
    columns: dict[str, Any] = {}
    for name, column in zip(batch.schema.names, batch.columns, strict=True):
        key = name
        if name in ("task", "prompt") or (
            name == "task_index" and "task" not in batch.schema.names
        ):
            if prompt_key is None:
                continue
            key = prompt_key
        elif name not in CARRIED:
            key = name.replace(".", "/")
        columns[key] = _column(name, column, n, limits, tasks)
    for i in range(n):
        yield {key: values[i] for key, values in columns.items()}


def _column(
    name: str, column: Any, n: int, limits: DecodeLimits, tasks: Sequence[str] | None
) -> Any:
    import pyarrow as pa

    kind = column.type
    what = f"column {name!r}"
    if name == "task_index":
        assert tasks is not None
        indices = column.to_numpy(zero_copy_only=False)
        if ((indices < 0) | (indices >= len(tasks))).any():
            raise InvalidRequest(f"{what}: a task_index outside the {len(tasks)} tasks given")
        return [tasks[int(i)] for i in indices]
    if name in CARRIED:
        return [int(v) for v in column.to_numpy(zero_copy_only=False)]
    if pa.types.is_struct(kind):  # a LeRobot image cell: {"bytes", "path"}
        if kind.get_field_index("bytes") < 0:
            raise InvalidRequest(f"{what}: a struct column needs a 'bytes' field (an image)")
        cells = column.field("bytes").to_pylist()
        for cell in cells:
            if cell is not None and len(cell) > limits.max_bin_bytes:
                raise Limit.BYTES.error(what, len(cell), limits.max_bin_bytes, limits.model)
        return cells
    if pa.types.is_fixed_size_list(kind) or pa.types.is_list(kind) or pa.types.is_large_list(kind):
        values = column.flatten()
        width = kind.list_size if pa.types.is_fixed_size_list(kind) else None
        if width is None:
            lengths = set(column.value_lengths().to_pylist())
            if len(lengths) != 1:
                raise InvalidRequest(f"{what}: rows of different lengths {sorted(lengths)[:4]}")
            width = lengths.pop()
        if pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
            raise InvalidRequest(f"{what}: nested lists; send a vector per row")
        if width > limits.max_elements:
            raise Limit.ELEMENTS.error(what, width, limits.max_elements, limits.model)
        array = np.asarray(values.to_numpy(zero_copy_only=False))
        if column.null_count or array.size != n * width:
            raise InvalidRequest(f"{what}: empty cells")
        return array.reshape(n, width)
    if pa.types.is_string(kind) or pa.types.is_large_string(kind):
        return column.to_pylist()
    if pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_boolean(kind):
        return column.to_numpy(zero_copy_only=False)
    raise InvalidRequest(f"{what}: type {kind} is not an observation value")
