"""A model's first planning call before any client's, so the first robot pays no start-up."""

from __future__ import annotations

import numpy as np

from geco.config import GeCOConfig
from geco.policy import GeCOPolicy, PolicyRequest


def warm_up(policy: GeCOPolicy) -> None:
    """One full planning call on a neutral observation, so the first client pays no start-up."""
    policy.infer([PolicyRequest(neutral_observation(policy.cfg), seed=0)])


def neutral_observation(cfg: GeCOConfig) -> dict[str, object]:
    obs: dict[str, object] = {}
    for feature in cfg.observation.features:
        if feature.kind == "prompt":
            obs[feature.key] = cfg.observation.prompts[0] if cfg.observation.prompts else ""
        elif feature.kind == "state":
            stats = cfg.normalization.state[feature.key]
            obs[feature.key] = np.asarray(stats.mean, dtype=np.float32)
        else:
            obs[feature.key] = np.zeros(feature.shape, dtype=np.uint8)
    return obs
