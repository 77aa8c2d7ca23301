"""LeRobot datasets out: ``LeRobotWriter`` and ``geco collect --format lerobot`` write what our
reader reads back, laid out as LeRobot's own writer lays out the fixture it wrote.

That LeRobot's own ``LeRobotDataset`` opens what ``geco collect --format lerobot`` writes is
checked in its side environment by ``benchmarks/metaworld/lerobot_check.py`` (``make
lerobot-check``), not here: that environment takes minutes to build.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("av")

import pyarrow.parquet as pq

from geco.data import EpisodeDataset
from geco.lerobot.writer import LeRobotWriter

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot" / "v3"
CAMERA = "observation.images.top"
pytestmark = pytest.mark.timeout(60)


def _episodes() -> list[tuple[dict[str, np.ndarray], str, dict[str, np.ndarray]]]:
    rng = np.random.default_rng(0)
    out = []
    for length, task in ((9, "close the drawer"), (13, "open the door"), (7, "close the drawer")):
        vectors = {
            "observation.state": rng.normal(size=(length, 39)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(length, 4)).astype(np.float32),
        }
        ramp = np.linspace(0, 255, 16, dtype=np.float32)
        images = np.empty((length, 16, 16, 3), dtype=np.uint8)
        for t in range(length):
            images[t] = np.stack([np.add.outer(ramp, ramp * 0) * 0 + ramp[None, :]] * 3, -1) * (
                0.3 + 0.05 * t
            )
        out.append((vectors, task, {CAMERA: images}))
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    writer = LeRobotWriter(10, {"observation.state": 39, "action": 4}, {CAMERA: (16, 16)}, "sim")
    for vectors, task, images in _episodes():
        writer.add_episode(vectors, task, images)
    return writer.save(tmp_path_factory.mktemp("lerobot") / "out")


def test_what_is_written_reads_back(written: Path) -> None:
    ds = EpisodeDataset(written)
    episodes = _episodes()
    assert [e - s for s, e in ds.episode_bounds()] == [9, 13, 7]
    assert ds.meta.prompts == ("close the drawer", "open the door")
    for (start, end), (vectors, task, images) in zip(ds.episode_bounds(), episodes, strict=True):
        np.testing.assert_array_equal(
            ds.columns["observation/state"][start:end], vectors["observation.state"]
        )
        np.testing.assert_array_equal(ds.actions[start:end], vectors["action"])
        assert {ds.meta.prompts[int(i)] for i in ds.columns["prompt"][start:end]} == {task}
        decoded = ds.columns["observation/images/top"][start:end].numpy().astype(float)
        assert np.abs(decoded - images[CAMERA]).mean() < 6


def _non_stats(file: Path) -> dict[str, str]:
    schema = pq.read_schema(file)
    return {n: str(schema.field(n).type) for n in schema.names if not n.startswith("stats/")}


def test_the_layout_is_the_one_lerobot_writes(written: Path) -> None:
    ours = json.loads((written / "meta/info.json").read_text())
    theirs = json.loads((FIXTURE / "meta/info.json").read_text())
    assert set(ours) == set(theirs)
    for key in ("codebase_version", "data_path", "video_path", "chunks_size", "fps"):
        assert ours[key] == theirs[key], key
    assert ours["features"].keys() == theirs["features"].keys()
    for key, feature in theirs["features"].items():
        assert ours["features"][key] == feature, key  # same shapes, dtypes, video info
    relative = [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
        f"videos/{CAMERA}/chunk-000/file-000.mp4",
        "meta/stats.json",
    ]
    for name in relative:
        assert (written / name).is_file(), name
    for name in relative[:3]:
        assert _non_stats(written / name) == _non_stats(FIXTURE / name), name
    ours_pandas = json.loads(pq.read_schema(written / "meta/tasks.parquet").metadata[b"pandas"])
    theirs_pandas = json.loads(pq.read_schema(FIXTURE / "meta/tasks.parquet").metadata[b"pandas"])
    assert ours_pandas["index_columns"] == theirs_pandas["index_columns"]
    stats = json.loads((written / "meta/stats.json").read_text())
    assert stats.keys() == json.loads((FIXTURE / "meta/stats.json").read_text()).keys()


def test_collect_writes_lerobot_with_a_camera(tmp_path: Path) -> None:
    pytest.importorskip("metaworld")
    from geco.cli import main

    lerobot, ours = tmp_path / "lerobot", tmp_path / "geco"
    common = ["collect", "--tasks", "reach-v3", "--episodes", "1", "--no-progress"]
    camera = ["--cameras", "corner", "--image-size", "16"]
    assert main([*common, "--output", str(lerobot), "--format", "lerobot", *camera]) == 0
    assert main([*common, "--output", str(ours)]) == 0
    a, b = EpisodeDataset(lerobot), EpisodeDataset(ours)
    assert a.meta.prompts == b.meta.prompts == ("reach the goal position",)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.columns["observation/state"], b.columns["observation/state"])
    frames = a.columns["observation/images/corner"]
    assert frames.shape == (len(a), 16, 16, 3) and frames.float().std() > 1  # a rendered scene
    provenance = json.loads((lerobot / "meta/geco_collect.json").read_text())
    assert provenance["seeds"] == b.meta.info["seeds"]
    assert json.loads((lerobot / "meta/info.json").read_text())["fps"] == 80
