"""Field networks, chosen by ``config.network.kind``: ``mlp``, ``unet1d``, ``dit1d``."""

from __future__ import annotations

from geco.config import DiT1dConfig, MLPConfig, NetworkConfig, UNet1dConfig
from geco.networks.common import FieldNetwork
from geco.networks.dit1d import DiT1dField
from geco.networks.mlp import MLPField
from geco.networks.unet1d import UNet1dField

__all__ = ["DiT1dField", "FieldNetwork", "MLPField", "UNet1dField", "build_network"]


def build_network(
    cfg: NetworkConfig, horizon: int, action_dim: int, cond_tokens: int, cond_dim: int
) -> FieldNetwork:
    """The backbone a config names, sized for the chunk and the encoder's condition tokens."""
    if isinstance(cfg, MLPConfig):
        return MLPField(cfg, horizon, action_dim, cond_tokens, cond_dim)
    if isinstance(cfg, UNet1dConfig):
        return UNet1dField(cfg, horizon, action_dim, cond_tokens, cond_dim)
    if isinstance(cfg, DiT1dConfig):
        return DiT1dField(cfg, horizon, action_dim, cond_tokens, cond_dim)
    raise TypeError(f"unknown network config {type(cfg).__name__}")
