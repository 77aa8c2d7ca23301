"""What the scheduler queues and computes: jobs (a planned call and its prepared observation),
batch jobs (many planned items of one ``/score`` request), their results, the observer hook,
and how answers reach the event loop.

Work has a class (:data:`WORK_CLASSES`): ``live`` — a :class:`Job`, one robot's call from any
transport — and ``batch`` — a :class:`BatchJob`, items of an offline scoring job, computed
only with the capacity live calls leave (``scheduler.py``)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from torch import Tensor

from geco.plan import CallPlan
from geco.policy import PolicyOutput

#: The classes of work a scheduler knows, in priority order.
WorkClass = Literal["live", "batch"]
WORK_CLASSES: tuple[WorkClass, ...] = ("live", "batch")


@dataclass(eq=False)  # identity, not field equality: jobs are found in the queue by identity
class Job:
    """A validated request waiting for, or in, compute."""

    batch: dict[str, Tensor]  # prepared observation, leading dimension 1
    #: The call's plan (``GeCOPolicy.plan``): its rows, budgets, seed, score and calibration.
    plan: CallPlan
    deadline: float | None  # time.monotonic() value, or None
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[JobResult]
    enqueued: float = field(default_factory=time.perf_counter)
    started: float = 0.0
    #: Called on the worker thread with the result, before the event loop is woken: a
    #: transport that can send from there answers the client without waiting for the loop.
    #: It must be quick and thread-safe; what it raises is logged, never the job's error.
    on_done: Callable[[JobResult], None] | None = None
    #: Batch steps that ran while this call waited in the queue (the scheduler keeps it at
    #: most one: a live call waits behind batch work for at most the step already running).
    batch_steps_waited: int = 0


@dataclass(frozen=True)
class JobResult:
    output: PolicyOutput
    queue_s: float
    compute_s: float
    #: Rows of the compute step that finished the call (its own and other calls' rows that
    #: shared the step): how batched it ran.
    step_rows: int = 1


@dataclass(eq=False)
class BatchJob:
    """Items of a batch job, planned: computed in the ``batch`` class, a few at a time as
    capacity allows, and answered together (``future``: every item's output, in order).

    ``batch``: the items' prepared observations, leading dimension one per item; ``plans``:
    their plans, in the same order. The worker thread alone advances ``admitted``, ``outputs``
    and ``left``. ``on_computing``, when given, is called on ``loop`` once every item has been
    admitted to compute (none is queued any more; the job's producer may prepare the next)."""

    batch: dict[str, Tensor]
    plans: list[CallPlan]
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[list[PolicyOutput]]
    enqueued: float = field(default_factory=time.perf_counter)
    admitted: int = 0  # items joined to the batch executor so far
    on_computing: Callable[[], None] | None = None
    #: ``[n, T, D]``: the items' initial noise, drawn from their seeds when they were prepared
    #: (``GeCOPolicy.initial_noise``), so the worker does not draw it (None: it does).
    noise: Tensor | None = None
    outputs: list[PolicyOutput | None] = field(init=False)
    left: int = field(init=False)  # items not yet answered

    def __post_init__(self) -> None:
        if not self.plans:
            raise ValueError("a batch job needs at least one item")
        self.outputs = [None] * len(self.plans)
        self.left = len(self.plans)

    @property
    def size(self) -> int:
        return len(self.plans)

    @property
    def waiting(self) -> int:
        """Items not yet admitted to compute."""
        return len(self.plans) - self.admitted

    def admit(self, free_rows: int, force: bool) -> tuple[list[tuple[BatchItem, CallPlan]], int]:
        """The next items whose rows fit in ``free_rows`` (at least one when ``force``), as
        (tag, plan), and the index of the first: its observations are ``batch[first:…]``."""
        first = self.admitted
        taken: list[tuple[BatchItem, CallPlan]] = []
        while self.admitted < len(self.plans):
            plan = self.plans[self.admitted]
            if plan.row_count > free_rows and (taken or not force):
                break
            taken.append((BatchItem(self, self.admitted), plan))
            free_rows -= plan.row_count
            self.admitted += 1
        return taken, first

    def rows(self, first: int, count: int) -> dict[str, Tensor]:
        """The prepared observations of items ``first … first + count − 1`` (views)."""
        if first == 0 and count == len(self.plans):
            return self.batch
        return {k: v[first : first + count] for k, v in self.batch.items()}

    def noise_of(self, first: int, count: int) -> Tensor | None:
        """The initial noise of items ``first … first + count − 1`` (a view), if drawn."""
        return None if self.noise is None else self.noise[first : first + count]

    def finish(self, index: int, output: PolicyOutput) -> bool:
        """Record item ``index``'s output; True when it was the last one left."""
        self.outputs[index] = output
        self.left -= 1
        return self.left == 0


@dataclass(frozen=True, eq=False)
class BatchItem:
    """One item of a batch job in the executor: its tag."""

    job: BatchJob
    index: int


class SchedulerObserver:
    """What the scheduler reports as it works (the metrics hook); methods may be no-ops."""

    def queue_depth(self, depth: int) -> None:
        """Live calls waiting (the queue ``--max-queue-size`` bounds)."""

    def batch(self, rows: int) -> None:
        """The rows one compute step evaluates (any class)."""

    def result(self, result: JobResult) -> None:
        """A live call answered."""

    def class_queue_depth(self, work: WorkClass, depth: int) -> None:
        """Waiting work of one class: live calls, or batch items not yet computing."""

    def class_batch(self, work: WorkClass, rows: int) -> None:
        """The rows one compute step of ``work`` evaluates."""

    def batch_outputs(self, outputs: list[PolicyOutput]) -> None:
        """Batch items answered (their NFE and OOD, never a request's latency)."""


def set_results(results: list[tuple[asyncio.Future[JobResult], JobResult]]) -> None:
    for future, result in results:
        if not future.done():
            future.set_result(result)


def set_exception(future: asyncio.Future[Any], exc: BaseException) -> None:
    if not future.done():
        future.set_exception(exc)


def set_outputs(jobs: list[BatchJob]) -> None:
    for job in jobs:
        if not job.future.done():
            job.future.set_result([out for out in job.outputs if out is not None])


def fail(job: Job | BatchJob, exc: BaseException) -> None:
    job.loop.call_soon_threadsafe(set_exception, job.future, exc)
