"""Samplers as stateless functions of the field: GeCO's Algorithm 1 and rectified-flow Euler.

``GeCOOptimization`` holds Algorithm 1's state for a set of rows so that rows advance one
field evaluation at a time, leave the moment they converge (per-sample early exit: the network
evaluates exactly Σ per-row NFE rows) and — since the field has no time input — new rows may
join between steps (what iteration-level batching in the server builds on). Each row keeps its
own step index k, budget K_max and tolerance τ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

#: ``field(x [b, T, D], cond [b, N, E]) -> [b, T, D]``.
Field = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class RowResult:
    """One finished row.

    ``residual_norms`` are ``r_k = ‖f(a_k, s)‖₂`` for k = 0 … nfe−1. ``score`` is the OOD score:
    the last of them. When the row converged (``r_k < τ``), ``a_k`` is the returned action, so
    the score is exactly ``‖f(â, s)‖₂`` with no extra evaluation. When the budget ran out,
    Algorithm 1 still applies the last update, so ``â = a_K`` and the score is the norm at
    ``a_{K−1}``, the final field evaluation the loop made (the paper's "final update norm").
    """

    row_id: int
    actions: Tensor  # [T, D], normalised units
    nfe: int
    converged: bool
    residual_norms: tuple[float, ...]

    @property
    def score(self) -> float:
        return self.residual_norms[-1]


class GeCOOptimization:
    """Algorithm 1 over a changing set of rows: ``a ← a − η_k f(a, s)`` until ``‖f‖ < τ``.

    Per-row bookkeeping (k, K_max, τ, r_k) lives in Python lists on the host, not in tensors:
    at the batch sizes a server sees (1–32 rows) a dozen tiny tensor ops per step cost more
    than the decisions they encode, and the norms must come to the host anyway for early exit.
    So a step is one field evaluation, one norm reduction, one host sync and one update.
    """

    def __init__(self, field: Field, step_sizes: Sequence[float]) -> None:
        if not step_sizes:
            raise ValueError("step_sizes must not be empty")
        self.field = field
        # η_k as float32 values, so the update rounds exactly as a float32 tensor of them would.
        self.step_sizes = [float(torch.tensor(e, dtype=torch.float32)) for e in step_sizes]
        self.rows_evaluated = 0  # Σ NFE over everything this object ran
        self._x: Tensor | None = None  # [A, T, D] active iterates
        self._cond: Tensor | None = None  # [A, N, E]
        self._k: list[int] = []  # evaluations done per active row
        self._max_steps: list[int] = []
        self._tolerance: list[float] = []
        self._ids: list[int] = []
        self._norms: list[list[float]] = []

    @property
    def active(self) -> int:
        return len(self._ids)

    def join(
        self,
        row_ids: Sequence[int],
        x0: Tensor,
        cond: Tensor,
        max_steps: Sequence[int],
        tolerance: Sequence[float],
    ) -> None:
        """Add rows: initial iterates ``x0 [b, T, D]``, their condition ``cond [b, N, E]``."""
        if not (len(row_ids) == x0.shape[0] == cond.shape[0] == len(max_steps) == len(tolerance)):
            raise ValueError("row_ids, x0, cond, max_steps and tolerance must agree in length")
        if any(k < 1 for k in max_steps):
            raise ValueError(f"max_steps must be ≥ 1, got {list(max_steps)}")
        if self._x is None or self.active == 0:
            self._x, self._cond = x0, cond
        else:
            assert self._cond is not None
            self._x = torch.cat([self._x, x0])
            self._cond = torch.cat([self._cond, cond])
        self._k += [0] * len(row_ids)
        self._max_steps += [int(k) for k in max_steps]
        # τ compared in float32, as the norms are computed.
        with np.errstate(over="ignore"):  # τ beyond float32 becomes inf, as in torch
            self._tolerance += [float(np.float32(t)) for t in tolerance]
        self._ids += list(row_ids)
        self._norms += [[] for _ in row_ids]

    def step(self) -> list[RowResult]:
        """One field evaluation of every active row; returns the rows that finished."""
        if self.active == 0:
            return []
        assert self._x is not None and self._cond is not None
        v = self.field(self._x, self._cond)  # [A, T, D]
        self.rows_evaluated += self.active
        norms = torch.linalg.vector_norm(v.flatten(1), dim=1).tolist()  # the one host sync
        last = len(self.step_sizes) - 1
        etas: list[float] = []
        finished: list[int] = []
        converged: list[bool] = []
        for i, n in enumerate(norms):
            self._norms[i].append(n)
            self._k[i] += 1
            done = n < self._tolerance[i]
            converged.append(done)
            # Converged rows keep a_k (Algorithm 1 breaks before the update); the others step.
            etas.append(0.0 if done else self.step_sizes[min(self._k[i] - 1, last)])
            if done or self._k[i] >= self._max_steps[i]:
                finished.append(i)
        if all(e == etas[0] for e in etas):  # the common case: one η for the whole batch
            if etas[0] != 0.0:
                self._x = self._x - v * etas[0]
        else:
            eta = torch.tensor(etas, dtype=v.dtype).to(v.device, non_blocking=True)
            self._x = self._x - v * eta[:, None, None]
        return self._retire(finished, converged) if finished else []

    def _retire(self, finished: list[int], converged: list[bool]) -> list[RowResult]:
        assert self._x is not None and self._cond is not None
        results = [
            RowResult(
                row_id=self._ids[i],
                actions=self._x[i],
                nfe=self._k[i],
                converged=converged[i],
                residual_norms=tuple(self._norms[i]),
            )
            for i in finished
        ]
        gone = set(finished)
        kept = [i for i in range(self.active) if i not in gone]
        if kept:
            index = torch.tensor(kept).to(self._x.device, non_blocking=True)
            self._x, self._cond = self._x[index], self._cond[index]
        else:
            self._x = self._cond = None
        self._k = [self._k[i] for i in kept]
        self._max_steps = [self._max_steps[i] for i in kept]
        self._tolerance = [self._tolerance[i] for i in kept]
        self._ids = [self._ids[i] for i in kept]
        self._norms = [self._norms[i] for i in kept]
        return results


def geco_optimize(
    field: Field,
    x0: Tensor,
    cond: Tensor,
    step_sizes: Sequence[float],
    max_steps: Sequence[int],
    tolerance: Sequence[float],
) -> tuple[list[RowResult], int]:
    """Run Algorithm 1 on a batch to completion; results in row order and rows evaluated."""
    opt = GeCOOptimization(field, step_sizes)
    opt.join(range(x0.shape[0]), x0, cond, max_steps, tolerance)
    results: list[RowResult] = []
    while opt.active:
        results += opt.step()
    results.sort(key=lambda r: r.row_id)
    return results, opt.rows_evaluated


#: ``field(x [b, T, D], cond [b, N, E], t [b]) -> [b, T, D]``.
TimeField = Callable[[Tensor, Tensor, Tensor], Tensor]


def rf_euler_sample(field: TimeField, x0: Tensor, cond: Tensor, steps: int) -> Tensor:
    """Rectified-flow baseline: Euler from noise at t = 1 to data at t = 0 in ``steps`` steps."""
    if steps < 1:
        raise ValueError(f"steps must be ≥ 1, got {steps}")
    x = x0
    dt = 1.0 / steps
    for i in range(steps):
        t = torch.full((x.shape[0],), 1.0 - i * dt, device=x.device)
        x = x - dt * field(x, cond, t)
    return x


def fm_loss_proxy(
    field: TimeField, actions: Tensor, cond: Tensor, noise: Tensor, t: float
) -> Tensor:
    """Flow-matching-loss OOD proxy (Diff-DAgger style, one sample at fixed t): ``[B]``.

    ``‖f(x_t, t, c) − (ε − a)‖²`` with ``x_t = (1−t)a + tε``; costs one more field evaluation.
    """
    tt = torch.full((actions.shape[0],), t, device=actions.device)
    x_t = (1.0 - t) * actions + t * noise
    return (field(x_t, cond, tt) - (noise - actions)).flatten(1).pow(2).sum(dim=1)
