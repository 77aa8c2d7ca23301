"""A shift benchmark's calibration, served: the checkpoint's config and card with the contrast
score, its per-call thresholds (cold and warm) and the episode test (``geco ood --write``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import cast

from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.config import (
    CallKind,
    ContrastScore,
    EpisodeTestConfig,
    GeCOConfig,
    OODConfig,
    Standardisation,
    replace,
)
from geco.sim.shift_detection import CALIBRATION_SEED, ServedCalibration, ShiftSettings
from geco.sim.traced_signals import EARLY_STEP
from geco_client import episode as episodic


def episode_config(test: episodic.EpisodeTest) -> EpisodeTestConfig:
    def std(s: tuple[float, float]) -> Standardisation:
        return Standardisation(mean=s[0], std=s[1])

    return EpisodeTestConfig(
        threshold=test.threshold,
        drift=test.drift,
        transform="log" if test.transform == "log" else "identity",
        kinds={_kind(k): std(s) for k, s in test.kinds.items()},
        prompts={
            p: {_kind(k): std(s) for k, s in kinds.items()} for p, kinds in test.prompts.items()
        },
        budget=test.budget,
        calibration={str(k): v for k, v in test.calibration.items()},
    )


def _kind(name: str) -> CallKind:
    if name not in episodic.CALL_KINDS:
        raise ValueError(f"unknown call kind {name!r}")
    return cast(CallKind, name)


def served_ood(
    base: OODConfig,
    contrast: ContrastScore,
    threshold: float,
    episode: EpisodeTestConfig | None,
    provenance: dict[str, float | int | str],
) -> OODConfig:
    """An ``OODConfig`` serving the contrast with its per-call threshold (and the episode
    test, carried by the cold config, which the metadata serves)."""
    return base.model_copy(
        update={
            "detector": "score",
            "score_threshold": threshold,
            "contrast": contrast,
            "episode": episode,
            "calibration": provenance,
        }
    )


def served_config(cfg: GeCOConfig, served: ServedCalibration, s: ShiftSettings) -> GeCOConfig:
    """The checkpoint's config serving the calibrated contrast, flags and episode test."""
    provenance: dict[str, float | int | str] = {
        "quantile": s.quantile,
        "data": "meta-world warm rollouts (contrast): " + ",".join(s.id_tasks),
        "episodes_per_task": s.calibration_episodes,
        "seed": CALIBRATION_SEED,
    }
    test = episodic.EpisodeTest.from_wire(served.episode)
    ood = served_ood(
        cfg.ood, served.contrast_cold, served.cold_threshold, episode_config(test), provenance
    )
    ws = cfg.sampler.warm_start
    warm_ood = served_ood(
        ws.ood or OODConfig(), served.contrast_warm, served.warm_threshold, None, provenance
    )
    warm_start = ws.model_copy(
        update={
            "ood_score": "contrast",
            "ood": warm_ood,
            "probe": ws.probe.model_copy(update={"max_steps": EARLY_STEP + 1, "tolerance": 0.0}),
        }
    )
    return replace(cfg, ood=ood, sampler=cfg.sampler.model_copy(update={"warm_start": warm_start}))


def write_served(path: str | os.PathLike[str], served: ServedCalibration, s: ShiftSettings) -> None:
    """Rewrite the checkpoint at ``path`` to serve ``served`` (its card kept when it has one)."""
    cfg = served_config(load_config(path), served, s)
    card = Path(path) / "README.md"
    text = card.read_text() if card.is_file() else model_card(cfg)
    save_checkpoint(path, cfg, load_state_dict(path), text)
