"""Normalisation that travels with the weights: clients deal only in robot units."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from geco.config import NormalizationConfig, StateStats

# Dimensions whose range (or spread) is below this are treated as constant: their std is set
# to 1 (centred, not scaled), so an unseen value at test time is not blown up by 1/ε.
_EPS = 1e-6


class Normalizer:
    """Actions: ``[min, max] → [−1, 1]`` per dimension; states: ``(x − mean) / std``."""

    def __init__(self, cfg: NormalizationConfig) -> None:
        lo = torch.tensor(cfg.action_min, dtype=torch.float32)
        hi = torch.tensor(cfg.action_max, dtype=torch.float32)
        self.action_center = (hi + lo) / 2
        self.action_half_range = torch.clamp((hi - lo) / 2, min=_EPS)
        self.state = {
            key: (
                torch.tensor(s.mean, dtype=torch.float32),
                torch.tensor(s.std, dtype=torch.float32),
            )
            for key, s in cfg.state.items()
        }

    def normalize_actions(self, actions: Tensor) -> Tensor:
        return (actions - self.action_center.to(actions.device)) / self.action_half_range.to(
            actions.device
        )

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        return actions * self.action_half_range.to(actions.device) + self.action_center.to(
            actions.device
        )

    def normalize_state(self, key: str, state: Tensor) -> Tensor:
        mean, std = self.state[key]
        return (state - mean.to(state.device)) / std.to(state.device)


def fit_normalization(actions: np.ndarray, states: dict[str, np.ndarray]) -> NormalizationConfig:
    """Dataset statistics: ``actions [N, D]`` and each state ``[N, S]``."""
    return NormalizationConfig(
        action_min=tuple(float(v) for v in actions.min(axis=0)),
        action_max=tuple(float(v) for v in actions.max(axis=0)),
        state={
            key: StateStats(
                mean=tuple(float(v) for v in value.mean(axis=0)),
                std=tuple(float(v) if v > _EPS else 1.0 for v in value.std(axis=0)),
            )
            for key, value in states.items()
        },
    )
