"""Calibrate a checkpoint's OOD thresholds on held-out in-distribution episodes."""

from __future__ import annotations

import os

import numpy as np
import torch

from geco.checkpoint import load_state_dict, model_card, save_checkpoint
from geco.config import replace
from geco.data import EpisodeDataset
from geco.ood import calibrate
from geco.policy import GeCOPolicy, PolicyRequest


def dataset_requests(dataset: EpisodeDataset, max_calls: int, seed: int) -> list[PolicyRequest]:
    """Up to ``max_calls`` planning calls drawn uniformly from the dataset's steps."""
    rng = np.random.default_rng(seed)
    count = min(max_calls, len(dataset))
    index = torch.from_numpy(np.sort(rng.choice(len(dataset), size=count, replace=False)))
    raw = dataset.observations(index)
    prompts = dataset.meta.prompts
    requests = []
    for row in range(count):
        obs: dict[str, object] = {}
        for feature in dataset.meta.features:
            value = raw[feature.key][row]
            obs[feature.key] = prompts[int(value)] if feature.kind == "prompt" else value.numpy()
        requests.append(PolicyRequest(obs, seed=seed + row))
    return requests


def calibrate_checkpoint(
    path: str | os.PathLike[str],
    dataset: EpisodeDataset,
    quantile: float = 0.9,
    max_calls: int = 512,
    batch_size: int = 64,
    seed: int = 0,
) -> dict[str, float]:
    """Run the policy on held-out calls, set the thresholds, rewrite ``config.json``."""
    policy = GeCOPolicy.from_checkpoint(path)
    requests = dataset_requests(dataset, max_calls, seed)
    outputs = []
    for start in range(0, len(requests), batch_size):
        outputs += policy.infer(requests[start : start + batch_size])
    cfg = policy.cfg
    if cfg.objective.kind == "rf":
        scores = np.array([o.ood_score for o in outputs])
        ood = replace(
            cfg.ood,
            score_threshold=float(np.quantile(scores, quantile)),
            calibration={"quantile": quantile, "calls": len(outputs)},
        )
    else:
        ood = calibrate([o.residual_norms for o in outputs], cfg.ood, quantile)
    ood = replace(ood, calibration={**ood.calibration, "data": str(dataset.path), "seed": seed})
    new_cfg = replace(cfg, ood=ood)
    save_checkpoint(path, new_cfg, load_state_dict(path), model_card(new_cfg))
    return {
        "score_threshold": float(ood.score_threshold or 0.0),
        "moving_average_threshold": float(ood.moving_average.threshold or 0.0),
        "leaky_bucket_capacity": float(ood.leaky_bucket.capacity or 0.0),
        "calls": float(len(outputs)),
        "mean_nfe": float(np.mean([o.nfe for o in outputs])),
    }
