"""The 1-D U-Net field: temporal convolutions over the chunk with FiLM conditioning.

Diffusion-policy style: each level is a FiLM-conditioned residual conv block; levels are joined
by stride-2 down-sampling and transposed-conv up-sampling with skip connections. The chunk is
zero-padded to a multiple of ``2**(levels-1)`` and cropped back, so any horizon ≥ 1 works.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from geco.config import UNet1dConfig
from geco.networks.common import FieldNetwork, SinusoidalTimeEmbedding


def _conv_norm_act(c_in: int, c_out: int, kernel_size: int) -> nn.Sequential:
    """Conv1d ('same' padding) → GroupNorm → Mish, on ``[B, C, T]``."""
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
        nn.GroupNorm(math.gcd(8, c_out), c_out),
        nn.Mish(),
    )


class _FiLMResBlock(nn.Module):
    """Two conv blocks; the first one's output is scaled and shifted by the global vector."""

    def __init__(
        self, c_in: int, c_out: int, global_dim: int, kernel_size: int, dropout: float
    ) -> None:
        super().__init__()
        self.conv1 = _conv_norm_act(c_in, c_out, kernel_size)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(global_dim, 2 * c_out))
        self.dropout = nn.Dropout(dropout)
        self.conv2 = _conv_norm_act(c_out, c_out, kernel_size)
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, h: Tensor, g: Tensor) -> Tensor:
        out = self.conv1(h)  # [B, C_out, T]
        scale, shift = self.film(g)[:, :, None].chunk(2, dim=1)  # each [B, C_out, 1]
        out = out * (1 + scale) + shift
        out = self.conv2(self.dropout(out))
        return out + self.residual(h)


class UNet1dField(FieldNetwork):
    """A temporal U-Net with one level per entry of ``cfg.channels``."""

    def __init__(
        self, cfg: UNet1dConfig, horizon: int, action_dim: int, cond_tokens: int, cond_dim: int
    ) -> None:
        super().__init__(horizon, action_dim, cfg.time_conditioning)
        channels = cfg.channels
        k, p = cfg.kernel_size, cfg.dropout
        global_dim = max(channels)
        self.levels = len(channels)
        self.cond_proj = nn.Linear(cond_tokens * cond_dim, global_dim)
        self.time_embedding = SinusoidalTimeEmbedding(global_dim) if cfg.time_conditioning else None

        c_prev = action_dim
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        for i, c in enumerate(channels):
            self.down.append(_FiLMResBlock(c_prev, c, global_dim, k, p))
            if i < self.levels - 1:
                self.downsample.append(nn.Conv1d(c, c, 3, stride=2, padding=1))  # T → T/2
            c_prev = c
        self.mid = _FiLMResBlock(c_prev, c_prev, global_dim, k, p)

        self.upsample = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in reversed(range(self.levels - 1)):
            c_deep, c = channels[i + 1], channels[i]
            self.upsample.append(nn.ConvTranspose1d(c_deep, c_deep, 4, stride=2, padding=1))
            self.up.append(_FiLMResBlock(c_deep + c, c, global_dim, k, p))
        self.head = nn.Sequential(
            _conv_norm_act(channels[0], channels[0], k), nn.Conv1d(channels[0], action_dim, 1)
        )

    def forward(self, x: Tensor, cond: Tensor, t: Tensor | None = None) -> Tensor:
        self._check_time(x, t)
        b, length, _ = x.shape
        g = self.cond_proj(cond.reshape(b, -1))  # [B, G]
        if self.time_embedding is not None:
            g = g + self.time_embedding(t)

        multiple = 2 ** (self.levels - 1)
        padded = -(-length // multiple) * multiple
        h = x.transpose(1, 2)  # [B, d_a, T]
        h = nn.functional.pad(h, (0, padded - length))  # [B, d_a, T'] with T' % multiple == 0

        skips: list[Tensor] = []
        for i, block in enumerate(self.down):
            h = block(h, g)  # [B, C_i, T'/2**i]
            if i < self.levels - 1:
                skips.append(h)
                h = self.downsample[i](h)
        h = self.mid(h, g)
        for upsample, block in zip(self.upsample, self.up, strict=True):
            h = upsample(h)  # [B, C_{i+1}, T'/2**i]
            h = block(torch.cat([h, skips.pop()], dim=1), g)  # [B, C_i, T'/2**i]
        out = self.head(h)[:, :, :length]  # [B, d_a, T]
        return out.transpose(1, 2)  # [B, T, d_a]
