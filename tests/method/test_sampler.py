"""Algorithm 1 on analytic fields: per-row early exit, accounting, mixed budgets, joins."""

import numpy as np
import pytest
import torch

from geco.config import PAPER_STEP_SIZES
from geco.sampler import GeCOOptimization, geco_optimize, rf_euler_sample


class CountingField:
    """f(x, s) = c·(x − s): an attractor at s; counts the rows it evaluates."""

    def __init__(self, gain: float = 8.0) -> None:
        self.gain = gain
        self.rows = 0
        self.calls = 0

    def __call__(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        self.rows += x.shape[0]
        self.calls += 1
        return self.gain * (x - cond)


def _batch(n: int, scale: torch.Tensor | float = 1.0):
    torch.manual_seed(0)
    x0 = torch.randn(n, 4, 2)
    cond = torch.zeros(n, 4, 2)
    return x0 * scale, cond


def test_rows_evaluated_equals_sum_of_nfe_with_mixed_rows():
    field = CountingField()
    scale = torch.tensor([0.01, 1.0, 3.0, 10.0, 1.0, 0.5])[:, None, None]
    x0, cond = _batch(6, scale)
    max_steps = [30, 30, 30, 30, 3, 30]
    tolerance = [0.4, 0.4, 0.4, 0.4, 0.4, 100.0]
    results, rows = geco_optimize(field, x0, cond, PAPER_STEP_SIZES, max_steps, tolerance)
    nfe = [r.nfe for r in results]
    assert rows == field.rows == sum(nfe)
    assert field.calls == max(nfe)
    assert nfe[0] == 1 and results[0].converged  # starts inside the tolerance
    assert nfe[4] <= 3  # its own K_max
    assert nfe[5] == 1  # its own τ
    assert nfe[1] < nfe[2] < nfe[3]  # farther from the attractor → more steps
    assert len(set(nfe)) > 2


def test_converged_row_returns_the_iterate_whose_norm_was_below_tau():
    field = CountingField()
    x0, cond = _batch(4)
    results, _ = geco_optimize(field, x0, cond, PAPER_STEP_SIZES, [30] * 4, [0.4] * 4)
    for r in results:
        assert len(r.residual_norms) == r.nfe
        if r.converged:
            norm = torch.linalg.vector_norm(field(r.actions[None], cond[:1])).item()
            assert norm == pytest.approx(r.score, rel=1e-5)
            assert r.score < 0.4
            assert all(n >= 0.4 for n in r.residual_norms[:-1])


def test_budget_exhausted_row_takes_the_last_step():
    field = CountingField(gain=0.1)  # too weak to converge within 2 steps
    x0, cond = _batch(1, 10.0)
    (row,), _ = geco_optimize(field, x0, cond, [0.5, 0.5], [2], [0.4])
    assert not row.converged and row.nfe == 2
    expected = x0[0]
    for _ in range(2):
        expected = expected - 0.5 * 0.1 * expected
    assert torch.allclose(row.actions, expected)


def test_step_sizes_follow_each_rows_own_step_index():
    # A row that joins later starts at η_1 again, whatever step the others are on.
    field = CountingField(gain=1.0)
    opt = GeCOOptimization(field, [0.5, 0.1, 0.1])
    x_a = torch.ones(1, 1, 1)
    opt.join([0], x_a, torch.zeros(1, 1, 1), [3], [1e-9])
    opt.step()
    opt.join([1], x_a.clone(), torch.zeros(1, 1, 1), [1], [1e-9])
    finished = {r.row_id: r for r in opt.step()}
    assert torch.allclose(finished[1].actions, torch.tensor([[0.5]]))  # 1 − 0.5·1
    (last,) = opt.step()
    assert last.row_id == 0
    assert torch.allclose(last.actions, torch.tensor([[0.5 * 0.9 * 0.9]]))


def test_rows_joining_mid_optimisation_match_running_alone():
    x0, cond = _batch(3)
    alone, _ = geco_optimize(CountingField(), x0, cond, PAPER_STEP_SIZES, [30] * 3, [0.4] * 3)
    field = CountingField()
    opt = GeCOOptimization(field, PAPER_STEP_SIZES)
    opt.join([0], x0[:1], cond[:1], [30], [0.4])
    finished = opt.step() + opt.step()
    opt.join([1, 2], x0[1:], cond[1:], [30, 30], [0.4, 0.4])
    for _ in range(30):  # K_max: every row is done by then
        finished += opt.step()
    assert not opt.active
    joined = sorted(finished, key=lambda r: r.row_id)
    for a, b in zip(alone, joined, strict=True):
        assert a.nfe == b.nfe
        assert torch.allclose(a.actions, b.actions)
    assert opt.rows_evaluated == field.rows == sum(r.nfe for r in joined)


def test_join_validates_lengths_and_budget():
    opt = GeCOOptimization(CountingField(), PAPER_STEP_SIZES)
    with pytest.raises(ValueError, match="agree"):
        opt.join([0, 1], torch.zeros(1, 2, 2), torch.zeros(1, 2, 2), [3], [0.4])
    with pytest.raises(ValueError, match="max_steps"):
        opt.join([0], torch.zeros(1, 2, 2), torch.zeros(1, 2, 2), [0], [0.4])


def test_rf_euler_integrates_the_straight_path_exactly():
    target = torch.tensor([[[0.3, -0.7]]])
    noise = torch.tensor([[[1.0, 2.0]]])

    def velocity(x, cond, t):  # the exact RF velocity on the line noise → target
        return noise - target

    calls = []

    def counted(x, cond, t):
        calls.append(t.clone())
        return velocity(x, cond, t)

    out = rf_euler_sample(counted, noise, torch.zeros(1, 1, 1), steps=5)
    assert torch.allclose(out, target, atol=1e-6)
    assert len(calls) == 5
    assert np.allclose([c.item() for c in calls], [1.0, 0.8, 0.6, 0.4, 0.2])
