"""Samplers as stateless functions of the field: GeCO's Algorithm 1 and rectified-flow Euler.

``GeCOOptimization`` holds Algorithm 1's state for a set of rows so that rows advance one
field evaluation at a time, leave the moment they converge (per-sample early exit: the network
evaluates exactly Σ per-row NFE rows) and — since the field has no time input — new rows may
join between steps (what iteration-level batching in the server builds on). Each row keeps its
own step index k, budget K_max and tolerance τ.

Warm starts (``join(..., warm=...)``): a row may start from a given iterate (the unexecuted
tail of the robot's last chunk) instead of noise, enter the step-size schedule at an offset,
hold its first d actions fixed (the frozen prefix of real-time chunking: those execute while
the call runs) and be pulled softly towards a prior on the actions after them. Its
convergence norm is then measured on the free part, ``‖g[d:]‖₂`` with ``g = f + w ⊙ (a − p)``
the descent direction (``w = 0``: the field itself). Rows without ``warm`` take exactly the
cold path's arithmetic; a batch with no warm row runs the cold code unchanged.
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
class WarmRow:
    """How one row deviates from a cold start (all fields per row, normalised units).

    ``offset``: the schedule index of the first step (η_{offset+1} first; 0 = cold). ``frozen``:
    the leading actions d held at their initial values (their update is zero and they do not
    count in the norm). ``prior`` ``[T, D]`` and ``weights`` ``[T]``: the soft pull
    ``w_t (a_t − p_t)`` added to the field on the free actions (``None``: no pull).
    ``step_sizes``: a schedule of the row's own (the offset indexes it).
    """

    offset: int = 0
    frozen: int = 0
    prior: Tensor | None = None
    weights: Tensor | None = None
    step_sizes: tuple[float, ...] | None = None  # the row's own schedule (None: the shared one)
    #: (η_min, η_max): after its first step the row takes the secant (Barzilai–Borwein)
    #: step ``η = ⟨s, y⟩ / ⟨y, y⟩`` (s, y: the last change of iterate and of direction),
    #: clipped to these bounds, instead of its schedule. None: the schedule.
    secant: tuple[float, float] | None = None
    #: Leading actions left out of the norm though not frozen (a prefix the caller overwrites).
    measure_from: int = 0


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
        self.field = field
        self.step_sizes = float32_schedule(step_sizes)
        self.rows_evaluated = 0  # Σ NFE over everything this object ran
        self._x: Tensor | None = None  # [A, T, D] active iterates
        self._cond: Tensor | None = None  # [A, N, E]
        self._k: list[int] = []  # evaluations done per active row
        self._max_steps: list[int] = []
        self._tolerance: list[float] = []
        self._ids: list[int] = []
        self._norms: list[list[float]] = []
        self._offset: list[int] = []  # schedule offset per active row (0: cold)
        self._warm: list[bool] = []
        self._schedule: list[list[float]] = []  # η per row (the shared list unless warm)
        self._secant: list[tuple[float, float] | None] = []
        self._last: tuple[Tensor, Tensor] | None = None  # (x, g) of the previous step, if secant
        # Per active row, only while a warm row is active: the free-action mask [A, T, 1],
        # the soft pull's weights [A, T, 1] and prior [A, T, D]. None: the cold path.
        self._free: Tensor | None = None
        self._measured: Tensor | None = None
        self._pull: Tensor | None = None
        self._prior: Tensor | None = None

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
        warm: Sequence[WarmRow | None] | None = None,
    ) -> None:
        """Add rows: initial iterates ``x0 [b, T, D]``, their condition ``cond [b, N, E]``;
        ``warm[i]`` (or ``None``) makes row i a warm row (see ``WarmRow``)."""
        if not (len(row_ids) == x0.shape[0] == cond.shape[0] == len(max_steps) == len(tolerance)):
            raise ValueError("row_ids, x0, cond, max_steps and tolerance must agree in length")
        if any(k < 1 for k in max_steps):
            raise ValueError(f"max_steps must be ≥ 1, got {list(max_steps)}")
        if warm is not None and len(warm) != len(row_ids):
            raise ValueError("warm must have one entry (or None) per row")
        rows = [w if w is not None else _COLD for w in (warm or [None] * len(row_ids))]
        horizon = x0.shape[1]
        for w in rows:
            if w.offset < 0 or not 0 <= w.frozen < horizon or not 0 <= w.measure_from < horizon:
                raise ValueError(
                    f"warm rows need offset ≥ 0 and 0 ≤ frozen, measure_from < T = {horizon}, "
                    f"got {w}"
                )
        warm_rows = [not _is_cold(w) for w in rows]
        joined_warm = any(warm_rows)
        if joined_warm and self._free is None and self.active:
            extras = self._cold_extras(self.active, self._x)
            self._free, self._measured, self._pull, self._prior = extras
        if self._x is None or self.active == 0:
            self._x, self._cond = x0, cond
        else:
            assert self._cond is not None
            self._x = torch.cat([self._x, x0])
            self._cond = torch.cat([self._cond, cond])
        if joined_warm or self._free is not None:
            free, measured, pull, prior = self._extras(rows, x0)
            if self._free is None or self.active == 0:
                self._free, self._measured, self._pull, self._prior = free, measured, pull, prior
            else:
                assert self._measured is not None
                assert self._pull is not None and self._prior is not None
                self._free = torch.cat([self._free, free])
                self._measured = torch.cat([self._measured, measured])
                self._pull = torch.cat([self._pull, pull])
                self._prior = torch.cat([self._prior, prior])
        self._offset += [w.offset for w in rows]
        self._schedule += [
            self.step_sizes if w.step_sizes is None else float32_schedule(w.step_sizes)
            for w in rows
        ]
        self._warm += warm_rows
        self._secant += [w.secant for w in rows]
        if self._last is not None:  # rows joining a secant batch: no previous step yet
            self._last = (torch.cat([self._last[0], x0]), torch.cat([self._last[1], x0 * 0]))
        self._k += [0] * len(row_ids)
        self._max_steps += [int(k) for k in max_steps]
        # τ compared in float32, as the norms are computed.
        with np.errstate(over="ignore"):  # τ beyond float32 becomes inf, as in torch
            self._tolerance += [float(np.float32(t)) for t in tolerance]
        self._ids += list(row_ids)
        self._norms += [[] for _ in row_ids]

    @staticmethod
    def _cold_extras(n: int, like: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        assert like is not None
        _, horizon, dim = like.shape
        free = torch.ones(n, horizon, 1, dtype=like.dtype, device=like.device)
        measured = torch.ones(n, horizon, 1, dtype=like.dtype, device=like.device)
        pull = torch.zeros(n, horizon, 1, dtype=like.dtype, device=like.device)
        prior = torch.zeros(n, horizon, dim, dtype=like.dtype, device=like.device)
        return free, measured, pull, prior

    @staticmethod
    def _extras(rows: Sequence[WarmRow], x0: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        free, measured, pull, prior = GeCOOptimization._cold_extras(len(rows), x0)
        for i, w in enumerate(rows):
            free[i, : w.frozen] = 0.0
            measured[i, : max(w.frozen, w.measure_from)] = 0.0
            if w.prior is not None and w.weights is not None:
                weights = w.weights.to(x0.device, x0.dtype).clone()
                weights[: w.frozen] = 0.0
                pull[i, :, 0] = weights
                prior[i] = w.prior.to(x0.device, x0.dtype)
        return free, measured, pull, prior

    def step(self) -> list[RowResult]:
        """One field evaluation of every active row; returns the rows that finished."""
        if self.active == 0:
            return []
        assert self._x is not None and self._cond is not None
        v = self.field(self._x, self._cond)  # [A, T, D]
        self.rows_evaluated += self.active
        measured = v
        if self._free is not None:  # warm rows active: pull towards the prior, hold the prefix
            assert self._measured is not None
            assert self._pull is not None and self._prior is not None
            v = (v + self._pull * (self._x - self._prior)) * self._free
            measured = v * self._measured
        secant: list[float | None] = [None] * self.active
        if self._last is not None:  # with the norms in the same host sync: ⟨s, y⟩, ⟨y, y⟩
            s_, y_ = (self._x - self._last[0]).flatten(1), (v - self._last[1]).flatten(1)
            sums = torch.stack(
                [
                    torch.linalg.vector_norm(measured.flatten(1), dim=1),
                    (s_ * y_).sum(1),
                    (y_ * y_).sum(1),
                ]
            ).tolist()
            norms = sums[0]
            secant = [
                self._secant_eta(i, sy, yy)
                for i, (sy, yy) in enumerate(zip(sums[1], sums[2], strict=True))
            ]
        else:
            norms = torch.linalg.vector_norm(measured.flatten(1), dim=1).tolist()  # one host sync
        etas: list[float] = []
        finished: list[int] = []
        converged: list[bool] = []
        for i, n in enumerate(norms):
            self._norms[i].append(n)
            self._k[i] += 1
            done = n < self._tolerance[i]
            converged.append(done)
            # Converged rows keep a_k (Algorithm 1 breaks before the update); the others step.
            schedule = self._schedule[i]
            index = min(self._k[i] - 1 + self._offset[i], len(schedule) - 1)
            step = secant[i]
            etas.append(0.0 if done else schedule[index] if step is None else step)
            if done or self._k[i] >= self._max_steps[i]:
                finished.append(i)
        if any(b is not None for b in self._secant):
            self._last = (self._x, v)
        if all(e == etas[0] for e in etas):  # the common case: one η for the whole batch
            if etas[0] != 0.0:
                self._x = self._x - v * etas[0]
        else:
            per_row = torch.tensor(etas, dtype=v.dtype).to(v.device, non_blocking=True)
            self._x = self._x - v * per_row[:, None, None]
        return self._retire(finished, converged) if finished else []

    def _secant_eta(self, i: int, sy: float, yy: float) -> float | None:
        bounds = self._secant[i]
        if bounds is None or self._k[i] == 0 or not yy > 0.0:
            return None
        eta = min(max(sy / yy, bounds[0]), bounds[1])
        return float(np.float32(eta))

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
            if self._free is not None:
                assert self._measured is not None
                assert self._pull is not None and self._prior is not None
                self._free, self._measured = self._free[index], self._measured[index]
                self._pull, self._prior = self._pull[index], self._prior[index]
        else:
            self._x = self._cond = None
        self._offset = [self._offset[i] for i in kept]
        self._schedule = [self._schedule[i] for i in kept]
        self._secant = [self._secant[i] for i in kept]
        if self._last is not None:
            if kept and any(b is not None for b in self._secant):
                self._last = (self._last[0][index], self._last[1][index])
            else:
                self._last = None
        self._warm = [self._warm[i] for i in kept]
        if self._free is not None and not any(self._warm):
            self._free = self._measured = self._pull = self._prior = None  # the cold path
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
    warm: Sequence[WarmRow | None] | None = None,
) -> tuple[list[RowResult], int]:
    """Run Algorithm 1 on a batch to completion; results in row order and rows evaluated."""
    opt = GeCOOptimization(field, step_sizes)
    opt.join(range(x0.shape[0]), x0, cond, max_steps, tolerance, warm)
    results: list[RowResult] = []
    while opt.active:
        results += opt.step()
    results.sort(key=lambda r: r.row_id)
    return results, opt.rows_evaluated


_COLD = WarmRow()


def _is_cold(w: WarmRow) -> bool:
    no_pull = w.prior is None or w.weights is None
    plain = w.step_sizes is None and not w.secant and w.measure_from == 0
    return w.offset == 0 and w.frozen == 0 and no_pull and plain


def float32_schedule(step_sizes: Sequence[float]) -> list[float]:
    """η_k as float32 values, so the update rounds exactly as a float32 tensor of them would
    (numpy's and torch's double → float32 conversions both round to nearest)."""
    if not step_sizes:
        raise ValueError("step_sizes must not be empty")
    return np.asarray(step_sizes, dtype=np.float64).astype(np.float32).tolist()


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


def rf_euler_warm(
    field: TimeField,
    prior: Tensor,
    cond: Tensor,
    steps: int,
    skip: int,
    noise: Tensor,
    held: Sequence[int],
) -> Tensor:
    """Rectified flow from a prior (SDEdit): start at t₀ = 1 − skip/steps from
    ``(1−t₀)·prior + t₀·noise`` and take the remaining ``steps − skip`` Euler steps.

    ``held[i]``: row i's first actions are re-imposed before every step at that step's level,
    ``(1−t)·prior + t·noise`` (replacement inpainting), so they end at the prior. ``skip = 0``
    with nothing held is ``rf_euler_sample`` from ``noise``."""
    if not 0 <= skip < steps:
        raise ValueError(f"need 0 ≤ skip < steps, got skip={skip}, steps={steps}")
    dt = 1.0 / steps
    mask = torch.zeros(prior.shape[0], prior.shape[1], 1, device=prior.device, dtype=prior.dtype)
    for i, d in enumerate(held):
        mask[i, :d] = 1.0
    t0 = 1.0 - skip * dt
    x = (1.0 - t0) * prior + t0 * noise
    for i in range(skip, steps):
        t = 1.0 - i * dt
        x = torch.where(mask > 0, (1.0 - t) * prior + t * noise, x)
        x = x - dt * field(x, cond, torch.full((x.shape[0],), t, device=x.device))
    return torch.where(mask > 0, prior, x)


def fm_loss_proxy(
    field: TimeField, actions: Tensor, cond: Tensor, noise: Tensor, t: float
) -> Tensor:
    """Flow-matching-loss OOD proxy (Diff-DAgger style, one sample at fixed t): ``[B]``.

    ``‖f(x_t, t, c) − (ε − a)‖²`` with ``x_t = (1−t)a + tε``; costs one more field evaluation.
    """
    tt = torch.full((actions.shape[0],), t, device=actions.device)
    x_t = (1.0 - t) * actions + t * noise
    return (field(x_t, cond, tt) - (noise - actions)).flatten(1).pow(2).sum(dim=1)
