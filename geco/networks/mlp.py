"""The MLP field: flattened chunk and condition through residual blocks (the CPU default)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geco.config import MLPConfig
from geco.networks.common import FieldNetwork, SinusoidalTimeEmbedding


class _ResidualBlock(nn.Module):
    def __init__(self, dim: int, dropout: float) -> None:
        super().__init__()
        norm, fc1, fc2 = nn.LayerNorm(dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.net = nn.Sequential(norm, fc1, nn.SiLU(), nn.Dropout(dropout), fc2)
        # The same modules, typed, for the inference path (a tuple: not registered twice).
        self._kernels = (norm, fc1, fc2)

    def forward(self, h: Tensor) -> Tensor:
        if self.training:
            return h + self.net(h)
        # Inference calls the kernels directly: at batch 1 a field step is a few tiny matmuls,
        # and five nested module calls per block cost about as much as the matmuls themselves.
        norm, fc1, fc2 = self._kernels  # self.net without SiLU and Dropout (eval: identity)
        y = F.layer_norm(h, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
        y = F.silu(F.linear(y, fc1.weight, fc1.bias))
        return h + F.linear(y, fc2.weight, fc2.bias)


class MLPField(FieldNetwork):
    def __init__(
        self, cfg: MLPConfig, horizon: int, action_dim: int, cond_tokens: int, cond_dim: int
    ) -> None:
        super().__init__(horizon, action_dim, cfg.time_conditioning)
        chunk = horizon * action_dim
        self.time_embedding = (
            SinusoidalTimeEmbedding(cfg.hidden_dim) if cfg.time_conditioning else None
        )
        self.input = nn.Linear(chunk + cond_tokens * cond_dim, cfg.hidden_dim)
        self.blocks = nn.Sequential(
            *[_ResidualBlock(cfg.hidden_dim, cfg.dropout) for _ in range(cfg.depth)]
        )
        out_norm, out_linear = nn.LayerNorm(cfg.hidden_dim), nn.Linear(cfg.hidden_dim, chunk)
        self.output = nn.Sequential(out_norm, out_linear)
        self._output_kernels = (out_norm, out_linear)  # typed, as _ResidualBlock._kernels

    def forward(self, x: Tensor, cond: Tensor, t: Tensor | None = None) -> Tensor:
        self._check_time(x, t)
        b = x.shape[0]
        flat = torch.cat([x.reshape(b, -1), cond.reshape(b, -1)], dim=-1)
        if self.training:
            h = self.input(flat)  # [B, H]
        else:  # the kernel itself, as the blocks do: no module call per layer per step
            h = F.linear(flat, self.input.weight, self.input.bias)
        if self.time_embedding is not None:
            h = h + self.time_embedding(t)
        for block in self.blocks:  # not Sequential.__call__: one module call fewer per step
            h = block(h) if self.training else block.forward(h)
        norm, linear = self._output_kernels
        h = F.layer_norm(h, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
        return F.linear(h, linear.weight, linear.bias).reshape(b, self.horizon, self.action_dim)
