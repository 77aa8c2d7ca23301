"""Shared, cheap fixtures: a toy dataset, a tiny model config and a tiny trained checkpoint.

All three are session-scoped and built once. Treat them as read-only: a test that changes a
checkpoint (calibration, damage) copies ``tiny_checkpoint`` into its own ``tmp_path`` first
(``shutil.copytree``); ``tiny_config`` is a frozen ``GeCOConfig`` (derive variants with
``model_copy``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from geco.config import EncoderConfig, GeCOConfig, MLPConfig
from geco.data import EpisodeDataset
from geco.recipe import config_for_dataset
from geco.toy import make_toy_dataset
from geco.training import TrainConfig, Trainer

# Small tensors: more threads only add scheduling overhead, and CI runners have few cores.
torch.set_num_threads(2)

#: The settings ``tiny_checkpoint`` is trained with.
TINY_TRAIN = TrainConfig(steps=5, batch_size=16, progress=False, save_every=100)


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The toy multimodal dataset folder: 3 labels x 16 episodes x 4 steps, state + prompt."""
    return make_toy_dataset(
        tmp_path_factory.mktemp("data") / "toy", episodes_per_label=16, with_prompt=True
    )


@pytest.fixture(scope="session")
def tiny_config(toy_dataset: Path) -> GeCOConfig:
    """A GeCO config for ``toy_dataset`` with a 1-block, 32-wide MLP, E = 16, T_a = 4."""
    return config_for_dataset(
        EpisodeDataset(toy_dataset),
        network=MLPConfig(hidden_dim=32, depth=1),
        encoder=EncoderConfig(embed_dim=16),
        horizon=4,
        steps_per_call=2,
    )


@pytest.fixture(scope="session")
def tiny_checkpoint(
    tmp_path_factory: pytest.TempPathFactory, toy_dataset: Path, tiny_config: GeCOConfig
) -> Path:
    """A checkpoint folder of ``tiny_config`` trained for 5 steps on ``toy_dataset``.

    Shared by the whole session: copy it before writing into it.
    """
    output = tmp_path_factory.mktemp("checkpoints") / "tiny"
    return Trainer(tiny_config, TINY_TRAIN, EpisodeDataset(toy_dataset), output).run()
