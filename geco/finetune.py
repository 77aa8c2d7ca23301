"""Plug-and-play (paper §3.5): fine-tune a rectified-flow checkpoint into a GeCO field.

The time-conditioned backbone is kept as it is, with its time input fixed at t = 0 — the
clean-action end of our rectified-flow convention, where its velocity ``ε − a`` already points
the way GeCO's restoring field does — and trained on the GeCO objective from its weights.
"""

from __future__ import annotations

import os
from pathlib import Path

from geco.checkpoint import load_model
from geco.config import GeCOConfig, ObjectiveConfig, replace
from geco.data import EpisodeDataset
from geco.errors import CheckpointError
from geco.training import TrainConfig, Trainer


def plug_and_play_config(
    rf: GeCOConfig, scale: float = 4.0, alpha: float = 0.8, source: object = None
) -> GeCOConfig:
    if rf.objective.kind != "rf" or not rf.network.time_conditioning:
        raise CheckpointError(
            source or rf.name,
            f"plug-and-play needs a rectified-flow checkpoint, got objective {rf.objective.kind!r}",
        )
    return replace(
        rf,
        objective=ObjectiveConfig(kind="geco", scale=scale, alpha=alpha, fixed_time=0.0),
        name=f"{rf.name}-geco",
        ood={"score_threshold": None, "calibration": {}},
        provenance={**rf.provenance, "finetuned_from": rf.name},
    )


def finetune(
    rf_checkpoint: str | os.PathLike[str],
    dataset: EpisodeDataset,
    output: str | os.PathLike[str],
    train: TrainConfig,
    scale: float = 4.0,
    alpha: float = 0.8,
    resume: bool = False,
) -> Path:
    rf_cfg, rf_model = load_model(rf_checkpoint)
    cfg = plug_and_play_config(rf_cfg, scale, alpha, source=rf_checkpoint)
    trainer = Trainer(cfg, train, dataset, output, init_weights=rf_model.state_dict())
    return trainer.run(resume=resume)
