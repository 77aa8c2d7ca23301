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


@dataclass
class _Rows:
    """The state of the active rows, one entry (or tensor row) per row, kept aligned: every
    join concatenates all of it and every retirement selects all of it (``concat``, ``select``).

    The warm tensors (``free``, ``measured``, ``pull``, ``prior``) exist only while a warm row
    is active (``None``: every row is cold, and a step is the cold path's arithmetic); ``last``
    (the previous step's iterate and direction) only while a row takes secant steps.
    """

    ids: list[int]
    k: list[int]  # evaluations done
    max_steps: list[int]
    tolerance: list[float]  # compared in float32, as the norms are computed
    offset: list[int]  # schedule offset (0: cold)
    schedule: list[list[float]]  # η per row (the shared list unless the row has its own)
    secant: list[tuple[float, float] | None]
    warm: list[bool]
    norms: list[list[float]]
    x: Tensor  # [A, T, D] iterates
    cond: Tensor  # [A, N, E]
    free: Tensor | None = None  # [A, T, 1]: 0 on held actions
    measured: Tensor | None = None  # [A, T, 1]: 0 on actions left out of the norm
    pull: Tensor | None = None  # [A, T, 1]: the soft pull's weights
    prior: Tensor | None = None  # [A, T, D]: what it pulls towards
    last_x: Tensor | None = None  # [A, T, D]
    last_g: Tensor | None = None  # [A, T, D]
    #: Whether ``free`` / ``measured`` hold any zero (multiplying by ones is exact, so a
    #: step skips the product when they do not).
    holds: bool = False
    masks: bool = False

    _LISTS = ("ids", "k", "max_steps", "tolerance", "offset", "schedule", "secant", "warm", "norms")
    _TENSORS = ("x", "cond", "free", "measured", "pull", "prior", "last_x", "last_g")

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def any_secant(self) -> bool:
        return any(b is not None for b in self.secant)

    def with_warm_tensors(self) -> None:
        """Give cold rows the neutral warm tensors (no hold, no pull), before a warm row joins."""
        if self.free is None:
            self.free, self.measured, self.pull, self.prior = _neutral(len(self), self.x)

    def concat(self, other: _Rows) -> None:
        for name in self._LISTS:
            getattr(self, name).extend(getattr(other, name))
        for name in self._TENSORS:
            mine, theirs = getattr(self, name), getattr(other, name)
            if mine is not None and theirs is not None:
                setattr(self, name, torch.cat([mine, theirs]))
        self.holds = self.holds or other.holds
        self.masks = self.masks or other.masks

    def select(self, kept: list[int]) -> None:
        """Keep only rows ``kept`` (ascending). A contiguous run is a slice, not a gather."""
        for name in self._LISTS:
            values = getattr(self, name)
            setattr(self, name, [values[i] for i in kept])
        first, last = kept[0], kept[-1]
        if last - first + 1 == len(kept):
            index: slice | Tensor = slice(first, last + 1)
        else:
            index = torch.tensor(kept).to(self.x.device, non_blocking=True)
        for name in self._TENSORS:
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value[index])
        if not any(self.warm):  # the cold path again
            self.free = self.measured = self.pull = self.prior = None
            self.holds = self.masks = False
        if not self.any_secant:
            self.last_x = self.last_g = None


