import shutil
from pathlib import Path

import pytest

from geco_server.runtime.metadata import ModelMetadata
from geco_server.runtime.repository import RepositoryError, load_repository


@pytest.fixture()
def repo(tmp_path, tiny_checkpoint):
    for name in ("alpha", "beta"):
        shutil.copytree(tiny_checkpoint, tmp_path / name, ignore=shutil.ignore_patterns("train_*"))
    return tmp_path


def test_every_checkpoint_is_loaded_and_the_first_is_default(repo):
    repository = load_repository(repo)
    assert sorted(repository.policies) == ["alpha", "beta"]
    assert repository.default == "alpha"
    assert load_repository(repo, default="beta").default == "beta"
    meta = ModelMetadata.of("beta", repository.policies["beta"]).wire()
    assert meta["action_spec"]["horizon"] == 4
    assert [f["key"] for f in meta["observation_spec"]] == ["observation/state", "prompt"]


def test_a_corrupted_checkpoint_stops_the_start_naming_it(repo):
    (repo / "beta" / "model.safetensors").write_bytes(b"\x00" * 10)
    with pytest.raises(RepositoryError, match=r"'beta'.*model\.safetensors.*truncated"):
        load_repository(repo)
    repository = load_repository(repo, skip_bad=True)
    assert list(repository.policies) == ["alpha"]
    assert "model.safetensors" in repository.failed["beta"]


def test_missing_or_empty_repository_and_unknown_default(tmp_path, repo):
    with pytest.raises(RepositoryError, match="no such directory"):
        load_repository(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RepositoryError, match="no checkpoint folder"):
        load_repository(tmp_path / "empty")
    with pytest.raises(RepositoryError, match="'gamma' is not among"):
        load_repository(repo, default="gamma")


def test_the_bundled_model_repository_loads():
    repository = load_repository(Path(__file__).resolve().parents[3] / "models")
    assert "toy-multimodal" in repository.policies
    assert repository.policies["toy-multimodal"].cfg.ood.score_threshold is not None
