"""Episode datasets: the writer/reader round trip, end-padded chunks, and refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file

from geco.config import ObservationFeature
from geco.data import DATA_FILE, META_FILE, DatasetWriter, EpisodeDataset
from geco.errors import DatasetError, GeCOError
from geco.toy import IMAGE_KEY, PROMPT_KEY, STATE_KEY, make_toy_dataset

STATE = ObservationFeature(key="observation/state", kind="state", dtype="float32", shape=(3,))
IMAGE = ObservationFeature(key="observation/image", kind="image", dtype="uint8", shape=(4, 5, 3))
PROMPT = ObservationFeature(key="prompt", kind="prompt", dtype="string", shape=())
FEATURES = (STATE, IMAGE, PROMPT)


def _episode(length: int, start: float, prompt: str) -> tuple[dict[str, object], np.ndarray]:
    """Observations and actions whose values encode (episode start, step) so rows are traceable."""
    steps = np.arange(length, dtype=np.float32)
    actions = np.stack([start + steps, 10 * (start + steps)], axis=1)  # [L, 2]
    state = np.stack([start + steps] * 3, axis=1)  # [L, 3]
    image = np.zeros((length, *IMAGE.shape), dtype=np.uint8)
    image[:, 0, 0, 0] = (start + steps).astype(np.uint8)
    image[:, 1, 2, 1] = 255
    return {STATE.key: state, IMAGE.key: image, PROMPT.key: prompt}, actions


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Episode 0: actions (1, 10), (2, 20), (3, 30); episode 1: (4, 40), (5, 50)."""
    writer = DatasetWriter(FEATURES, action_dim=2)
    writer.add_episode(*_episode(3, 1.0, "pick"))
    writer.add_episode(*_episode(2, 4.0, "place"))
    return writer.save(tmp_path_factory.mktemp("data") / "two", info={"source": "test"})


# --- round trip -------------------------------------------------------------------------------


def test_round_trip_shapes_prompts_and_episode_ends(two_episodes: Path) -> None:
    ds = EpisodeDataset(two_episodes)
    assert len(ds) == 5
    assert ds.path == two_episodes
    assert ds.meta.features == FEATURES
    assert ds.meta.action_dim == 2
    assert ds.meta.num_episodes == 2 and ds.meta.num_steps == 5
    assert ds.meta.prompts == ("pick", "place")
    assert ds.meta.info == {"source": "test"}
    assert ds.spec.features == FEATURES and ds.spec.prompts == ("pick", "place")

    assert ds.actions.dtype == torch.float32 and ds.actions.shape == (5, 2)
    assert ds.actions[:, 0].tolist() == [1, 2, 3, 4, 5]
    assert ds.columns[STATE.key].dtype == torch.float32
    assert ds.columns[STATE.key].shape == (5, 3)
    assert ds.columns[IMAGE.key].shape == (5, 4, 5, 3)
    assert ds.columns[PROMPT.key].tolist() == [0, 0, 0, 1, 1]
    assert ds.episode_end.tolist() == [3, 3, 3, 5, 5]
    assert ds.episode_bounds() == [(0, 3), (3, 5)]

    stored = load_file(str(two_episodes / DATA_FILE))
    assert stored["episode_ends"].tolist() == [3, 5]
    assert stored["episode_ends"].dtype == np.int64
    assert stored["prompt_index"].dtype == np.int64
    meta = json.loads((two_episodes / META_FILE).read_text())
    assert meta["format"] == "geco-dataset" and meta["format_version"] == 1


def test_observations_index_rows(two_episodes: Path) -> None:
    ds = EpisodeDataset(two_episodes)
    obs = ds.observations(torch.tensor([4, 0]))
    assert obs[STATE.key].tolist() == [[5.0] * 3, [1.0] * 3]
    assert obs[PROMPT.key].tolist() == [1, 0]
    assert ds.state_arrays().keys() == {STATE.key}
    np.testing.assert_array_equal(ds.state_arrays()[STATE.key][:, 0], [1, 2, 3, 4, 5])


def test_images_are_stored_and_returned_as_uint8(two_episodes: Path) -> None:
    stored = load_file(str(two_episodes / DATA_FILE))
    assert stored[IMAGE.key].dtype == np.uint8
    ds = EpisodeDataset(two_episodes)
    images = ds.observations(torch.arange(5))[IMAGE.key]
    assert images.dtype == torch.uint8
    assert images.shape == (5, 4, 5, 3)
    assert images[:, 0, 0, 0].tolist() == [1, 2, 3, 4, 5]
    assert images[:, 1, 2, 1].tolist() == [255] * 5
    assert int(images.sum()) == 15 + 255 * 5  # nothing else set


