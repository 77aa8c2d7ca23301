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

Two classes of work (``jobs.WORK_CLASSES``), each with its own executor on the one worker
thread: ``live`` calls (every transport's infer, :meth:`Scheduler.submit`) and ``batch`` items
(``/score``, :meth:`Scheduler.submit_batch`). Live comes first:

- a step computes one class only; while any live row is active or queued, live rows step and
  batch rows wait, so a live call that arrives waits for at most the one step already
  running, whichever class it is;
- batch rows step only when no live row is active, up to ``BatchLimits.rows`` rows
  (``--score-batch-size``, sized for throughput) when no live call came within
  ``BatchLimits.live_window_s``, else up to ``BatchLimits.rows_under_live``
  (``--score-live-rows``), which keeps that one step short. Batch rows join mid-run like live
  ones, so the batch executor stays full as rows exit early. When live calls come back while
  a full-size batch is mid-run, no batch item joins until it has shrunk below the small cap;
- the worker's torch threads are ``--threads`` for live steps and small batch steps, and
  ``BatchLimits.threads`` (``--score-threads``; 0: the same) for full-size batch steps;
- batch preparation off the worker (the scoring route's decode threads) calls
  :meth:`Scheduler.yield_to_live` between items: it waits while live rows compute, and
  otherwise hands the GIL over every ``YIELD_EVERY_S`` (a few items).

The batch queue is bounded by ``max_queue_size`` batch jobs; batch jobs have no deadline.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor

from geco.execution import CallExecutor
from geco.plan import CallPlan
from geco.policy import GeCOPolicy, PolicyOutput
from geco_server.runtime.errors import DeadlineExceeded, Overloaded, ServerError, Unavailable
from geco_server.runtime.jobs import (
    BatchItem,
    BatchJob,
    Job,
    JobResult,
    SchedulerObserver,
    fail,
    set_exception,
    set_outputs,
    set_results,
)
from geco_server.runtime.settings import BatchingMode, ServerSettings

log = logging.getLogger(__name__)

#: Seconds ``stop`` waits for the worker to fail what is left once the grace period is over.
ABANDON_JOIN_S = 5.0
#: Seconds batch preparation waits at most, per item, for live rows to finish computing.
YIELD_WAIT_S = 1.0
#: Seconds a thread preparing batch work holds the GIL between hand-offs (a few items).
YIELD_EVERY_S = 100e-6


#: The server's settings at their defaults: the one source of this module's defaults.
_DEFAULTS = ServerSettings()


@dataclass(frozen=True)
class BatchLimits:
    """How the ``batch`` class uses the worker (the ``--score-*`` settings)."""

    #: Rows a batch step holds when no live call is recent: sized for throughput.
    rows: int = _DEFAULTS.score_batch_size
    #: Rows a batch step holds while live calls are recent: a live call waits at most one.
    rows_under_live: int = _DEFAULTS.score_live_rows
    #: Seconds since the last live call within which live traffic counts as recent.
    live_window_s: float = _DEFAULTS.score_live_window_s
    #: torch intra-op threads of full-size batch steps (0: the live steps' own).
    threads: int = _DEFAULTS.score_threads

    def __post_init__(self) -> None:
        if self.rows < 1 or self.rows_under_live < 1:
            raise ValueError("batch rows per step must be >= 1")
        if self.live_window_s < 0 or self.threads < 0:
            raise ValueError("live_window_s and threads must be >= 0")


# A batch job admitted in one go: the job, its items joined (tag, plan), the first's index.
_Admitted = tuple[BatchJob, list[tuple[BatchItem, CallPlan]], int]


class Scheduler:
    def __init__(
        self,
        policy: GeCOPolicy,
        name: str,
        max_batch_size: int = _DEFAULTS.max_batch_size,
        max_queue_delay_us: int = _DEFAULTS.max_queue_delay_us,
        max_queue_size: int = _DEFAULTS.max_queue_size,
        mode: BatchingMode = _DEFAULTS.batching,
        observer: SchedulerObserver | None = None,
        batch_limits: BatchLimits | None = None,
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
        self.batch_limits = batch_limits or BatchLimits()
        self._batch_queue: collections.deque[BatchJob] = collections.deque()
        self._batch_waiting = 0  # batch items queued, not yet computing
        #: Set while no live call is queued or computing (batch preparation waits on it).
        self._live_idle = threading.Event()
        self._live_idle.set()
        self._yield_clock = threading.local()  # per preparing thread: its last hand-off
        self._last_live = -float("inf")  # time.monotonic() of the last live call seen
        self._threads_now = 0  # torch threads the worker last set (0: not yet known)
        self._preparer: ThreadPoolExecutor | None = None
        #: Steps by class, and the most batch steps any live call waited behind in the queue
        #: (``Job.batch_steps_waited``; at most one): what tests and benchmarks observe.
        self.steps = {"live": 0, "batch": 0}
        self.max_batch_steps_waited = 0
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
            self._last_live = time.monotonic()
            self._live_idle.clear()
            self._report_live_queue()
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

    async def submit_batch(self, job: BatchJob) -> list[PolicyOutput]:
        """Queue a batch job and wait for every item's output, in order. A full batch queue
        refuses at once (``Overloaded``); cancelling drops the items not yet computing."""
        with self._wake:
            if not self._accepting:
                raise Unavailable("the server is shutting down")
            if len(self._batch_queue) >= self.max_queue_size:
                raise Overloaded(
                    f"model {self.name!r} has {len(self._batch_queue)} batch jobs queued "
                    f"(limit {self.max_queue_size}); retry later",
                    retry_after_s=self._mean_compute_s * len(self._batch_queue),
                )
            self._batch_queue.append(job)
            self._batch_waiting += job.waiting
            self.observer.class_queue_depth("batch", self._batch_waiting)
            self._wake.notify()
        try:
            return await job.future
        except asyncio.CancelledError:
            with self._wake:  # its items not yet admitted are dropped now, the rest run out
                if job in self._batch_queue:
                    self._batch_queue.remove(job)
                    self._batch_waiting -= job.waiting
                    self.observer.class_queue_depth("batch", self._batch_waiting)
            raise

    def yield_to_live(self) -> None:
        """Batch work's preparation off the worker calls this between items: it waits while
        live calls are queued or computing, and otherwise hands the GIL to whichever thread
        wants it (the worker between torch ops, the event loop reading a robot's request)
        once it has held it for ``YIELD_EVERY_S``, so a preparing thread holds it for a few
        items at a time. (A hand-off is a system call, about 7 µs of CPU: one per item cost
        the preparing threads as much CPU as the items themselves.)"""
        if not self._live_idle.is_set():
            self._live_idle.wait(YIELD_WAIT_S)
            return
        clock = self._yield_clock
        now = time.perf_counter()
        if now - getattr(clock, "since", 0.0) >= YIELD_EVERY_S:
            time.sleep(0)  # the worker's next torch op, or the loop, takes the GIL now
            clock.since = time.perf_counter()

    @property
    def batch_preparer(self) -> ThreadPoolExecutor:
        """The one thread that prepares this model's batch work off the event loop (started
        on first use, ended by :meth:`stop`), apart from the decode pool live calls use."""
        with self._wake:
            if self._preparer is None:
                self._preparer = ThreadPoolExecutor(
                    1, thread_name_prefix=f"geco-score-prepare-{self.name}"
                )
            return self._preparer

    @property
    def live_recent(self) -> bool:
        """A live call came within ``BatchLimits.live_window_s``."""
        return time.monotonic() - self._last_live < self.batch_limits.live_window_s

    def _report_live_queue(self) -> None:
        depth = len(self._pending)
        self.observer.queue_depth(depth)
        self.observer.class_queue_depth("live", depth)

    def _withdraw(self, job: Job) -> bool:
        """Take a job out of the queue if the worker has not taken it yet."""
        with self._wake:
            try:
                self._pending.remove(job)
            except ValueError:
                return False
            self._report_live_queue()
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
            preparer, self._preparer = self._preparer, None
        if preparer is not None:
            preparer.shutdown(wait=False, cancel_futures=True)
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
        """Live calls queued."""
        return len(self._pending)

    @property
    def batch_queued(self) -> int:
        """Batch items queued, not yet computing."""
        return self._batch_waiting

    # --- the worker thread ------------------------------------------------------------------

    def _run(self) -> None:
        # inference_mode, not only no_grad: no version counters or view tracking on the
        # worker's tensors (measured: a 5-step call of the bundled model ~10% faster).
        with torch.inference_mode():
            self._loop()

    def _loop(self) -> None:
        live: CallExecutor = self.policy.executor()
        batch: CallExecutor = self.policy.executor()
        self._threads_now = torch.get_num_threads()
        live_threads = self._threads_now
        while True:
            with self._wake:
                running = live.active_rows
                idle = not self._pending and not running
                while (
                    not self._pending
                    and not live.active_rows
                    and not self._has_batch(batch)
                    and not self._stopping
                ):
                    self._live_idle.set()
                    self._wake.wait()
                if (
                    self._stopping
                    and not self._pending
                    and not live.active_rows
                    and not self._has_batch(batch)
                ):
                    return
                if self._abandon:
                    self._fail_all(live, batch)
                    return
                if self.mode != "iteration" and not running and not idle and self._pending:
                    # Batch mode, worker just finished a batch: give concurrent requests a
                    # moment to fill the next one. An idle worker starts at once.
                    self._gather_stragglers()
                taken = self._take(live.active_rows)
                if taken:  # the gauge changes only when jobs leave the queue
                    self._report_live_queue()
                admitted: list[_Admitted] = []
                full_size = False
                if not taken and not live.active_rows:
                    self._live_idle.set()
                    full_size = not self.live_recent
                    admitted = self._admit(batch, full_size)
            if taken or live.active_rows:
                live = self._step_live(live, self._drop_expired(taken), live_threads)
            elif batch.active_rows or admitted:
                threads = self.batch_limits.threads if full_size else 0
                batch = self._step_batch(batch, admitted, threads or live_threads)

    def _has_batch(self, batch: CallExecutor) -> bool:
        return bool(batch.active_rows or self._batch_waiting)

    def _use_threads(self, threads: int) -> None:
        if threads != self._threads_now:
            torch.set_num_threads(threads)
            self._threads_now = threads

    def _step_live(self, live: CallExecutor, jobs: list[Job], threads: int) -> CallExecutor:
        """Join ``jobs`` and run one live step; a fresh executor if the model failed."""
        finished: list[tuple[Job, PolicyOutput]] = []  # left the executor, not yet answered
        try:
            if jobs:
                live.join([(job, job.plan) for job in jobs], _batch(jobs))
            if live.active_rows:
                self._use_threads(threads)
                rows = live.active_rows
                self.steps["live"] += 1
                self.observer.batch(rows)
                self.observer.class_batch("live", rows)
                finished = [(cast(Job, tag), out) for tag, out in live.step()]
                self._resolve_all(finished, still_running=live.active_rows > 0, rows=rows)
        except Exception as exc:  # a model failure must not kill the worker
            log.exception("model %s failed; failing its in-flight requests", self.name)
            in_flight = [*jobs, *(job for job, _ in finished), *_jobs(live.running())]
            for job in dict.fromkeys(in_flight):
                fail(job, ServerError(f"model {self.name!r} failed: {type(exc).__name__}"))
            return self.policy.executor()
        return live

    def _admit(self, batch: CallExecutor, full_size: bool) -> list[_Admitted]:
        """Batch items to join now (lock held): rows up to the batch cap in force beside the
        ``batch.active_rows`` already running; an empty executor takes at least one item."""
        limits = self.batch_limits
        cap = limits.rows if full_size else limits.rows_under_live
        if not batch.joins_mid_run and batch.active_rows:
            return []
        free = cap - batch.active_rows
        admitted: list[_Admitted] = []
        while self._batch_queue and (free > 0 or not (batch.active_rows or admitted)):
            job = self._batch_queue[0]
            if job.future.cancelled():  # its request went away: drop what is not computing
                self._batch_queue.popleft()
                self._batch_waiting -= job.waiting
                continue
            taken, first = job.admit(free, force=not (batch.active_rows or admitted))
            if not taken:
                break
            admitted.append((job, taken, first))
            self._batch_waiting -= len(taken)
            free -= sum(plan.row_count for _, plan in taken)
            if not job.waiting:
                self._batch_queue.popleft()
                if job.on_computing is not None:
                    job.loop.call_soon_threadsafe(job.on_computing)
        if admitted or not self._batch_queue:
            self.observer.class_queue_depth("batch", self._batch_waiting)
        return admitted

    def _step_batch(
        self, batch: CallExecutor, admitted: list[_Admitted], threads: int
    ) -> CallExecutor:
        """Join the admitted batch items and run one batch step."""
        try:
            for job, taken, first in admitted:
                if not job.future.cancelled():
                    count = len(taken)
                    batch.join(taken, job.rows(first, count), job.noise_of(first, count))
            if batch.active_rows:
                self._use_threads(threads)
                rows = batch.active_rows
                self.steps["batch"] += 1
                self.observer.batch(rows)
                self.observer.class_batch("batch", rows)
                done = batch.step()
                self._count_live_wait()
                self._finish_batch(done)
        except Exception as exc:  # a model failure must not kill the worker
            log.exception("model %s failed; failing its batch jobs", self.name)
            jobs = [job for job, _, _ in admitted]
            jobs += [cast(BatchItem, tag).job for tag in batch.running()]
            for job in dict.fromkeys(jobs):
                fail(job, ServerError(f"model {self.name!r} failed: {type(exc).__name__}"))
            return self.policy.executor()
        return batch

    def _count_live_wait(self) -> None:
        """A batch step ended: every live call queued meanwhile waited behind it."""
        with self._wake:
            for job in self._pending:
                job.batch_steps_waited += 1
                if job.batch_steps_waited > self.max_batch_steps_waited:
                    self.max_batch_steps_waited = job.batch_steps_waited

    def _finish_batch(self, done: list[tuple[Hashable, PolicyOutput]]) -> None:
        """Record finished batch items; answer each batch job whose items are all done (one
        wake-up per event loop)."""
        if not done:
            return
        complete: dict[asyncio.AbstractEventLoop, list[BatchJob]] = {}
        for tag, output in done:
            item = cast(BatchItem, tag)
            if item.job.finish(item.index, output):
                complete.setdefault(item.job.loop, []).append(item.job)
        self.observer.batch_outputs([output for _, output in done])
        for loop, jobs in complete.items():
            loop.call_soon_threadsafe(set_outputs, jobs)

    def _fail_all(self, live: CallExecutor, batch: CallExecutor) -> None:
        """The grace period is over (lock held): answer everything left UNAVAILABLE."""
        gone = Unavailable("the server stopped before this was computed")
        left: list[Job | BatchJob] = [*self._pending, *_jobs(live.running())]
        left += [*self._batch_queue, *(cast(BatchItem, t).job for t in batch.running())]
        self._pending.clear()
        self._batch_queue.clear()
        self._batch_waiting = 0
        for job in dict.fromkeys(left):
            fail(job, gone)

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
