import json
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


def test_the_bundled_mt10_model_serves_its_ood_calibration():
    """Metadata carries the contrast score, the per-call rate and the episode test, on the
    map (WebSocket, HTTP, gRPC's json) and OIP's properties."""
    from geco_client.episode import EpisodeTest
    from geco_server.oip.metadata import model_properties

    models = Path(__file__).resolve().parents[3] / "models"
    repository = load_repository(models)
    policy = repository.policies["geco-metaworld-mt10"]
    meta = ModelMetadata.of("geco-metaworld-mt10", policy)
    ood = meta.wire()["ood"]
    assert ood["score"] == "contrast" and ood["call_false_alarm_rate"] == pytest.approx(0.1)
    test = EpisodeTest.from_wire(ood["episode"])
    assert test.threshold == policy.cfg.ood.episode.threshold and test.budget == 0.05
    assert set(test.prompts) == set(policy.cfg.observation.prompts)
    properties = model_properties(policy)
    assert properties["ood_score"] == "contrast"
    assert EpisodeTest.from_wire(json.loads(properties["ood_episode_test"])) == test
    # It was fine-tuned for warm replanning, and says so with the kinds its test knows.
    replanning = meta.wire()["replanning"]
    assert replanning["mode"] == "warm" and replanning["steps_per_call"] == 8
    assert replanning["calibrated_kinds"] == list(test.calibrated_kinds)
    assert properties["replanning_mode"] == "warm"
    assert properties["replanning_calibrated_kinds"] == ",".join(test.calibrated_kinds)
    # A model without a calibrated episode test says so.
    toy = ModelMetadata.of("toy-multimodal", repository.policies["toy-multimodal"]).wire()
    assert toy["ood"]["episode"] is None and toy["ood"]["score"] == "norm"
    assert toy["replanning"] == {"mode": "cold", "steps_per_call": 4, "calibrated_kinds": []}
