"""Executing plans: the method's samplers behind one interface.

A ``CallExecutor`` takes planned calls (``join``), advances them one field evaluation at a
time (``step``) and hands back each call's ``PolicyOutput`` as soon as all its rows are done.
``GeCOPolicy.infer`` runs one to completion; the server's scheduler keeps one running and joins
arriving calls between steps where the sampler allows it (``joins_mid_run``).

- ``DescentExecutor``: GeCO's descent (``geco.sampler.GeCOOptimization``). Cold rows start
  from the call's noise; warm rows from its ``WarmStart`` (a warm descent: schedule offset,
  held prefix, soft prior); a probe row from the call's noise. Rows of any calls share every
  step, and a call may join while others are mid-descent.
- ``EulerExecutor``: rectified flow's fixed-step Euler sampler; the calls joined since the
  last step run as one batch in the next step (a time-conditioned field cannot take rows
  mid-schedule).

Each call is answered with its tag, so a caller finds its own (the scheduler tags with jobs).
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from geco.ood import OODSignals
from geco.plan import CallKind, CallPlan, WarmPrior
from geco.sampler import Field, GeCOOptimization, RowResult, WarmRow

Batch = Mapping[str, Tensor]


@dataclass(frozen=True)
class WarmStart:
    """A checked warm start, ready for the sampler: ``x0`` ``[T, D]`` normalised (GeCO's
    initial iterate; rectified flow's clean prior), ``row`` (``WarmRow`` for GeCO, ``None``
    for rectified flow), and what ``finish_rows`` needs."""

    prev_actions: np.ndarray  # [n, D] float32, robot units (a private copy)
    inference_delay: int
    x0: Tensor  # prev_actions normalised and extended to the horizon
    row: WarmRow | None


@dataclass(frozen=True)
class PolicyOutput:
    actions: np.ndarray  # [T_a, d_a] float32, robot units
    nfe: int  # field evaluations this call's sampling used
    converged: bool  # ‖f‖ fell below τ (always False for rectified flow: it has no such test)
    ood_score: float  # GeCO: ‖f(â, s)‖₂; rectified flow: the flow-matching-loss proxy
    ood: bool
    seed: int
    residual_norms: tuple[float, ...] = field(default=())
    signals: OODSignals | None = None
    warm_started: bool = False  # the descent started from prev_actions, not from noise
    #: Field evaluations of the cold probe row of a warm call (0: none). Not in ``nfe``: the
    #: probe runs beside the warm row in the same batch; ``ood_score`` and ``signals`` are its.
    probe_nfe: int = 0
    probe_residual_norms: tuple[float, ...] = field(default=())  # the probe row's r_k
    kind: CallKind = CallKind.COLD  # the call's kind (its plan's)


class Policy(Protocol):
    """What an executor asks of the policy it executes plans for (``GeCOPolicy``)."""

    rows_evaluated: int  # Σ NFE; executors add what they evaluate

    @property
    def field(self) -> Field:
        """The stationary field ``f(x, cond)`` the descent evaluates."""
        ...

    @property
    def step_sizes(self) -> list[float]:
        """η_k as float32 values."""
        ...

    def encode_prepared(self, batch: Batch) -> Tensor: ...

    def initial_noise(self, seed: int) -> Tensor: ...

    def warm_start(self, prior: WarmPrior, seed: int, noise: Tensor | None = None) -> WarmStart: ...

    def outputs(
        self,
        plans: Sequence[CallPlan],
        rows: Sequence[RowResult],
        warm: Sequence[WarmStart | None],
        probes: Sequence[RowResult | None],
    ) -> list[PolicyOutput]: ...

    def sample_rf(
        self,
        x0: Tensor,
        cond: Tensor,
        steps: Sequence[int],
        seeds: Sequence[int],
        warm: Sequence[WarmStart | None] | None = None,
    ) -> list[PolicyOutput]: ...


class CallExecutor(Protocol):
    #: Calls may join between steps of calls already running (iteration-level batching).
    joins_mid_run: bool

    @property
    def active_rows(self) -> int:
        """Rows the next step evaluates."""
        ...

    def join(
        self,
        calls: Sequence[tuple[Hashable, CallPlan]],
        batch: Batch,
        noise: Tensor | None = None,
    ) -> None:
        """Start ``calls`` (tag, plan) on their prepared observations (leading dimension = one
        per call, in order). ``noise`` ``[n, T, D]``: each call's initial noise, drawn from its
        seed already (``policy.initial_noise``; off the thread that steps); else drawn here."""
        ...

    def step(self) -> list[tuple[Hashable, PolicyOutput]]:
        """One step; the calls it finished, as (tag, output)."""
        ...

    def running(self) -> list[Hashable]:
        """Tags of the calls joined and not yet answered."""
        ...


@dataclass(eq=False)
class _Flight:
    """A call in the descent: its plan, its warm start, and the rows it still waits for."""

    tag: Hashable
    plan: CallPlan
    warm: WarmStart | None
    row: RowResult | None = None
    probe: RowResult | None = None

    @property
    def complete(self) -> bool:
        return self.row is not None and (self.plan.probe is None or self.probe is not None)


class DescentExecutor:
    joins_mid_run = True

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.optimization = GeCOOptimization(policy.field, policy.step_sizes)
        self._rows: dict[int, tuple[_Flight, bool]] = {}  # row id → (its call, is the probe)
        self._flights: list[_Flight] = []  # calls in the descent, in joining order
        self._next_id = 0

    @property
    def active_rows(self) -> int:
        return self.optimization.active

    def running(self) -> list[Hashable]:
        return [f.tag for f in self._flights]

    def join(
        self,
        calls: Sequence[tuple[Hashable, CallPlan]],
        batch: Batch,
        noise: Tensor | None = None,
    ) -> None:
        if not calls:
            return
        policy = self.policy
        cond = policy.encode_prepared(batch)  # once per planning call
        flights: list[_Flight] = []
        x0: list[Tensor] = []
        probes: list[int] = []  # index of the call of each probe row
        probe_x0: list[Tensor] = []
        for i, (tag, plan) in enumerate(calls):
            drawn = policy.initial_noise(plan.seed) if noise is None else noise[i]
            warm = None
            if plan.warm is not None:
                warm = policy.warm_start(plan.warm, plan.seed, drawn)
            flights.append(_Flight(tag, plan, warm))
            x0.append(drawn if warm is None else warm.x0)
            if plan.probe is not None:
                probes.append(i)
                probe_x0.append(drawn)
        own = [f.plan.rows[0] for f in flights]
        probe_rows = [flights[i].plan.rows[1] for i in probes]
        first = self._next_id
        ids = list(range(first, first + len(flights) + len(probes)))
        self._next_id += len(ids)
        if not probes:
            rows_cond = cond
        elif len(probes) == len(flights):  # every call probes (all warm): no gather
            rows_cond = torch.cat([cond, cond])
        else:
            rows_cond = torch.cat([cond, cond[probes]])
        # Cold calls whose noise came drawn start from it as it is: no stacking row by row.
        cold = not probes and all(f.warm is None for f in flights)
        self.optimization.join(
            ids,
            noise if noise is not None and cold else torch.stack(x0 + probe_x0),
            rows_cond,
            [r.max_steps for r in own + probe_rows],
            [r.tolerance for r in own + probe_rows],
            [f.warm.row if f.warm is not None else None for f in flights] + [None] * len(probes),
        )
        for row_id, flight in zip(ids, flights, strict=False):
            self._rows[row_id] = (flight, False)
        for row_id, i in zip(ids[len(flights) :], probes, strict=True):
            self._rows[row_id] = (flights[i], True)
        self._flights += flights

    def step(self) -> list[tuple[Hashable, PolicyOutput]]:
        if not self.optimization.active:
            return []
        evaluated = self.optimization.rows_evaluated
        done: list[_Flight] = []
        for r in self.optimization.step():
            flight, is_probe = self._rows.pop(r.row_id)
            if is_probe:
                flight.probe = r
            else:
                flight.row = r
            if flight.complete:
                done.append(flight)
        self.policy.rows_evaluated += self.optimization.rows_evaluated - evaluated
        if not done:
            return []
        gone = {id(f) for f in done}
        self._flights = [f for f in self._flights if id(f) not in gone]
        outputs = self.policy.outputs(
            [f.plan for f in done],
            [f.row for f in done if f.row is not None],
            [f.warm for f in done],
            [f.probe for f in done],
        )
        return [(f.tag, out) for f, out in zip(done, outputs, strict=True)]


class EulerExecutor:
    joins_mid_run = False

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self._calls: list[tuple[Hashable, CallPlan]] = []
        self._batches: list[Batch] = []
        self._noise: list[Tensor | None] = []  # each call's drawn noise (None: not yet)

    @property
    def active_rows(self) -> int:
        return len(self._calls)

    def running(self) -> list[Hashable]:
        return [tag for tag, _ in self._calls]

    def join(
        self,
        calls: Sequence[tuple[Hashable, CallPlan]],
        batch: Batch,
        noise: Tensor | None = None,
    ) -> None:
        if calls:
            self._calls += calls
            self._batches.append(batch)
            self._noise += [None] * len(calls) if noise is None else list(noise)

    def step(self) -> list[tuple[Hashable, PolicyOutput]]:
        if not self._calls:
            return []
        calls, batches, drawn = self._calls, self._batches, self._noise
        self._calls, self._batches, self._noise = [], [], []
        policy = self.policy
        if len(batches) == 1:
            batch = batches[0]
        else:
            batch = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
        cond = policy.encode_prepared(batch)
        plans = [plan for _, plan in calls]
        warm = [None if p.warm is None else policy.warm_start(p.warm, p.seed) for p in plans]
        x0 = torch.stack(
            [
                w.x0 if w is not None else n if n is not None else policy.initial_noise(p.seed)
                for p, w, n in zip(plans, warm, drawn, strict=True)
            ]
        )
        outputs = policy.sample_rf(
            x0, cond, [p.max_steps for p in plans], [p.seed for p in plans], warm
        )
        return [
            (tag, replace(out, kind=plan.kind))
            for (tag, plan), out in zip(calls, outputs, strict=True)
        ]