class GeCOOptimization:
    """Algorithm 1 over a changing set of rows: ``a ← a − η_k f(a, s)`` until ``‖f‖ < τ``.

    Per-row bookkeeping (k, K_max, τ, r_k) lives in Python lists on the host, not in tensors:
    at the batch sizes a server sees (1–32 rows) a dozen tiny tensor ops per step cost more
    than the decisions they encode, and the norms must come to the host anyway for early exit.
    So a step is one field evaluation, one norm reduction, one host sync and one update; the
    warm terms are applied only while a warm row is active, and only those that change a value.
    """

    def __init__(self, field: Field, step_sizes: Sequence[float]) -> None:
        self.field = field
        self.step_sizes = float32_schedule(step_sizes)
        self.rows_evaluated = 0  # Σ NFE over everything this object ran
        self._rows: _Rows | None = None

    @property
    def active(self) -> int:
        return 0 if self._rows is None else len(self._rows)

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
        with np.errstate(over="ignore"):  # τ beyond float32 becomes inf, as in torch
            tolerances = [float(np.float32(t)) for t in tolerance]
        new = _Rows(
            ids=list(row_ids),
            k=[0] * len(row_ids),
            max_steps=[int(k) for k in max_steps],
            tolerance=tolerances,
            offset=[w.offset for w in rows],
            schedule=[
                self.step_sizes if w.step_sizes is None else float32_schedule(w.step_sizes)
                for w in rows
            ],
            secant=[w.secant for w in rows],
            warm=warm_rows,
            norms=[[] for _ in row_ids],
            x=x0,
            cond=cond,
        )
        current = self._rows
        if any(warm_rows) or (current is not None and current.free is not None):
            new.free, new.measured, new.pull, new.prior = _neutral(len(rows), x0)
            _apply_warm(new, rows)
            if current is not None:
                current.with_warm_tensors()
        if current is None:
            self._rows = new  # a secant row's previous step is set by the first step
            return
        if current.last_x is not None:  # rows joining a secant batch: no previous step yet
            new.last_x, new.last_g = x0, x0 * 0
        current.concat(new)

    def step(self) -> list[RowResult]:
        """One field evaluation of every active row; returns the rows that finished."""
        rows = self._rows
        if rows is None:
            return []
        x = rows.x
        v = self.field(x, rows.cond)  # [A, T, D]
        self.rows_evaluated += len(rows)
        measured = v
        if rows.free is not None:  # warm rows active: pull towards the prior, hold the prefix
            assert rows.pull is not None and rows.prior is not None
            assert rows.measured is not None
            v = v + rows.pull * (x - rows.prior)
            if rows.holds:
                v = v * rows.free
            measured = v * rows.measured if rows.masks else v
        secant: list[float | None] | None = None
        if rows.last_x is not None:  # with the norms in the same host sync: ⟨s, y⟩, ⟨y, y⟩
            assert rows.last_g is not None
            s_, y_ = (x - rows.last_x).flatten(1), (v - rows.last_g).flatten(1)
            sums = torch.stack(
                [
                    torch.linalg.vector_norm(measured.flatten(1), dim=1),
                    (s_ * y_).sum(1),
                    (y_ * y_).sum(1),
                ]
            ).tolist()
            norms = sums[0]
            secant = [
                self._secant_eta(rows, i, sy, yy)
                for i, (sy, yy) in enumerate(zip(sums[1], sums[2], strict=True))
            ]
        else:
            norms = torch.linalg.vector_norm(measured.flatten(1), dim=1).tolist()  # one host sync
        etas: list[float] = []
        finished: list[int] = []
        converged: list[bool] = []
        k, tolerance, max_steps = rows.k, rows.tolerance, rows.max_steps
        for i, n in enumerate(norms):
            rows.norms[i].append(n)
            k[i] += 1
            done = n < tolerance[i]
            converged.append(done)
            # Converged rows keep a_k (Algorithm 1 breaks before the update); the others step.
            if done:
                etas.append(0.0)
            elif secant is not None and (eta := secant[i]) is not None:
                etas.append(eta)
            else:
                schedule = rows.schedule[i]
                etas.append(schedule[min(k[i] - 1 + rows.offset[i], len(schedule) - 1)])
            if done or k[i] >= max_steps[i]:
                finished.append(i)
        if rows.any_secant:
            rows.last_x, rows.last_g = x, v
        eta0 = etas[0]
        if all(e == eta0 for e in etas):  # the common case: one η for the whole batch
            if eta0 != 0.0:
                rows.x = x - v * eta0
        else:
            per_row = torch.tensor(etas, dtype=v.dtype).to(v.device, non_blocking=True)
            rows.x = x - v * per_row[:, None, None]
        return self._retire(finished, converged) if finished else []

    @staticmethod
    def _secant_eta(rows: _Rows, i: int, sy: float, yy: float) -> float | None:
        bounds = rows.secant[i]
        if bounds is None or rows.k[i] == 0 or not yy > 0.0:
            return None
        eta = min(max(sy / yy, bounds[0]), bounds[1])
        return float(np.float32(eta))

    def _retire(self, finished: list[int], converged: list[bool]) -> list[RowResult]:
        rows = self._rows
        assert rows is not None
        results = [
            RowResult(
                row_id=rows.ids[i],
                actions=rows.x[i],
                nfe=rows.k[i],
                converged=converged[i],
                residual_norms=tuple(rows.norms[i]),
            )
            for i in finished
        ]
        if len(finished) == len(rows):
            self._rows = None
        else:
            gone = set(finished)
            rows.select([i for i in range(len(rows)) if i not in gone])
        return results


def _neutral(n: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Warm tensors of rows that neither hold, leave out nor pull anything."""
    _, horizon, dim = like.shape
    free = torch.ones(n, horizon, 1, dtype=like.dtype, device=like.device)
    measured = torch.ones(n, horizon, 1, dtype=like.dtype, device=like.device)
    pull = torch.zeros(n, horizon, 1, dtype=like.dtype, device=like.device)
    prior = torch.zeros(n, horizon, dim, dtype=like.dtype, device=like.device)
    return free, measured, pull, prior


def _apply_warm(new: _Rows, rows: Sequence[WarmRow]) -> None:
    """Write the rows' holds, measured parts and soft pulls into ``new``'s warm tensors."""
    assert new.free is not None and new.measured is not None
    assert new.pull is not None and new.prior is not None
    for i, w in enumerate(rows):
        if w.frozen:
            new.free[i, : w.frozen] = 0.0
            new.holds = True
        if max(w.frozen, w.measure_from):
            new.measured[i, : max(w.frozen, w.measure_from)] = 0.0
            new.masks = True
        if w.prior is not None and w.weights is not None:
            weights = w.weights.to(new.x.device, new.x.dtype).clone()
            weights[: w.frozen] = 0.0
            new.pull[i, :, 0] = weights
            new.prior[i] = w.prior.to(new.x.device, new.x.dtype)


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
