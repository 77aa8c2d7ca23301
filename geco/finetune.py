"""Fine-tuning a checkpoint into a GeCO field.

- Plug-and-play (paper §3.5), from a rectified-flow checkpoint: the time-conditioned backbone is
  kept as it is, with its time input fixed at t = 0 — the clean-action end of our
  rectified-flow convention, where its velocity ``ε − a`` already points the way GeCO's
  restoring field does — and trained on the GeCO objective from its weights.
- Warm-start fine-tuning, from a GeCO checkpoint: the same field trained on, besides x_γ, the
  iterates a replanning robot's warm calls start from (``ObjectiveConfig.warm_fraction``), so
  that a warm call lands in one step; everything else in the checkpoint (sampler, OOD
  settings, prompts, normalisation) is kept.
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


def warm_finetune_config(
    geco: GeCOConfig,
    warm_fraction: float,
    warm_noise: tuple[float, float] | None = None,
    source: object = None,
) -> GeCOConfig:
    if geco.objective.kind != "geco":
        raise CheckpointError(
            source or geco.name,
            f"warm-start fine-tuning needs a GeCO checkpoint, got objective "
            f"{geco.objective.kind!r}",
        )
    objective: dict[str, object] = {"warm_fraction": warm_fraction}
    if warm_noise is not None:
        objective["warm_noise"] = warm_noise
    # Training overwrites data, steps, seed, loss and revision: keep the base run's as base_*.
    base = {f"base_{k}": v for k, v in geco.provenance.items() if not k.startswith("base_")}
    return replace(
        geco,
        objective=objective,
        # A field tuned on warm iterates is meant to be called warm: its metadata says so.
        replanning={"mode": "warm" if warm_fraction > 0 else geco.replanning.mode},
        provenance={**base, "finetuned_from": str(source or geco.name)},
    )


def finetune(
    checkpoint: str | os.PathLike[str],
    dataset: EpisodeDataset,
    output: str | os.PathLike[str],
    train: TrainConfig,
    scale: float = 4.0,
    alpha: float = 0.8,
    resume: bool = False,
    warm_fraction: float | None = None,
    warm_noise: tuple[float, float] | None = None,
) -> Path:
    """Plug-and-play from a rectified-flow ``checkpoint`` (``scale``, ``alpha``: its GeCO
    objective), or warm-start fine-tuning of a GeCO one (``warm_fraction``, default 0.5)."""
    source_cfg, source_model = load_model(checkpoint)
    if source_cfg.objective.kind == "rf":
        cfg = plug_and_play_config(source_cfg, scale, alpha, source=checkpoint)
        if warm_fraction:
            cfg = replace(cfg, objective={"warm_fraction": warm_fraction})
    else:
        fraction = 0.5 if warm_fraction is None else warm_fraction
        cfg = warm_finetune_config(source_cfg, fraction, warm_noise, source=checkpoint)
    trainer = Trainer(cfg, train, dataset, output, init_weights=source_model.state_dict())
    return trainer.run(resume=resume)
