"""The allow-list decoder of LeRobot payloads, in process: what it admits and what it refuses.

The pickles are written by ``pickle.dumps`` of LeRobot's message classes
(``benchmarks/serving/lerobot_peer.py``), for both release lines' module names and numpy's
pickle spellings, as a stock client writes them; the hostile ones (``hostile.py``) must be
refused without running anything.
"""

from __future__ import annotations

import pickle
import pickletools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hostile import corpus, crafted

from benchmarks.serving.lerobot_peer import MODULES, installed
from geco_server.lerobot.decode import read_observation, read_policy_setup
from geco_server.lerobot.unpickler import RefusedPickle

pytestmark = pytest.mark.timeout(120)

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a.pos", "b.pos"]},
    "observation.images.cam": {
        "dtype": "image",
        "shape": (8, 8, 3),
        "names": ["height", "width", "channels"],
        "info": {"video.is_depth_map": False},
    },
}


def observation_bytes(module: str, protocol: int = 4, **values: object) -> bytes:
    with installed() as modules:
        cls = modules[module].TimedObservation
        raw = {"a.pos": 0.5, "b.pos": np.float32(-1.25), "cam": np.arange(192, dtype=np.uint8)}
        raw["cam"] = raw["cam"].reshape(8, 8, 3)  # type: ignore[union-attr]
        raw.update(values)
        raw["task"] = "close the drawer"
        return pickle.dumps(cls(1.5, 7, raw, must_go=True), protocol=protocol)


def setup_bytes(module: str, **changes: object) -> bytes:
    with installed() as modules:
        fields: dict[str, object] = {
            "policy_type": "act",
            "pretrained_name_or_path": "geco-metaworld-mt10",
            "lerobot_features": FEATURES,
            "actions_per_chunk": 8,
            **changes,
        }
        cfg = modules[module].RemotePolicyConfig(**fields)
        return pickle.dumps(cfg)


@pytest.mark.parametrize("module", MODULES)
def test_policy_setup_of_both_release_lines(module: str) -> None:
    setup = read_policy_setup(setup_bytes(module, rename_map={"a": "b"}))
    assert setup.helpers == module
    assert (setup.policy_type, setup.model, setup.actions_per_chunk) == (
        "act",
        "geco-metaworld-mt10",
        8,
    )
    assert setup.features["observation.state"].names == ("a.pos", "b.pos")
    assert setup.features["observation.images.cam"].shape == (8, 8, 3)
    assert setup.rename_map == {"a": "b"}


@pytest.mark.parametrize("protocol", [2, 4, 5])
@pytest.mark.parametrize("module", MODULES)
def test_observation_with_numpy_arrays_and_scalars(module: str, protocol: int) -> None:
    obs = read_observation(observation_bytes(module, protocol))
    assert (obs.timestamp, obs.timestep, obs.must_go) == (1.5, 7, True)
    assert obs.values["a.pos"] == 0.5 and obs.values["b.pos"] == -1.25
    frame = obs.values["cam"]
    assert frame.dtype == np.uint8 and frame.shape == (8, 8, 3)
    assert np.array_equal(frame.ravel(), np.arange(192, dtype=np.uint8))
    assert obs.values["task"] == "close the drawer"


def test_numpy_1_spelling_of_the_reconstructors() -> None:
    data = observation_bytes(MODULES[0], protocol=2)
    assert b"numpy._core.multiarray" in data  # numpy 2 writes _core; numpy 1 wrote core
    old = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert read_observation(old).values["b.pos"] == -1.25


def test_big_endian_and_fortran_arrays() -> None:
    image = np.asfortranarray(np.arange(24, dtype=">f4").reshape(2, 3, 4))
    obs = read_observation(observation_bytes(MODULES[0], 4, depth=image))
    assert np.array_equal(obs.values["depth"], image) and obs.values["depth"].dtype == np.float32


@pytest.mark.parametrize(
    "value",
    [np.array(["a"], dtype=object), np.zeros(2, dtype="U3"), np.zeros(1, dtype=[("a", "f4")])],
    ids=["object", "unicode", "structured"],
)
def test_non_numeric_arrays_are_refused(value: np.ndarray) -> None:
    with pytest.raises(RefusedPickle):
        read_observation(observation_bytes(MODULES[0], 4, bad=value))


def test_a_tensor_in_an_observation_is_refused() -> None:
    """torch pickles a tensor through torch.storage._load_from_bytes, a nested unrestricted
    load: refused by name (the stock client sends numpy and floats, never tensors)."""
    torch = pytest.importorskip("torch")
    with pytest.raises(RefusedPickle, match="torch") as info:
        read_observation(observation_bytes(MODULES[0], 4, bad=torch.zeros(3)))
    assert info.value.reason == "global"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"actions_per_chunk": "8"}, "actions_per_chunk"),
        ({"lerobot_features": {}}, "lerobot_features"),
        ({"lerobot_features": {"observation.state": {"dtype": "float32", "shape": "2"}}}, "shape"),
        ({"rename_map": {"a": 1}}, "rename_map"),
        ({"pretrained_name_or_path": ""}, "pretrained_name_or_path"),
    ],
)
def test_bad_policy_setup_fields_are_named(change: dict[str, object], message: str) -> None:
    with pytest.raises(RefusedPickle, match=message):
        read_policy_setup(setup_bytes(MODULES[0], **change))


def test_a_setup_is_not_an_observation() -> None:
    with pytest.raises(RefusedPickle, match="TimedObservation"):
        read_observation(setup_bytes(MODULES[0]))


def test_an_unrestricted_load_of_the_payloads_would_run_them(tmp_path: Path) -> None:
    """The corpus is really hostile: plain pickle.loads of its os.system case creates the
    canary (in a child process), the allow-list does not."""
    canary = tmp_path / "canary"
    name, payload = next(c for c in crafted(canary) if c[0] == "os.system (GLOBAL)")
    with open(tmp_path / "dis.txt", "w") as listing:
        pickletools.dis(payload, out=listing)  # well-formed
    with pytest.raises(RefusedPickle):
        read_observation(payload)
    assert not canary.exists()
    code = "import pickle, sys; pickle.loads(sys.stdin.buffer.read())"
    subprocess.run([sys.executable, "-c", code], input=payload, check=True, timeout=30)
    assert canary.exists(), name


def test_hostile_corpus_is_refused_and_runs_nothing(tmp_path: Path) -> None:
    canary = tmp_path / "canary"
    cases = corpus(observation_bytes(MODULES[0], 2), canary, 1000)
    cases += corpus(setup_bytes(MODULES[0]), canary, 300, seed=1)
    refused = 0
    for name, payload in cases:
        for reader in (read_observation, read_policy_setup):
            try:
                reader(payload)
            except RefusedPickle:
                refused += 1
            except Exception as exc:  # any other escape is the failure
                pytest.fail(f"{name}: {type(exc).__name__} escaped the decoder: {exc}")
        assert not canary.exists(), f"{name} ran code"
    assert refused >= len(cases)  # each case is refused by one reader at least