def test_toy_dataset_layout(toy_dataset: Path) -> None:
    ds = EpisodeDataset(toy_dataset)
    assert len(ds) == 3 * 16 * 4
    assert [f.key for f in ds.meta.features] == [STATE_KEY, PROMPT_KEY]
    assert ds.meta.prompts == tuple(f"go to target {label}" for label in range(3))
    assert ds.episode_bounds()[:2] == [(0, 4), (4, 8)]


def test_toy_dataset_with_image(tmp_path: Path) -> None:
    ds = EpisodeDataset(make_toy_dataset(tmp_path / "toy", episodes_per_label=2, with_image=True))
    assert ds.columns[IMAGE_KEY].dtype == torch.uint8
    assert ds.columns[IMAGE_KEY].shape == (3 * 2 * 4, 16, 16, 3)


# --- chunks -----------------------------------------------------------------------------------


def test_chunks_pad_with_the_episode_last_action_and_stay_inside_it(two_episodes: Path) -> None:
    ds = EpisodeDataset(two_episodes)
    chunks = ds.chunks(torch.arange(5), horizon=4)
    assert chunks.shape == (5, 4, 2)
    expected_first = [
        [1, 2, 3, 3],  # episode 0, padded with its last action 3
        [2, 3, 3, 3],
        [3, 3, 3, 3],
        [4, 5, 5, 5],  # episode 1 never sees episode 0 and vice versa
        [5, 5, 5, 5],
    ]
    assert chunks[..., 0].tolist() == expected_first
    assert torch.equal(chunks[..., 1], 10 * chunks[..., 0])


@pytest.mark.parametrize("horizon", [1, 2, 3, 7])
def test_chunks_never_cross_episodes(two_episodes: Path, horizon: int) -> None:
    ds = EpisodeDataset(two_episodes)
    index = torch.tensor([2, 0, 4, 3, 1, 2])  # any order, repeats allowed
    chunks = ds.chunks(index, horizon)
    assert chunks.shape == (6, horizon, 2)
    ends = {0: 3, 1: 3, 2: 3, 3: 5, 4: 5}
    for row, i in enumerate(index.tolist()):
        expected = [min(i + k, ends[i] - 1) + 1 for k in range(horizon)]
        assert chunks[row, :, 0].tolist() == expected


def test_a_one_step_episode_repeats_its_only_action(tmp_path: Path) -> None:
    writer = DatasetWriter((STATE,), action_dim=2)
    for start in (1.0, 2.0, 3.0):
        obs, actions = _episode(1, start, "unused")
        writer.add_episode({STATE.key: obs[STATE.key]}, actions)
    ds = EpisodeDataset(writer.save(tmp_path / "ones"))
    assert ds.chunks(torch.arange(3), 3)[..., 0].tolist() == [[1] * 3, [2] * 3, [3] * 3]


# --- the writer's refusals --------------------------------------------------------------------


def _good() -> tuple[dict[str, object], np.ndarray]:
    return _episode(3, 1.0, "pick")


def _with(key: str, value: object) -> tuple[dict[str, object], np.ndarray]:
    obs, actions = _good()
    return {**obs, key: value}, actions


WRONG_SHAPES = {
    "actions of the wrong dim": lambda: (_good()[0], np.zeros((3, 3), np.float32)),
    "actions one-dimensional": lambda: (_good()[0], np.zeros(3, np.float32)),
    "actions three-dimensional": lambda: (_good()[0], np.zeros((3, 2, 1), np.float32)),
    "no steps": lambda: (
        {STATE.key: np.zeros((0, 3)), IMAGE.key: np.zeros((0, 4, 5, 3)), PROMPT.key: "p"},
        np.zeros((0, 2), np.float32),
    ),
    "state of the wrong width": lambda: _with(STATE.key, np.zeros((3, 2), np.float32)),
    "state of the wrong length": lambda: _with(STATE.key, np.zeros((4, 3), np.float32)),
    "image of the wrong size": lambda: _with(IMAGE.key, np.zeros((3, 5, 4, 3), np.uint8)),
    "image channels first": lambda: _with(IMAGE.key, np.zeros((3, 3, 4, 5), np.uint8)),
    "image missing the step axis": lambda: _with(IMAGE.key, np.zeros((4, 5, 3), np.uint8)),
}


