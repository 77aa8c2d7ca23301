"""Observation validation names the offending key; images and prompts reach every backbone."""

import numpy as np
import pytest

from geco.config import DiT1dConfig, EncoderConfig, MLPConfig, UNet1dConfig
from geco.data import EpisodeDataset
from geco.errors import ObservationError
from geco.policy import GeCOPolicy, PolicyRequest
from geco.recipe import config_for_dataset
from geco.toy import IMAGE_KEY, PROMPT_KEY, STATE_KEY, label_image, label_state, make_toy_dataset
from geco.training import TrainConfig, Trainer


@pytest.fixture(scope="module")
def multimodal(tmp_path_factory):
    root = tmp_path_factory.mktemp("multimodal")
    return EpisodeDataset(
        make_toy_dataset(root / "data", episodes_per_label=4, with_prompt=True, with_image=True)
    )


def _policy(dataset, network, folder):
    cfg = config_for_dataset(
        dataset,
        network=network,
        encoder=EncoderConfig(embed_dim=16, image_channels=(8, 16)),
        horizon=4,
        steps_per_call=2,
    )
    train = TrainConfig(steps=3, batch_size=8, progress=False, save_every=100)
    Trainer(cfg, train, dataset, folder).run()
    return GeCOPolicy.from_checkpoint(folder)


def _obs(label=0):
    return {
        STATE_KEY: label_state(label, 3),
        IMAGE_KEY: label_image(label, 3),
        PROMPT_KEY: f"go to target {label}",
    }


@pytest.fixture(scope="module")
def policy(multimodal, tmp_path_factory):
    return _policy(multimodal, MLPConfig(hidden_dim=32, depth=1), tmp_path_factory.mktemp("mlp"))


@pytest.mark.parametrize(
    "network",
    [UNet1dConfig(channels=(16, 32)), DiT1dConfig(d_model=32, n_heads=4, depth=1)],
    ids=["unet1d", "dit1d"],
)
def test_state_image_and_prompt_through_each_backbone(multimodal, tmp_path, network):
    policy = _policy(multimodal, network, tmp_path)
    outs = policy.infer([PolicyRequest(_obs(i), seed=i, max_steps=3) for i in range(3)])
    assert all(o.actions.shape == (4, 2) and 1 <= o.nfe <= 3 for o in outs)
    assert policy.model.encoder.num_tokens == 3


CASES = [
    ("missing state", lambda o: o.pop(STATE_KEY), STATE_KEY, "missing"),
    ("missing prompt", lambda o: o.pop(PROMPT_KEY), PROMPT_KEY, "missing"),
    ("state wrong shape", lambda o: o.update({STATE_KEY: np.zeros(3)}), STATE_KEY, "shape"),
    ("state NaN", lambda o: o.update({STATE_KEY: np.array([np.nan, 0])}), STATE_KEY, "NaN"),
    ("state Inf", lambda o: o.update({STATE_KEY: np.array([np.inf, 0])}), STATE_KEY, "Inf"),
    ("state a string", lambda o: o.update({STATE_KEY: "0,0"}), STATE_KEY, "string"),
    (
        "state object dtype",
        lambda o: o.update({STATE_KEY: np.array([object(), 1], dtype=object)}),
        STATE_KEY,
        "dtype",
    ),
    ("state complex", lambda o: o.update({STATE_KEY: np.array([1j, 0])}), STATE_KEY, "dtype"),
    (
        "image float",
        lambda o: o.update({IMAGE_KEY: np.zeros((16, 16, 3), np.float32)}),
        IMAGE_KEY,
        "uint8",
    ),
    (
        "image CHW",
        lambda o: o.update({IMAGE_KEY: np.zeros((3, 16, 16), np.uint8)}),
        IMAGE_KEY,
        "shape",
    ),
    (
        "image out of range",
        lambda o: o.update({IMAGE_KEY: np.full((16, 16, 3), 300, np.int32)}),
        IMAGE_KEY,
        "uint8",
    ),
    ("prompt not a string", lambda o: o.update({PROMPT_KEY: 5}), PROMPT_KEY, "string"),
    ("prompt not UTF-8", lambda o: o.update({PROMPT_KEY: b"\xff\xfe"}), PROMPT_KEY, "UTF-8"),
    ("prompt too long", lambda o: o.update({PROMPT_KEY: "x" * 5000}), PROMPT_KEY, "characters"),
]


@pytest.mark.parametrize(
    ("damage", "key", "words"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_observations_are_refused_naming_the_key(policy, damage, key, words):
    obs = _obs()
    damage(obs)
    with pytest.raises(ObservationError, match=words) as info:
        policy.infer([PolicyRequest(obs, seed=0)])
    assert info.value.key == key
    assert repr(key) in str(info.value)


def test_lenient_where_it_is_harmless(policy):
    obs = _obs()
    obs[STATE_KEY] = [1.0, 0.0]  # a list, float64 → cast
    obs[IMAGE_KEY] = label_image(0, 3).astype(np.int64)  # integer pixels in range → cast
    obs[PROMPT_KEY] = b"go to target 0"  # bytes that are UTF-8
    obs["observation/wrist_image"] = np.zeros((4, 4, 3), np.uint8)  # extra keys are ignored
    (out,) = policy.infer([PolicyRequest(obs, seed=0, max_steps=2)])
    assert out.actions.dtype == np.float32 and out.actions.shape == (4, 2)
