"""What the scheduler queues and computes: jobs, their flights through the optimisation,
their results, the observer hook, and how answers reach the event loop."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from torch import Tensor

from geco.policy import PolicyOutput, WarmStart
from geco.sampler import RowResult


@dataclass(eq=False)  # identity, not field equality: jobs are found in the queue by identity
class Job:
    """A validated request waiting for, or in, compute."""

    batch: dict[str, Tensor]  # prepared observation, leading dimension 1
    max_steps: int
    tolerance: float
    seed: int
    deadline: float | None  # time.monotonic() value, or None
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future[JobResult]
    enqueued: float = field(default_factory=time.perf_counter)
    started: float = 0.0
    #: The robot's unexecuted actions ``[n, D]`` robot units, already checked by
    #: ``GeCOPolicy.check_warm_start``; None: a cold start.
    prev_actions: np.ndarray | None = None
    inference_delay: int = 0  # the reply's first d actions are prev_actions[:d]
    #: Called on the worker thread with the result, before the event loop is woken: a
    #: transport that can send from there answers the client without waiting for the loop.
    #: It must be quick and thread-safe; what it raises is logged, never the job's error.
    on_done: Callable[[JobResult], None] | None = None


@dataclass(eq=False)
class Flight:
    """A job in the optimisation: its warm start and the rows it still waits for."""

    job: Job
    warm: WarmStart | None
    probe: bool  # a probe row was joined for it
    row: RowResult | None = None
    probe_row: RowResult | None = None

    @property
    def complete(self) -> bool:
        return self.row is not None and (not self.probe or self.probe_row is not None)


@dataclass(frozen=True)
class JobResult:
    output: PolicyOutput
    queue_s: float
    compute_s: float


class SchedulerObserver:
    """What the scheduler reports as it works (the metrics hook); methods may be no-ops."""

    def queue_depth(self, depth: int) -> None: ...

    def batch(self, rows: int) -> None: ...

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
