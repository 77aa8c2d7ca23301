"""LeRobot datasets in: the fixture LeRobot's own ``LeRobotDataset`` wrote (tests/fixtures/
lerobot, see its make_fixture.py), read as a training dataset, trained on exactly as the same
frames in our format, its v2.1 layout, the key mapping, and each malformed case naming its file.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import threading
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

pytest.importorskip("pyarrow")
pytest.importorskip("av")

import pyarrow as pa
import pyarrow.parquet as pq

from geco.cli import main
from geco.config import EncoderConfig, MLPConfig
from geco.data import DatasetWriter, EpisodeDataset
from geco.errors import DatasetError
from geco.recipe import config_for_dataset
from geco.training import TrainConfig, Trainer
from geco_client.lerobot import KeyMapping
from geco_client.lerobot.reader import LeRobotReader
from geco_client.lerobot.video import decode_video, encode_video

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot"
V3 = FIXTURE / "v3"
DATA = Path("data/chunk-000/file-000.parquet")
VIDEO = Path("videos/observation.images.top/chunk-000/file-000.mp4")
CAMERA = "observation/images/top"
pytestmark = pytest.mark.timeout(60)


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_fixture", FIXTURE / "make_fixture.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def fixture_dataset() -> EpisodeDataset:
    return EpisodeDataset(V3)


def test_the_fixture_reads_as_lerobot_wrote_it(fixture_dataset: EpisodeDataset) -> None:
    made = _script()
    ds = fixture_dataset
    assert [e - s for s, e in ds.episode_bounds()] == list(made.LENGTHS)
    assert [f.key for f in ds.spec.features] == ["observation/state", CAMERA, "prompt"]
    assert ds.meta.prompts == ("close the drawer", "slide the window open")
    assert ds.meta.info["codebase_version"] == "v3.0"
    for episode, (start, _) in enumerate(ds.episode_bounds()):
        for step in range(made.LENGTHS[episode]):
            row = made.frame(episode, step)
            np.testing.assert_array_equal(
                ds.columns["observation/state"][start + step], row["observation.state"]
            )
            np.testing.assert_array_equal(ds.actions[start + step], row["action"])
            task = ds.meta.prompts[int(ds.columns["prompt"][start + step])]
            assert task == made.TASKS[episode]
            # AV1 is lossy: the decoded frame is near the one recorded.
            image = ds.columns[CAMERA][start + step].numpy().astype(float)
            assert np.abs(image - row["observation.images.top"]).mean() < 16
    # And exactly what LeRobot's own reader decodes for each row (make_fixture.py kept them).
    with np.load(FIXTURE / "v3_decoded.npz") as lerobot:
        np.testing.assert_array_equal(ds.columns[CAMERA].numpy(), lerobot["observation.images.top"])


def test_training_on_the_fixture_equals_training_on_the_same_frames_in_our_format(
    fixture_dataset: EpisodeDataset, tmp_path: Path
) -> None:
    ours = _as_geco(fixture_dataset, tmp_path / "ours")
    train = TrainConfig(steps=6, batch_size=16, warmup_steps=2, progress=False, save_every=100)
    cfgs, losses, batches = [], [], []
    for ds in (fixture_dataset, ours):
        cfg = config_for_dataset(
            ds,
            network=MLPConfig(hidden_dim=32, depth=1),
            encoder=EncoderConfig(embed_dim=16),
            horizon=4,
            steps_per_call=2,
        )
        trainer = Trainer(cfg, train, ds, tmp_path / f"out-{len(cfgs)}")
        batches.append([trainer.batch(step) for step in range(2)])
        losses.append([trainer.train_step(step) for step in range(train.steps)])
        cfgs.append(cfg)
    assert cfgs[0].normalization == cfgs[1].normalization
    assert cfgs[0].observation == cfgs[1].observation
    for (obs_a, act_a), (obs_b, act_b) in zip(*batches, strict=True):
        torch.testing.assert_close(act_a, act_b, rtol=0, atol=0)
        assert obs_a.keys() == obs_b.keys()
        for key in obs_a:
            torch.testing.assert_close(obs_a[key], obs_b[key], rtol=0, atol=0)
    assert losses[0] == losses[1]


def _as_geco(ds: EpisodeDataset, out: Path) -> EpisodeDataset:
    writer = DatasetWriter(ds.spec.features, ds.meta.action_dim)
    for start, end in ds.episode_bounds():
        obs: dict[str, np.ndarray | str] = {
            "observation/state": ds.columns["observation/state"][start:end].numpy(),
            CAMERA: ds.columns[CAMERA][start:end].numpy(),
            "prompt": ds.meta.prompts[int(ds.columns["prompt"][start])],
        }
        writer.add_episode(obs, ds.actions[start:end].numpy())
    return EpisodeDataset(writer.save(out))


def test_chunks_stop_at_episode_ends(fixture_dataset: EpisodeDataset) -> None:
    ds = fixture_dataset
    last_of_first = ds.episode_bounds()[0][1] - 1
    chunk = ds.chunks(torch.tensor([last_of_first - 1]), 4)[0]
    torch.testing.assert_close(chunk[1:], ds.actions[last_of_first].expand(3, -1))


def test_the_mapping_picks_cameras_renames_and_drops_the_prompt() -> None:
    plain = EpisodeDataset(V3, KeyMapping(cameras=(), prompt=None))
    assert [f.key for f in plain.spec.features] == ["observation/state"]
    renamed = EpisodeDataset(
        V3,
        KeyMapping.from_flags(
            cameras=["top"], rename=["observation.images.top=observation/image", "task=instruction"]
        ),
    )
    assert [f.key for f in renamed.spec.features] == [
        "observation/state", "observation/image", "instruction",
    ]  # fmt: skip
    with pytest.raises(DatasetError, match=r"meta/info\.json: has no camera 'wrist'"):
        EpisodeDataset(V3, KeyMapping(cameras=("wrist",)))
    with pytest.raises(
        DatasetError, match=r"meta/info\.json: has no state feature 'observation.joints'"
    ):
        EpisodeDataset(V3, KeyMapping(state=("observation.joints",)))


def test_geco_train_accepts_the_folder_and_its_flags(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "policy"
    code = main([
        "train", "--data", str(V3), "--output", str(out), "--steps", "2", "--batch-size", "8",
        "--horizon", "4", "--steps-per-call", "2", "--embed-dim", "8", "--no-progress",
        "--network-config", '{"hidden_dim": 16, "depth": 1}', "--cameras", "",
        "--rename", "observation.state=observation/state",
    ])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    config = json.loads((out / "config.json").read_text())
    assert [f["key"] for f in config["observation"]["features"]] == ["observation/state", "prompt"]
    assert config["provenance"]["data"] == str(V3)


# --- v2.1 ------------------------------------------------------------------------------------


def _as_v21(root: Path) -> Path:
    """The fixture rewritten in LeRobot's v2.1 layout: one parquet file and one mp4 per
    episode, meta/episodes.jsonl and meta/tasks.jsonl (LeRobot 0.4.4 writes only v3.0)."""
    reader = LeRobotReader(V3)
    info = json.loads((V3 / "meta/info.json").read_text())
    info |= {
        "codebase_version": "v2.1",
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/"
        "episode_{episode_index:06d}.mp4",
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    table = pq.read_table(V3 / DATA)
    frames, _ = decode_video(V3 / VIDEO)
    episodes, tasks = [], []
    for e in reader.episodes:
        rows = table.filter(pa.compute.equal(table.column("episode_index"), e.index))
        file = root / f"data/chunk-000/episode_{e.index:06d}.parquet"
        file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, file)
        start = round(e.videos["observation.images.top"][1] * 10)
        video = root / f"videos/chunk-000/observation.images.top/episode_{e.index:06d}.mp4"
        encode_video(video, frames[start : start + e.length], fps=10)
        episodes.append({"episode_index": e.index, "tasks": list(e.tasks), "length": e.length})
    tasks = [{"task_index": i, "task": t} for i, t in enumerate(reader.tasks)]
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps(t) + "\n" for t in tasks))
    return root


def test_the_v21_layout_reads_the_same(fixture_dataset: EpisodeDataset, tmp_path: Path) -> None:
    v21 = EpisodeDataset(_as_v21(tmp_path / "v21"))
    assert v21.meta.info["codebase_version"] == "v2.1"
    assert v21.spec == fixture_dataset.spec
    assert v21.episode_bounds() == fixture_dataset.episode_bounds()
    torch.testing.assert_close(v21.actions, fixture_dataset.actions, rtol=0, atol=0)
    torch.testing.assert_close(v21.columns["prompt"], fixture_dataset.columns["prompt"])
    diff = (v21.columns[CAMERA].float() - fixture_dataset.columns[CAMERA].float()).abs().mean()
    assert diff < 8  # re-encoded once more


# --- malformed datasets name their file -------------------------------------------------------


def _copy(tmp_path: Path) -> Path:
    return Path(shutil.copytree(V3, tmp_path / "broken"))


def _edit_info(root: Path, **changes: object) -> None:
    file = root / "meta/info.json"
    file.write_text(json.dumps(json.loads(file.read_text()) | changes))


def test_an_unknown_codebase_version_names_info_json(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    _edit_info(root, codebase_version="v9.0")
    with pytest.raises(
        DatasetError, match=r"meta/info\.json: unknown codebase_version 'v9\.0'"
    ) as err:
        EpisodeDataset(root)
    assert err.value.path == str(root / "meta/info.json")


def test_a_missing_column_names_the_data_file(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    table = pq.read_table(root / DATA)
    pq.write_table(table.drop_columns(["observation.state"]), root / DATA)
    with pytest.raises(DatasetError, match=r"lacks the column\(s\) \['observation.state'\]") as err:
        EpisodeDataset(root)
    assert err.value.path == str(root / DATA)


def test_a_video_shorter_than_its_episode_names_the_video(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    frames, _ = decode_video(root / VIDEO)
    encode_video(root / VIDEO, frames[:40], fps=10)  # the last episode needs 45
    with pytest.raises(DatasetError, match="video shorter than its episode: episode 2") as err:
        EpisodeDataset(root)
    assert err.value.path == str(root / VIDEO)


def test_mismatched_shapes_name_the_file(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [40]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetError, match=r"holds 468 values in 12 rows; meta/info\.json says shape \[40\]"
    ) as err:
        EpisodeDataset(root)
    assert err.value.path == str(root / DATA)
    info["features"]["observation.state"]["shape"] = [39]
    info["features"]["observation.images.top"]["shape"] = [32, 32, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetError, match=r"frames are 16x16 .*says observation\.images\.top is 32x32"
    ) as err:
        EpisodeDataset(root)
    assert err.value.path == str(root / VIDEO)


def test_rows_that_disagree_with_the_episode_table_name_the_data_file(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    table = pq.read_table(root / DATA)
    pq.write_table(table.slice(0, 40), root / DATA)  # episode 2 loses 5 frames
    with pytest.raises(DatasetError, match="episode 2 has 13 rows") as err:
        EpisodeDataset(root)
    assert err.value.path == str(root / DATA)


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling calls")
def test_encoding_leaves_the_calling_thread_s_scheduling_as_it_was(tmp_path: Path) -> None:
    """SVT-AV1, run as root (as CI and many robot computers run), puts the thread that opens
    an encoder into SCHED_FIFO 99 and leaves it there; every process that thread starts later
    inherits it. The encoder runs on a thread of its own here, so a failure cannot leak into
    the rest of the test process."""
    seen: dict[str, object] = {}

    def encode() -> None:
        seen["before"] = (os.sched_getscheduler(0), os.sched_getparam(0))
        seen["codec"] = encode_video(tmp_path / "v.mp4", np.zeros((4, 16, 16, 3), np.uint8), 10)
        seen["after"] = (os.sched_getscheduler(0), os.sched_getparam(0))

    thread = threading.Thread(target=encode)
    thread.start()
    thread.join(timeout=60)
    assert not thread.is_alive()
    assert seen["after"] == seen["before"], (seen["codec"], seen)
