"""What the scheduler queues and computes: jobs (a planned call and its prepared observation),
their results, the observer hook, and how answers reach the event loop."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from torch import Tensor

from geco.plan import CallPlan
from geco.policy import PolicyOutput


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


@dataclass(frozen=True)
class JobResult:
    output: PolicyOutput
    queue_s: float
    compute_s: float
    #: Rows of the compute step that finished the call (its own and other calls' rows that
    #: shared the step): how batched it ran.
    step_rows: int = 1


class SchedulerObserver:
    """What the scheduler reports as it works (the metrics hook); methods may be no-ops."""

    def queue_depth(self, depth: int) -> None: ...

    def batch(self, rows: int) -> None:
        """The rows one compute step evaluates."""

    def result(self, result: JobResult) -> None: ...


def set_results(results: list[tuple[asyncio.Future[JobResult], JobResult]]) -> None:
    for future, result in results:
        if not future.done():
            future.set_result(result)


def set_exception(future: asyncio.Future[JobResult], exc: BaseException) -> None:
    if not future.done():
        future.set_exception(exc)


def fail(job: Job, exc: BaseException) -> None:
    job.loop.call_soon_threadsafe(set_exception, job.future, exc)
