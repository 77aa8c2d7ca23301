"""One scheduler per model: owns the torch model on a worker thread and batches across clients.

Front ends (on the event loop) validate a request, plan it (``GeCOPolicy.plan``: its rows,
budgets, score and calibration) and ``await submit(job)``; the worker thread executes the plans
(``GeCOPolicy.executor``) and does all torch work, so the event loop never blocks on a model.
The scheduler decides only when calls start: how many rows each takes is the plan's.

Batching modes:

- ``iteration`` (default, where the method's executor lets calls join mid-run — GeCO's
  descent): because the field has no time input, a call that arrives while others are
  mid-optimisation joins them at the next step, and finished rows leave at once (per-row early
  exit). Rows keep their own K_max, τ, seed and warm start, and a call is answered when all its
  rows (its own and, for a warm call the model probes, the probe row) have finished.
- ``batch``: a batch runs to completion before the next starts; the next gathers queued calls
  up to ``max_batch_size`` rows, waiting at most ``max_queue_delay_us`` for stragglers.
- ``none``: one call at a time (what openpi's server does), for comparison.

In every mode a compute step holds at most ``max_batch_size`` rows, counted from the plans; a
single call is never split, so a call with more rows than the cap runs alone. An idle worker
starts at once. The queue is bounded: a full queue refuses at once with ``Overloaded``; a
request whose deadline passed while queued is dropped before compute with ``DeadlineExceeded``.
Rectified-flow models (whose executor cannot take calls mid-run) always use ``batch``.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from collections.abc import Callable, Hashable
from typing import cast

import torch
from torch import Tensor

from geco.execution import CallExecutor
from geco.policy import GeCOPolicy, PolicyOutput
from geco_server.runtime.errors import DeadlineExceeded, Overloaded, ServerError, Unavailable
from geco_server.runtime.jobs import (
    Job,
    JobResult,
    SchedulerObserver,
    fail,
    set_exception,
    set_results,
)
from geco_server.runtime.settings import BatchingMode

log = logging.getLogger(__name__)

#: Seconds ``stop`` waits for the worker to fail what is left once the grace period is over.
ABANDON_JOIN_S = 5.0


class Scheduler:
    def __init__(
        self,
        policy: GeCOPolicy,
        name: str,
        max_batch_size: int = 32,
        max_queue_delay_us: int = 500,
        max_queue_size: int = 256,
        mode: BatchingMode = "iteration",
        observer: SchedulerObserver | None = None,
    ) -> None:
        if mode == "iteration" and not policy.executor().joins_mid_run:
            mode = "batch"  # e.g. a time-conditioned sampler cannot take rows mid-schedule
        self.policy = policy
        self.name = name
        self.mode: BatchingMode = mode
        self.max_batch_size = 1 if mode == "none" else max_batch_size
        self.max_queue_delay_s = max_queue_delay_us / 1e6
        self.max_queue_size = max_queue_size
        self.observer = observer or SchedulerObserver()
        self._pending: collections.deque[Job] = collections.deque()
        self._wake = threading.Condition()
        self._accepting = True
        self._stopping = False
        self._abandon = False  # the grace period is over: answer what is left UNAVAILABLE
        self._thread = threading.Thread(target=self._run, name=f"scheduler-{name}", daemon=True)
        self._mean_compute_s = 0.05  # for the Retry-After hint; updated as jobs finish

    # --- the front-end side (event loop) ----------------------------------------------------

    def start(self) -> None:
        self._thread.start()

    async def submit(self, job: Job) -> JobResult:
        with self._wake:
            if not self._accepting:
                raise Unavailable("the server is shutting down")
            if len(self._pending) >= self.max_queue_size:
                hint = self._mean_compute_s * len(self._pending) / self.max_batch_size
                raise Overloaded(
                    f"model {self.name!r} has {len(self._pending)} requests queued "
                    f"(limit {self.max_queue_size}); retry later",
                    retry_after_s=hint,
                )
            self._pending.append(job)
            self.observer.queue_depth(len(self._pending))
            self._wake.notify()
        timer = None
        if job.deadline is not None:
            # Fail a queued job at its deadline, not only when the worker reaches it.
            timer = job.loop.call_later(
                max(0.0, job.deadline - time.monotonic()), self._expire, job
            )
        try:
            return await job.future
        except asyncio.CancelledError:
            self._withdraw(job)  # the client went away: free its queue slot now
            raise
        finally:
            if timer is not None:
                timer.cancel()

    def _withdraw(self, job: Job) -> bool:
        """Take a job out of the queue if the worker has not taken it yet."""
        with self._wake:
            try:
                self._pending.remove(job)
            except ValueError:
                return False
            self.observer.queue_depth(len(self._pending))
            return True

    def _expire(self, job: Job) -> None:
        if self._withdraw(job):
            waited_ms = (time.perf_counter() - job.enqueued) * 1e3
            set_exception(
                job.future, DeadlineExceeded(f"deadline passed after {waited_ms:.1f} ms in queue")
            )

    def stop(self, timeout: float | None = None) -> None:
        """Refuse new work, finish what is queued and in flight, then end the worker."""
        with self._wake:
            self._accepting = False
            self._stopping = True
            self._wake.notify()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self._thread.is_alive():
            # Grace over with rows still computing: they are failed at the worker's next step,
            # so no thread runs torch while the interpreter shuts down (that aborts the process).
            with self._wake:
                self._abandon = True
                self._wake.notify()
            self._thread.join(ABANDON_JOIN_S)

    @property
    def queued(self) -> int:
        return len(self._pending)

    # --- the worker thread ------------------------------------------------------------------

    def _run(self) -> None:
        # inference_mode, not only no_grad: no version counters or view tracking on the
        # worker's tensors (measured: a 5-step call of the bundled model ~10% faster).
        with torch.inference_mode():
            self._loop()

    def _loop(self) -> None:
        executor: CallExecutor = self.policy.executor()
        while True:
            with self._wake:
                running = executor.active_rows
                idle = not self._pending and not running
                while not self._pending and not executor.active_rows and not self._stopping:
                    self._wake.wait()
                if self._stopping and not self._pending and not executor.active_rows:
                    return
                if self._abandon:
                    left = [*self._pending, *_jobs(executor.running())]
                    self._pending.clear()
                    for job in left:
                        fail(job, Unavailable("the server stopped before this was computed"))
                    return
                if self.mode != "iteration" and not running and not idle:
                    # Batch mode, worker just finished a batch: give concurrent requests a
                    # moment to fill the next one. An idle worker starts at once.
                    self._gather_stragglers()
                taken = self._take(executor.active_rows)
                if taken:  # the gauge changes only when jobs leave the queue
                    self.observer.queue_depth(len(self._pending))
            jobs = self._drop_expired(taken)
            finished: list[tuple[Job, PolicyOutput]] = []  # left the executor, not yet answered
            try:
                if jobs:
                    executor.join([(job, job.plan) for job in jobs], _batch(jobs))
                if executor.active_rows:
                    rows = executor.active_rows
                    self.observer.batch(rows)
                    finished = [(cast(Job, tag), out) for tag, out in executor.step()]
                    self._resolve_all(finished, still_running=executor.active_rows > 0, rows=rows)
            except Exception as exc:  # a model failure must not kill the worker
                log.exception("model %s failed; failing its in-flight requests", self.name)
                in_flight = [*jobs, *(job for job, _ in finished), *_jobs(executor.running())]
                for job in dict.fromkeys(in_flight):
                    fail(job, ServerError(f"model {self.name!r} failed: {type(exc).__name__}"))
                executor = self.policy.executor()

    def _take(self, active_rows: int) -> list[Job]:
        """Jobs to start now (lock held): as many as fit in ``max_batch_size`` rows beside
        the ``active_rows`` already running (batch modes: only between batches). A step with
        nothing running takes at least one job, whatever its rows."""
        if self.mode != "iteration" and active_rows:
            return []
        taken: list[Job] = []
        free = self.max_batch_size - active_rows
        while self._pending:
            need = self._pending[0].plan.row_count
            if need > free and (taken or active_rows):
                break
            taken.append(self._pending.popleft())
            free -= need
        return taken

    def _gather_stragglers(self) -> None:
        # Batch mode only: give concurrent requests a moment to fill the batch (lock held).
        if not self._pending or len(self._pending) >= self.max_batch_size:
            return
        if self.max_queue_delay_s <= 0 or self.max_batch_size == 1:
            return
        deadline = time.monotonic() + self.max_queue_delay_s
        while len(self._pending) < self.max_batch_size and not self._stopping:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._wake.wait(left)

    def _drop_expired(self, jobs: list[Job]) -> list[Job]:
        now = time.monotonic()
        alive = []
        for job in jobs:
            if job.future.cancelled():
                continue  # the client went away while its request was queued
            if job.deadline is not None and now > job.deadline:
                waited_ms = (time.perf_counter() - job.enqueued) * 1e3
                fail(job, DeadlineExceeded(f"deadline passed after {waited_ms:.1f} ms in queue"))
            else:
                job.started = time.perf_counter()
                alive.append(job)
        return alive

    def _resolve_all(
        self, done: list[tuple[Job, PolicyOutput]], still_running: bool = False, rows: int = 1
    ) -> None:
        """Hand finished jobs to their event loops: one wake-up per loop, not one per job —
        each ``call_soon_threadsafe`` is a self-pipe write and a GIL hand-off to the loop.
        ``still_running``: rows stay in the optimisation after these answers; ``rows``: the
        rows of the step that finished them.

        The one-request fast path: when one job finishes and nothing else waits for the worker
        (no row left in the optimisation, nothing queued), the worker answers it from here
        (``Job.on_done``) before waking its loop and before the metrics, so the client does not
        wait for a loop's wake-up. A busy worker, or one with several answers to hand out,
        leaves them to the loops and goes straight on, so many robots lose no step time to it.
        """
        if not done:
            return
        finished = time.perf_counter()
        results = [
            (job, JobResult(output, job.started - job.enqueued, finished - job.started, rows))
            for job, output in done
        ]
        if len(results) == 1 and not self._pending and not still_running:
            job, result = results[0]
            if job.on_done is not None:
                _answer_early(job.on_done, result)
        by_loop: dict[asyncio.AbstractEventLoop, list[tuple[asyncio.Future, JobResult]]] = {}
        for job, result in results:
            self._mean_compute_s = 0.9 * self._mean_compute_s + 0.1 * result.compute_s
            self.observer.result(result)
            by_loop.setdefault(job.loop, []).append((job.future, result))
        for loop, answers in by_loop.items():
            loop.call_soon_threadsafe(set_results, answers)


def _jobs(tags: list[Hashable]) -> list[Job]:
    """The executor's tags: this scheduler tags every call with its job."""
    return [cast(Job, tag) for tag in tags]


def _batch(jobs: list[Job]) -> dict[str, Tensor]:
    """The jobs' prepared observations as one batch (one job's: as it is, no copy of its
    camera frames)."""
    if len(jobs) == 1:
        return jobs[0].batch
    return {k: torch.cat([j.batch[k] for j in jobs]) for k in jobs[0].batch}


def _answer_early(on_done: Callable[[JobResult], None], result: JobResult) -> None:
    """A job's worker-thread answer (``Job.on_done``); its failure leaves the loop to answer."""
    try:
        on_done(result)
    except Exception:
        log.exception("answering from the worker thread failed; the event loop answers")
