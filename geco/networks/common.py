"""The field-network interface every backbone implements, and shared building blocks."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class FieldNetwork(nn.Module):
    """A velocity field over action chunks.

    ``forward(x, cond, t)`` maps a chunk ``x [B, T_a, d_a]`` (normalised action units), the
    condition tokens ``cond [B, N, E]`` of the observation encoder and, for time-conditioned
    backbones only, ``t [B]`` in [0, 1], to a field of the same shape as ``x``.
    A network built with ``time_conditioning=False`` (a GeCO field) refuses a time input, and
    one built with it requires one, so a mismatch is a loud error rather than a silent bug.
    """

    def __init__(self, horizon: int, action_dim: int, time_conditioning: bool) -> None:
        super().__init__()
        self.horizon = horizon
        self.action_dim = action_dim
        self.time_conditioning = time_conditioning

    def _check_time(self, x: Tensor, t: Tensor | None) -> None:
        if self.time_conditioning and t is None:
            raise ValueError("this network is time-conditioned: pass t [B]")
        if not self.time_conditioning and t is not None:
            raise ValueError("this network has no time input (a GeCO field): pass t=None")
        if t is not None and t.shape != (x.shape[0],):
            raise ValueError(f"t must have shape [{x.shape[0]}], got {list(t.shape)}")


class SinusoidalTimeEmbedding(nn.Module):
    """t in [0, 1] → [B, dim]: sinusoidal features of 1000·t followed by a small MLP."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 2), nn.SiLU(), nn.Linear(dim * 2, dim))

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device) / half)
        angles = 1000.0 * t[:, None].float() * freqs[None]  # [B, half]
        features = torch.cat([angles.sin(), angles.cos()], dim=-1)
        if self.dim % 2:
            features = nn.functional.pad(features, (0, 1))
        return self.mlp(features)
