import pytest
import torch

from geco.objectives import geco_pair, rf_pair, truncation_scale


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
