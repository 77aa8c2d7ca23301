"""The 1-D diffusion-transformer field with cross-attention to the condition tokens.

Action tokens attend to each other (adaLN-modulated, gated self-attention), then to the
projected condition tokens (pre-norm cross-attention), then pass an adaLN-modulated, gated MLP.
The adaLN parameters come from a global vector: the time embedding (or a learned constant when
the network has no time input) plus the mean of the projected condition tokens. As in DiT, the
adaLN projections and the output layer start at zero, so the untrained field is exactly zero.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from geco.config import DiT1dConfig
from geco.networks.common import FieldNetwork, SinusoidalTimeEmbedding


def _modulate(h: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """``h [B, T, D]`` scaled and shifted per sample by ``shift, scale [B, D]``."""
    return h * (1 + scale[:, None]) + shift[:, None]


def _zero_linear(d_in: int, d_out: int) -> nn.Linear:
    layer = nn.Linear(d_in, d_out)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class _DiTBlock(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.self_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.norm_cross = nn.LayerNorm(d_model)
        self.cross_attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.norm_mlp = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, 4 * d_model),
            nn.GELU(approximate="tanh"),
            nn.Dropout(dropout),
            nn.Linear(4 * d_model, d_model),
        )
        self.adaln = nn.Sequential(nn.SiLU(), _zero_linear(d_model, 6 * d_model))

    def forward(self, h: Tensor, memory: Tensor, c: Tensor) -> Tensor:
        # h [B, T, D] chunk tokens, memory [B, N, D] condition tokens, c [B, D] global vector
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaln(c).chunk(6, dim=-1)  # [B, D]
        a = _modulate(self.norm_self(h), shift1, scale1)
        h = h + gate1[:, None] * self.self_attn(a, a, a, need_weights=False)[0]
        q = self.norm_cross(h)
        h = h + self.cross_attn(q, memory, memory, need_weights=False)[0]
        m = _modulate(self.norm_mlp(h), shift2, scale2)
        return h + gate2[:, None] * self.mlp(m)


class DiT1dField(FieldNetwork):
    """``cfg.depth`` DiT blocks over the ``T_a`` action tokens, cross-attending to ``cond``."""

    def __init__(
        self, cfg: DiT1dConfig, horizon: int, action_dim: int, cond_tokens: int, cond_dim: int
    ) -> None:
        super().__init__(horizon, action_dim, cfg.time_conditioning)
        d = cfg.d_model
        self.x_proj = nn.Linear(action_dim, d)
        self.pos_embedding = nn.Parameter(torch.randn(horizon, d) * 0.02)  # [T_a, D]
        self.cond_proj = nn.Linear(cond_dim, d)
        if cfg.time_conditioning:
            self.time_embedding: SinusoidalTimeEmbedding | None = SinusoidalTimeEmbedding(d)
            self.global_constant = None
        else:
            self.time_embedding = None
            self.global_constant = nn.Parameter(torch.randn(d) * 0.02)  # [D]
        self.blocks = nn.ModuleList(
            [_DiTBlock(d, cfg.n_heads, cfg.dropout) for _ in range(cfg.depth)]
        )
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_adaln = nn.Sequential(nn.SiLU(), _zero_linear(d, 2 * d))
        self.output = _zero_linear(d, action_dim)

    def forward(self, x: Tensor, cond: Tensor, t: Tensor | None = None) -> Tensor:
        self._check_time(x, t)
        if x.shape[1] != self.horizon:
            raise ValueError(f"expected a chunk of {self.horizon} actions, got {x.shape[1]}")
        h = self.x_proj(x) + self.pos_embedding  # [B, T_a, D]
        memory = self.cond_proj(cond)  # [B, N, D]
        if self.time_embedding is not None:
            base = self.time_embedding(t)  # [B, D]
        else:
            assert self.global_constant is not None  # __init__ sets it when there is no time
            base = self.global_constant.expand(x.shape[0], -1)  # [B, D]
        c = base + memory.mean(dim=1)  # [B, D]
        for block in self.blocks:
            h = block(h, memory, c)
        shift, scale = self.final_adaln(c).chunk(2, dim=-1)  # [B, D] each
        return self.output(_modulate(self.final_norm(h), shift, scale))  # [B, T_a, d_a]
