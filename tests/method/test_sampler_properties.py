"""Properties of ``GeCOOptimization`` on random sets of rows (hypothesis, derandomised).

Each example draws rows with their own initial iterate, condition, K_max and τ, and the step
at which each joins a running optimisation (``join`` between ``step`` calls, as the server's
iteration-level batching does). The field is a tiny torch module wrapped in a counting module,
so the rows the network evaluates are counted where the network is called, not where the
sampler says it called it. For every example:

- the rows the network evaluated = Σ NFE = ``rows_evaluated``, and every row finishes once;
- NFE ≤ K_max, and a row that stopped before K_max converged;
- converged ⇔ the final residual norm < τ (τ as float32, the norms' precision), and every
  earlier norm was ≥ τ (no row stops late);
- a row's result does not depend on the rows it shared its batches with: run alone from the
  same start it gives the same NFE, convergence and actions (within 1e-5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from geco.config import PAPER_STEP_SIZES
from geco.sampler import GeCOOptimization, RowResult, geco_optimize

HORIZON, DIM, TOKENS, EMBED = 4, 2, 2, 3


class TinyField(torch.nn.Module):
    """A small nonlinear field with an attractor per condition: ``g·(x − Wc) + 0.3·tanh(x)``.

    ``Wc`` maps the condition tokens to an action chunk; the tanh term keeps the field from
    being linear (rows converge at different steps, some not at all).
    """

    def __init__(self) -> None:
        super().__init__()
        generator = torch.Generator().manual_seed(0)
        self.target = torch.nn.Parameter(
            torch.randn(TOKENS * EMBED, HORIZON * DIM, generator=generator) * 0.5
        )
        self.gain = 6.0

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        goal = (cond.flatten(1) @ self.target).view(-1, HORIZON, DIM)
        return self.gain * (x - goal) + 0.3 * torch.tanh(x)


class Counting(torch.nn.Module):
    """Wraps a field and counts the calls and the rows it evaluates."""

    def __init__(self, field: torch.nn.Module) -> None:
        super().__init__()
        self.field = field
        self.calls = 0
        self.rows = 0

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        self.rows += x.shape[0]
        return self.field(x, cond)


FIELD = TinyField().eval()


@dataclass(frozen=True)
class Row:
    x0: torch.Tensor  # [T, D]
    cond: torch.Tensor  # [N, E]
    max_steps: int
    tolerance: float
    joins_at: int  # the step of the optimisation before which it joins


@st.composite
def rows(draw: st.DrawFn) -> list[Row]:
    count = draw(st.integers(1, 8))
    out = []
    for _ in range(count):
        seed = draw(st.integers(0, 2**31 - 1))
        generator = torch.Generator().manual_seed(seed)
        scale = draw(st.sampled_from([0.01, 0.3, 1.0, 3.0, 10.0]))
        out.append(
            Row(
                x0=torch.randn(HORIZON, DIM, generator=generator) * scale,
                cond=torch.randn(TOKENS, EMBED, generator=generator),
                max_steps=draw(st.integers(1, 30)),
                tolerance=draw(st.floats(0.01, 20.0)),
                joins_at=draw(st.integers(0, 12)),
            )
        )
    return out


def run_joined(table: list[Row]) -> tuple[dict[int, RowResult], Counting, int]:
    """Every row joined at its own step; the results by row id, the counted field, Σ rows
    the optimisation says it evaluated."""
    field = Counting(FIELD)
    opt = GeCOOptimization(field, PAPER_STEP_SIZES)
    results: dict[int, RowResult] = {}
    # Bounded: each step either advances a row or is the join of a pending one.
    limit = max(r.joins_at for r in table) + max(r.max_steps for r in table) + 1
    for step in range(limit + 1):
        joining = [i for i, r in enumerate(table) if r.joins_at == step]
        if joining:
            opt.join(
                joining,
                torch.stack([table[i].x0 for i in joining]),
                torch.stack([table[i].cond for i in joining]),
                [table[i].max_steps for i in joining],
                [table[i].tolerance for i in joining],
            )
        for result in opt.step():
            assert result.row_id not in results, f"row {result.row_id} finished twice"
            results[result.row_id] = result
    assert opt.active == 0, f"{opt.active} rows still active after {limit} steps"
    return results, field, opt.rows_evaluated


def run_alone(row: Row) -> RowResult:
    (result,), _ = geco_optimize(
        FIELD, row.x0[None], row.cond[None], PAPER_STEP_SIZES, [row.max_steps], [row.tolerance]
    )
    return result


PROPERTIES = settings(max_examples=50, derandomize=True, deadline=None, database=None)


@PROPERTIES
@given(rows())
def test_the_network_evaluates_exactly_sum_nfe_rows(table: list[Row]) -> None:
    with torch.inference_mode():
        results, field, rows_evaluated = run_joined(table)
    assert sorted(results) == list(range(len(table)))
    total = sum(r.nfe for r in results.values())
    assert field.rows == total == rows_evaluated


@PROPERTIES
@given(rows())
def test_nfe_budget_and_convergence_follow_the_norms(table: list[Row]) -> None:
    with torch.inference_mode():
        results, _, _ = run_joined(table)
    for i, row in enumerate(table):
        result = results[i]
        tau = float(np.float32(row.tolerance))
        assert 1 <= result.nfe <= row.max_steps
        assert len(result.residual_norms) == result.nfe
        assert result.converged == (result.residual_norms[-1] < tau)
        assert all(n >= tau for n in result.residual_norms[:-1]), "a row stopped late"
        if result.nfe < row.max_steps:
            assert result.converged, "a row left before its budget without converging"


@PROPERTIES
@given(rows())
def test_a_rows_result_does_not_depend_on_its_batch(table: list[Row]) -> None:
    with torch.inference_mode():
        results, _, _ = run_joined(table)
        for i, row in enumerate(table):
            alone, shared = run_alone(row), results[i]
            assert (shared.nfe, shared.converged) == (alone.nfe, alone.converged), i
            np.testing.assert_allclose(shared.actions.numpy(), alone.actions.numpy(), atol=1e-5)
            np.testing.assert_allclose(
                shared.residual_norms, alone.residual_norms, rtol=1e-5, atol=1e-5
            )


def test_the_counting_field_counts_what_it_evaluates() -> None:
    """The counter the properties rest on: one call per step, its rows."""
    field = Counting(FIELD)
    x = torch.zeros(5, HORIZON, DIM)
    field(x, torch.zeros(5, TOKENS, EMBED))
    field(x[:2], torch.zeros(2, TOKENS, EMBED))
    assert (field.calls, field.rows) == (2, 7)
