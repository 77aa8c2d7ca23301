import pytest
import torch

from geco.config import ObjectiveConfig
from geco.objectives import geco_pair, rf_pair, truncation_scale, warm_pair


def test_truncation_is_flat_then_linear_to_zero():
    gamma = torch.tensor([0.0, 0.4, 0.8, 0.9, 0.95, 1.0])
    c = truncation_scale(gamma, scale=4.0, alpha=0.8)
    assert torch.allclose(c, torch.tensor([4.0, 4.0, 4.0, 2.0, 1.0, 0.0]), atol=1e-6)


def test_truncation_is_continuous_at_the_onset():
    alpha = 0.6
    eps = 1e-4
    below, above = truncation_scale(torch.tensor([alpha - eps, alpha + eps]), 4.0, alpha)
    assert below == pytest.approx(4.0)
    assert above == pytest.approx(4.0, abs=1e-3)


def test_alpha_one_means_no_truncation():
    gamma = torch.linspace(0, 1, 11)
    assert torch.equal(truncation_scale(gamma, 4.0, 1.0), torch.full_like(gamma, 4.0))


def test_geco_target_vanishes_on_the_data():
    actions, noise = torch.randn(3, 16, 4), torch.randn(3, 16, 4)
    x, target = geco_pair(actions, noise, torch.ones(3), scale=4.0, alpha=0.8)
    assert torch.allclose(x, actions)
    assert torch.count_nonzero(target) == 0


def test_geco_pair_interpolates_and_points_to_noise():
    actions, noise = torch.zeros(1, 2, 2), torch.ones(1, 2, 2)
    x, target = geco_pair(actions, noise, torch.tensor([0.25]), scale=4.0, alpha=0.8)
    assert torch.allclose(x, torch.full_like(x, 0.75))
    assert torch.allclose(target, torch.full_like(target, 4.0))  # (ε − a)·λ


def test_rf_pair_conventions():
    actions, noise = torch.randn(2, 3, 1), torch.randn(2, 3, 1)
    x, target = rf_pair(actions, noise, torch.tensor([0.0, 1.0]))
    assert torch.allclose(x[0], actions[0]) and torch.allclose(x[1], noise[1])
    assert torch.allclose(target, noise - actions)


def test_warm_pair_is_the_samplers_warm_iterate_and_one_step_lands():
    actions = torch.randn(3, 6, 2)
    noise = torch.randn(3, 6, 2)
    sigma, held = torch.tensor([0.0, 0.1, 0.3]), torch.tensor([6, 4, 1])
    x, target = warm_pair(actions, noise, sigma, held, scale=4.0, alpha=0.8)
    for row in range(3):
        n = int(held[row])
        prefix = actions[row, :n] + sigma[row] * noise[row, :n]
        assert torch.allclose(x[row, :n], prefix)
        assert torch.allclose(x[row, n:], prefix[-1].expand(6 - n, 2))  # the last one repeated
    assert torch.count_nonzero(target[0]) == 0  # nothing perturbed, nothing extended: on data
    # The near-data GeCO target: one step of η = (1 − α)/λ lands on the chunk.
    assert torch.allclose(x - 0.05 * target, actions, atol=1e-6)
    # ... which is the x_γ target's slope above the onset, so the two agree there.
    xg, tg = geco_pair(actions, noise, torch.full((3,), 0.9), scale=4.0, alpha=0.8)
    assert torch.allclose(xg - 0.05 * tg, actions, atol=1e-6)


def test_warm_fraction_needs_the_truncated_geco_objective():
    with pytest.raises(ValueError, match="warm_fraction needs the geco objective"):
        ObjectiveConfig(kind="geco", alpha=1.0, warm_fraction=0.5)
    with pytest.raises(ValueError, match="warm_fraction needs the geco objective"):
        ObjectiveConfig(kind="rf", warm_fraction=0.5)
    with pytest.raises(ValueError, match="warm_noise"):
        ObjectiveConfig(warm_noise=(0.0, 0.1))
    with pytest.raises(ValueError, match="warm_held"):
        ObjectiveConfig(warm_held=(3, 2))