@pytest.mark.parametrize("case", sorted(WRONG_SHAPES))
def test_writer_refuses_wrong_shapes(case: str) -> None:
    writer = DatasetWriter(FEATURES, action_dim=2)
    with pytest.raises(ValueError, match=r"expected|must be"):
        writer.add_episode(*WRONG_SHAPES[case]())


def test_a_refused_episode_leaves_the_writer_unchanged(tmp_path: Path) -> None:
    writer = DatasetWriter(FEATURES, action_dim=2)
    writer.add_episode(*_good())
    with pytest.raises(ValueError):
        writer.add_episode(*_with(IMAGE.key, np.zeros((3, 5, 4, 3), np.uint8)))
    writer.add_episode(*_episode(2, 4.0, "place"))
    ds = EpisodeDataset(writer.save(tmp_path / "ds"))
    assert ds.episode_bounds() == [(0, 3), (3, 5)]
    assert ds.columns[STATE.key].shape == (5, 3)


def test_writer_refuses_to_save_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no episodes"):
        DatasetWriter(FEATURES, action_dim=2).save(tmp_path / "empty")
    assert not (tmp_path / "empty").exists()


# --- the reader's refusals --------------------------------------------------------------------


def test_missing_folder_raises_dataset_error_naming_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(DatasetError, match="missing") as info:
        EpisodeDataset(missing)
    assert info.value.path == str(missing / META_FILE)
    assert str(missing / META_FILE) in str(info.value)
    assert isinstance(info.value, GeCOError)


@pytest.mark.parametrize("name", [META_FILE, DATA_FILE])
def test_missing_file_raises_dataset_error_naming_it(
    name: str, tmp_path: Path, toy_dataset: Path
) -> None:
    folder = tmp_path / "ds"
    folder.mkdir()
    for file in (META_FILE, DATA_FILE):
        if file != name:
            (folder / file).write_bytes((toy_dataset / file).read_bytes())
    with pytest.raises(DatasetError, match="missing") as info:
        EpisodeDataset(folder)
    assert info.value.path == str(folder / name)


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for file in (META_FILE, DATA_FILE):
        (dst / file).write_bytes((src / file).read_bytes())
    return dst


def _rewrite_data(folder: Path, edit) -> None:  # type: ignore[no-untyped-def]
    arrays = {k: v.copy() for k, v in load_file(str(folder / DATA_FILE)).items()}
    edit(arrays)
    save_file(arrays, str(folder / DATA_FILE))


MALFORMED = {
    "dataset.json not JSON": (lambda f: (f / META_FILE).write_text("{"), META_FILE),
    "dataset.json unknown field": (
        lambda f: (f / META_FILE).write_text(
            json.dumps({**json.loads((f / META_FILE).read_text()), "extra": 1})
        ),
        META_FILE,
    ),
    "dataset.json unknown version": (
        lambda f: (f / META_FILE).write_text(
            json.dumps({**json.loads((f / META_FILE).read_text()), "format_version": 7})
        ),
        META_FILE,
    ),
    "data.safetensors truncated": (
        lambda f: (f / DATA_FILE).write_bytes((f / DATA_FILE).read_bytes()[:100]),
        DATA_FILE,
    ),
    "episode_ends disagree": (
        lambda f: _rewrite_data(f, lambda a: a.update(episode_ends=a["episode_ends"][:-1])),
        DATA_FILE,
    ),
    "feature tensor missing": (
        lambda f: _rewrite_data(f, lambda a: a.pop("prompt_index")),
        DATA_FILE,
    ),
    "actions tensor missing": (
        lambda f: _rewrite_data(f, lambda a: a.pop("actions")),
        DATA_FILE,
    ),
    "episode_ends tensor missing": (
        lambda f: _rewrite_data(f, lambda a: a.pop("episode_ends")),
        DATA_FILE,
    ),
    "feature tensor short": (
        lambda f: _rewrite_data(f, lambda a: a.update({STATE_KEY: a[STATE_KEY][:-1]})),
        DATA_FILE,
    ),
}


MALFORMED_CASES = sorted(MALFORMED)


@pytest.mark.parametrize("case", MALFORMED_CASES)
def test_malformed_dataset_raises_dataset_error_naming_the_file(
    case: str, tmp_path: Path, toy_dataset: Path
) -> None:
    damage, name = MALFORMED[case]
    folder = _copy(toy_dataset, tmp_path / "ds")
    damage(folder)
    with pytest.raises(DatasetError) as info:
        EpisodeDataset(folder)
    assert info.value.path == str(folder / name)
    assert str(info.value).startswith(str(folder / name) + ": ")
