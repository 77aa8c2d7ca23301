"""Training objectives: GeCO's equilibrium target and the rectified-flow baseline (pure math).

Conventions: GeCO (paper §3.2) interpolates ``x_γ = γa + (1−γ)ε`` (γ = 1 is data) and regresses
``(ε − a)·c(γ)``; rectified flow uses ``x_t = (1−t)a + tε`` (t = 0 is data) and regresses
``ε − a``. Both fields point away from the data, so both samplers step ``x ← x − η·f``, and a
rectified-flow network evaluated at t = 0 already points the way GeCO's field does near the
data (the plug-and-play path).
"""

from __future__ import annotations

import torch
from torch import Tensor


def truncation_scale(gamma: Tensor, scale: float, alpha: float) -> Tensor:
    """c(γ): λ for γ ≤ α, then linear decay λ(1−γ)/(1−α) to 0 at γ = 1; α = 1 keeps λ."""
    if alpha >= 1.0:
        return torch.full_like(gamma, scale)
    decay = scale * (1.0 - gamma) / (1.0 - alpha)
    return torch.where(gamma <= alpha, torch.full_like(gamma, scale), decay)


def geco_pair(
    actions: Tensor, noise: Tensor, gamma: Tensor, scale: float, alpha: float
) -> tuple[Tensor, Tensor]:
    """The GeCO training input and target for chunks ``[B, T, D]`` and ``gamma [B]``."""
    g = gamma[:, None, None]
    x = g * actions + (1.0 - g) * noise
    target = (noise - actions) * truncation_scale(gamma, scale, alpha)[:, None, None]
    return x, target


def warm_pair(
    actions: Tensor, noise: Tensor, sigma: Tensor, held: Tensor, scale: float, alpha: float
) -> tuple[Tensor, Tensor]:
    """A warm-start training input and its target, for chunks ``[B, T, D]``.

    The input is what the sampler starts a warm call from: the first ``held [B]`` actions
    perturbed by ``sigma [B]``·ε (a robot's unexecuted actions, planned a call earlier), the
    last of them repeated to the horizon (``sampler.warm_start.extension: repeat``). The target
    is GeCO's field above the truncation onset, ``λ/(1−α)·(x − a)``, so one step of
    ``η = (1−α)/λ`` lands on the chunk, as it does from any x_γ with γ > α.
    """
    b, t, _ = actions.shape
    noisy = actions + sigma[:, None, None] * noise
    position = torch.arange(t, device=actions.device).expand(b, t)
    source = torch.minimum(position, held[:, None] - 1)
    x = torch.gather(noisy, 1, source[:, :, None].expand_as(actions))
    return x, (x - actions) * (scale / (1.0 - alpha))


def rf_pair(actions: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """The rectified-flow training input ``x_t`` and velocity target ``ε − a``."""
    tt = t[:, None, None]
    return (1.0 - tt) * actions + tt * noise, noise - actions


def squared_error(prediction: Tensor, target: Tensor) -> Tensor:
    """Mean over the batch of ‖prediction − target‖² per chunk, divided by its size."""
    return (prediction - target).pow(2).mean()
