"""Parquet scoring bodies (``codec/parquet.py``) decoded directly: the LeRobot fixture's data
file as observations of a Meta-World-shaped model, image cells passed on as bytes, and every
hostile or malformed table refused with a 400 before its rows are read."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geco_server.codec.items import item_source
from geco_server.codec.limits import DecodeLimits, LimitExceeded
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.metadata import (
    ActionSpec,
    FeatureSpec,
    ModelMetadata,
    OodSetup,
    Replanning,
    SamplerDefaults,
)
from geco_server.runtime.settings import ServerSettings

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

DATA = Path(__file__).resolve().parents[2] / "fixtures/lerobot/v3/data/chunk-000/file-000.parquet"
PARQUET = "application/vnd.apache.parquet"
TASKS = ["close the drawer", "slide the window open"]
META = ModelMetadata(
    model="arm", name="arm", version="1", objective="geco", network="mlp",
    observation=(
        FeatureSpec("observation/state", "state", "float32", (39,)),
        FeatureSpec("observation/images/top", "image", "uint8", (16, 16, 3)),
        FeatureSpec("prompt", "prompt", "string", ()),
    ),
    prompts=tuple(TASKS), action=ActionSpec("actions", 16, 4, 8),
    sampler=SamplerDefaults(10, 0.1, (0.1,)), ood=OodSetup("score", None),
    replanning=Replanning("cold", 8, ()),
)  # fmt: skip
KEYS = [f.key for f in META.observation]


def _items(body: bytes, max_bytes: int = 1 << 26, **kwargs: Any) -> list[dict[str, Any]]:
    limits = DecodeLimits.for_model(META, ServerSettings())
    source = item_source(body, PARQUET, limits, max_bytes, keys=KEYS, **kwargs)
    items = []
    while chunk := source.take():
        items.extend(chunk)
    return items


def _body(table: Any) -> bytes:
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


def test_a_lerobot_data_file_reads_as_observations() -> None:
    items = _items(DATA.read_bytes(), tasks=TASKS)
    table = pq.read_table(DATA).to_pylist()
    assert len(items) == len(table) == 45
    for item, row in zip(items, table, strict=True):
        assert set(item) == {"observation/state", "prompt", "episode_index", "frame_index"}
        np.testing.assert_array_equal(
            item["observation/state"], np.float32(row["observation.state"])
        )
        assert item["prompt"] == TASKS[row["task_index"]]
        assert (item["episode_index"], item["frame_index"]) == (
            row["episode_index"],
            row["frame_index"],
        )


def test_image_cells_pass_on_their_bytes_and_a_task_column_is_the_prompt() -> None:
    png = b"\x89PNG fake"
    table = pa.table({
        "observation.images.top": pa.array([{"bytes": png, "path": None}] * 3),
        "task": ["close the drawer"] * 3,
        "action": pa.array([[0.0] * 4] * 3),  # not a model key: not read
    })  # fmt: skip
    items = _items(_body(table))
    assert items == [{"observation/images/top": png, "prompt": "close the drawer"}] * 3


@pytest.mark.parametrize(
    ("table", "message"),
    [
        (pa.table({"task_index": [0, 1]}), "tasks query parameter"),
        (
            pa.table({"observation.state": pa.array([[1.0], [1.0, 2.0]])}),
            "rows of different lengths",
        ),
        (pa.table({"observation.state": pa.array([[[1.0]]])}), "nested lists"),
        (pa.table({"observation.state": pa.array([{"a": 1}])}), "needs a 'bytes' field"),
    ],
)
def test_malformed_tables_are_refused_by_name(table: Any, message: str) -> None:
    with pytest.raises(InvalidRequest, match=message):
        _items(_body(table))


def test_bounds_come_from_the_footer_before_rows_are_read() -> None:
    body = DATA.read_bytes()
    with pytest.raises(LimitExceeded, match="uncompressed table"):
        _items(body, max_bytes=1000, tasks=TASKS)
    with pytest.raises(InvalidRequest, match="not a readable parquet file"):
        _items(body[: len(body) // 2], tasks=TASKS)
    with pytest.raises(InvalidRequest, match="outside the 1 tasks"):
        _items(body, tasks=TASKS[:1])
    wide = pa.table({"observation.state": pa.array([[0.0] * 100_000])})
    with pytest.raises(LimitExceeded):
        _items(_body(wide))
