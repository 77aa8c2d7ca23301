"""The trainable module: observation encoder + field network, and the losses it trains on."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from geco.config import GeCOConfig
from geco.encoders import ObservationEncoder
from geco.networks import FieldNetwork, build_network
from geco.objectives import geco_pair, rf_pair, squared_error, warm_pair


class GeCOModel(nn.Module):
    """``encode(batch) -> cond [B, N, E]`` once per call; ``field(x, cond, t)`` per step."""

    def __init__(self, cfg: GeCOConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = ObservationEncoder(cfg.observation, cfg.encoder)
        self.network: FieldNetwork = build_network(
            cfg.network,
            cfg.action.horizon,
            cfg.action.dim,
            self.encoder.num_tokens,
            cfg.encoder.embed_dim,
        )

    def encode(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        return self.encoder(batch, generator)

    def geco_field(self, x: Tensor, cond: Tensor) -> Tensor:
        """The stationary field f(x, s); a plug-and-play backbone gets its fixed time input."""
        fixed = self.cfg.objective.fixed_time
        t = None if fixed is None else torch.full((x.shape[0],), fixed, device=x.device)
        return self.network(x, cond, t)

    def rf_field(self, x: Tensor, cond: Tensor, t: Tensor) -> Tensor:
        return self.network(x, cond, t)

    def forward(
        self, batch: dict[str, Tensor], actions: Tensor, generator: torch.Generator
    ) -> Tensor:
        """The training loss for normalised action chunks ``actions [B, T, D]``.

        All randomness (noise, γ or t, prompt dropout) comes from ``generator`` so a training
        step is a pure function of the step's seed — what makes resume exact. Kept in
        ``forward`` so DDP sees the whole computation.
        """
        b = actions.shape[0]
        cond = self.encode(batch, generator)
        noise = torch.randn(actions.shape, generator=generator, device=actions.device)
        u = torch.rand((b,), generator=generator, device=actions.device)
        if self.cfg.objective.kind == "rf":
            x, target = rf_pair(actions, noise, u)
            return squared_error(self.rf_field(x, cond, u), target)
        obj = self.cfg.objective
        x, target = geco_pair(actions, noise, u, obj.scale, obj.alpha)
        if obj.warm_fraction > 0:
            x, target = self._with_warm_rows(actions, x, target, generator)
        return squared_error(self.geco_field(x, cond), target)

    def _with_warm_rows(
        self, actions: Tensor, x: Tensor, target: Tensor, generator: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        """Replace a ``warm_fraction`` share of the rows by warm-start pairs (``warm_pair``).
        Drawn after the cold pair, so a run without warm rows keeps its random stream."""
        obj, horizon = self.cfg.objective, self.cfg.action.horizon
        b, device = actions.shape[0], actions.device
        per_call = self.cfg.action.steps_per_call
        held_max = max(1, horizon - per_call)
        low, high = obj.warm_held or ((held_max + 1) // 2, held_max)
        high = min(high, horizon)
        low = min(low, high)
        warm = torch.rand((b,), generator=generator, device=device) < obj.warm_fraction
        log_lo, log_hi = math.log(obj.warm_noise[0]), math.log(obj.warm_noise[1])
        sigma = torch.exp(
            log_lo + (log_hi - log_lo) * torch.rand((b,), generator=generator, device=device)
        )
        held = torch.randint(low, high + 1, (b,), generator=generator, device=device)
        noise = torch.randn(actions.shape, generator=generator, device=device)
        xw, tw = warm_pair(actions, noise, sigma, held, obj.scale, obj.alpha)
        rows = warm[:, None, None]
        return torch.where(rows, xw, x), torch.where(rows, tw, target)
