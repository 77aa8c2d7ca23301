"""The field-network backbones: shapes, the time-input contract, conditioning and training."""

from __future__ import annotations

import pytest
import torch

from geco.config import DiT1dConfig, MLPConfig, UNet1dConfig
from geco.networks import FieldNetwork, build_network

BATCH, ACTION_DIM, COND_TOKENS, COND_DIM = 3, 2, 3, 8

CONFIGS = {
    "mlp": lambda tc: MLPConfig(hidden_dim=32, depth=1, time_conditioning=tc),
    "unet1d": lambda tc: UNet1dConfig(channels=(16, 32), time_conditioning=tc),
    "dit1d": lambda tc: DiT1dConfig(d_model=32, n_heads=4, depth=1, time_conditioning=tc),
}
KINDS = sorted(CONFIGS)


def _network(kind: str, horizon: int = 5, time_conditioning: bool = False) -> FieldNetwork:
    torch.manual_seed(0)
    cfg = CONFIGS[kind](time_conditioning)
    return build_network(cfg, horizon, ACTION_DIM, COND_TOKENS, COND_DIM)


def _inputs(horizon: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(BATCH, horizon, ACTION_DIM, generator=g)
    cond = torch.randn(BATCH, COND_TOKENS, COND_DIM, generator=g)
    t = torch.rand(BATCH, generator=g)
    return x, cond, t


def _perturb(net: FieldNetwork) -> None:
    """Move every weight off its initial value (DiT's zero-initialised layers make it constant)."""
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("horizon", [1, 5, 16])
@pytest.mark.parametrize("time_conditioning", [False, True])
def test_output_shape_matches_input(kind: str, horizon: int, time_conditioning: bool) -> None:
    net = _network(kind, horizon, time_conditioning)
    x, cond, t = _inputs(horizon)
    out = net(x, cond, t if time_conditioning else None)
    assert out.shape == x.shape
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("kind", KINDS)
def test_time_contract(kind: str) -> None:
    x, cond, t = _inputs(5)
    timed = _network(kind, time_conditioning=True)
    with pytest.raises(ValueError, match="time-conditioned"):
        timed(x, cond)
    assert timed(x, cond, t).shape == x.shape
    with pytest.raises(ValueError, match="shape"):
        timed(x, cond, t[:2])
    untimed = _network(kind, time_conditioning=False)
    with pytest.raises(ValueError, match="no time input"):
        untimed(x, cond, t)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("time_conditioning", [False, True])
def test_output_depends_on_condition_and_time(kind: str, time_conditioning: bool) -> None:
    net = _network(kind, time_conditioning=time_conditioning).eval()
    _perturb(net)
    x, cond, t = _inputs(5)
    t_in = t if time_conditioning else None
    with torch.no_grad():
        out = net(x, cond, t_in)
        assert not torch.allclose(out, net(x, cond + 1.0, t_in), atol=1e-5)
        assert not torch.allclose(out, net(x + 1.0, cond, t_in), atol=1e-5)
        if time_conditioning:
            assert not torch.allclose(out, net(x, cond, (t + 0.3) % 1.0), atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("time_conditioning", [False, True])
def test_gradients_reach_every_parameter(kind: str, time_conditioning: bool) -> None:
    net = _network(kind, time_conditioning=time_conditioning)
    x, cond, t = _inputs(5)
    net(x, cond, t if time_conditioning else None).sum().backward()
    missing = [name for name, p in net.named_parameters() if p.grad is None]
    assert not missing


@pytest.mark.parametrize("kind", KINDS)
def test_a_few_steps_reduce_a_regression_loss(kind: str) -> None:
    net = _network(kind, horizon=4, time_conditioning=True)
    x, cond, t = _inputs(4)
    target = torch.sin(torch.arange(4 * ACTION_DIM, dtype=torch.float32)).reshape(1, 4, -1)
    target = target.expand(BATCH, -1, -1) + cond[:, :1, :ACTION_DIM]
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)

    def loss() -> torch.Tensor:
        return (net(x, cond, t) - target).square().mean()

    with torch.no_grad():
        initial = loss().item()
    for _ in range(20):
        optimiser.zero_grad()
        loss().backward()
        optimiser.step()
    with torch.no_grad():
        final = loss().item()
    assert final < 0.7 * initial


@pytest.mark.parametrize("channels", [(8,), (8, 16, 16)])
@pytest.mark.parametrize("horizon", [1, 3, 7])
def test_unet_handles_any_depth_and_odd_horizons(channels: tuple[int, ...], horizon: int) -> None:
    cfg = UNet1dConfig(channels=channels, kernel_size=5, dropout=0.1)
    net = build_network(cfg, horizon, ACTION_DIM, COND_TOKENS, COND_DIM)
    x, cond, _ = _inputs(horizon)
    assert net(x, cond).shape == x.shape


def test_dit_refuses_a_chunk_of_the_wrong_length() -> None:
    net = _network("dit1d", horizon=5)
    x, cond, _ = _inputs(4)
    with pytest.raises(ValueError, match="chunk of 5"):
        net(x, cond)
