"""One scheduler per model: owns the torch model on a worker thread and batches across clients.

Front ends (on the event loop) validate a request into prepared tensors and ``await
submit(job)``; the worker thread does all torch work, so the event loop never blocks on a model.

Batching modes:

- ``iteration`` (default, GeCO only): because the field has no time input, a request that
  arrives while a batch is mid-optimisation joins it at the next step, and converged rows leave
  at once (per-row early exit). Rows keep their own K_max, τ and seed. A warm job (one with
  ``prev_actions``) joins as its warm row (its own initial iterate, schedule offset and frozen
  prefix) plus, when the checkpoint's ``sampler.warm_start.ood_score`` is ``probe``, a cold
  probe row for the same observation whose residuals give the reply's OOD score; the job is
  answered when both have finished. Warm, probe and cold rows of any jobs share every step.
- ``batch``: a batch runs to completion before the next starts; the next gathers up to
  ``max_batch_size`` queued requests, waiting at most ``max_queue_delay_us`` for stragglers.
- ``none``: one request at a time (what openpi's server does), for comparison.

An idle worker starts at once. The queue is bounded: a full queue refuses at once with
``Overloaded``; a request whose deadline passed while queued is dropped before compute with
``DeadlineExceeded``. Rectified-flow models (time-conditioned) always use ``batch``.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor

from geco.policy import GeCOPolicy, PolicyOutput, WarmStart
from geco.sampler import GeCOOptimization
from geco_server.runtime.errors import DeadlineExceeded, Overloaded, ServerError, Unavailable
from geco_server.runtime.jobs import (
    Flight,
    Job,
    JobResult,
    SchedulerObserver,
    fail,
    set_exception,
    set_results,
)

log = logging.getLogger(__name__)

BatchingMode = Literal["iteration", "batch", "none"]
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
        if policy.cfg.objective.kind == "rf" and mode == "iteration":
            mode = "batch"  # a time-conditioned sampler cannot take rows mid-schedule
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
        opt = self.policy.optimization()
        rows: dict[int, tuple[Flight, bool]] = {}  # row id → (its job's flight, is the probe)
        flights: list[Flight] = []  # jobs in the optimisation, in joining order
        next_id = 0
        while True:
            with self._wake:
                idle = not self._pending and not flights
                while not self._pending and not flights and not self._stopping:
                    self._wake.wait()
                if self._stopping and not self._pending and not flights:
                    return
                if self._abandon:
                    left = [*self._pending, *(f.job for f in flights)]
                    self._pending.clear()
                    flights.clear()
                    for job in left:
                        fail(job, Unavailable("the server stopped before this was computed"))
                    return
                if self.mode != "iteration" and not flights and not idle:
                    # Batch mode, worker just finished a batch: give concurrent requests a
                    # moment to fill the next one. An idle worker starts at once (DESIGN §6).
                    self._gather_stragglers()
                taken = self._take(len(rows), bool(flights))
                if taken:  # the gauge changes only when jobs leave the queue
                    self.observer.queue_depth(len(self._pending))
            jobs = self._drop_expired(taken)
            finishing: list[Job] = []  # left the optimisation this step, not yet answered
            try:
                if self.policy.cfg.objective.kind == "rf":
                    self._run_rf(jobs)
                    continue
                if jobs:
                    joined = self._join(opt, next_id, jobs)
                    next_id += len(joined)
                    rows.update(joined)
                    flights += list(dict.fromkeys(f for f, _ in joined.values()))
                if flights:
                    self.observer.batch(opt.active)
                    done: list[Flight] = []
                    for r in opt.step():
                        flight, is_probe = rows.pop(r.row_id)
                        if is_probe:
                            flight.probe_row = r
                        else:
                            flight.row = r
                        if flight.complete:
                            done.append(flight)
                    if done:
                        gone = {id(f) for f in done}
                        flights = [f for f in flights if id(f) not in gone]
                        finishing = [f.job for f in done]
                        outputs = self.policy.finish_rows(
                            [f.row for f in done if f.row is not None],
                            [f.job.seed for f in done],
                            [f.warm for f in done],
                            [f.probe_row for f in done],
                        )
                        answers = list(zip(finishing, outputs, strict=True))
                        self._resolve_all(answers, still_running=bool(flights))
            except Exception as exc:  # a model failure must not kill the worker
                log.exception("model %s failed; failing its in-flight requests", self.name)
                for job in dict.fromkeys([*jobs, *finishing, *(f.job for f in flights)]):
                    fail(job, ServerError(f"model {self.name!r} failed: {type(exc).__name__}"))
                flights.clear()
                rows.clear()
                opt = self.policy.optimization()

    def _rows_needed(self, job: Job) -> int:
        """Rows of the optimisation a job takes: its own, plus a warm job's probe row."""
        if job.prev_actions is None or self.policy.cfg.objective.kind == "rf":
            return 1
        return 2 if self.policy.cfg.sampler.warm_start.ood_score == "probe" else 1

    def _take(self, active_rows: int, running: bool) -> list[Job]:
        """Jobs to start now (lock held): as many as fit in ``max_batch_size`` rows; batch
        modes only between batches. A batch that is empty takes at least one job."""
        if self.mode != "iteration" and running:
            return []
        if self.mode != "iteration":
            # Batch modes count requests, as before warm starts (a probe row rides along).
            count = min(self.max_batch_size, len(self._pending))
            return [self._pending.popleft() for _ in range(count)]
        taken: list[Job] = []
        free = self.max_batch_size - active_rows
        while self._pending:
            need = self._rows_needed(self._pending[0])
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

    def _prepare(self, jobs: list[Job]) -> tuple[Tensor, Tensor, list[WarmStart | None]]:
        keys = jobs[0].batch.keys()
        if len(jobs) == 1:
            batch = jobs[0].batch  # nothing to concatenate: no copy of the camera frames
        else:
            batch = {k: torch.cat([j.batch[k] for j in jobs]) for k in keys}
        cond = self.policy.encode_prepared(batch)  # once per planning call
        warm = [
            None
            if j.prev_actions is None
            else self.policy.warm_start(j.prev_actions, j.inference_delay, j.seed)
            for j in jobs
        ]
        x0 = torch.stack(
            [
                self.policy.initial_noise(j.seed) if w is None else w.x0
                for j, w in zip(jobs, warm, strict=True)
            ]
        )
        return x0, cond, warm

    def _join(
        self, opt: GeCOOptimization, first_id: int, jobs: list[Job]
    ) -> dict[int, tuple[Flight, bool]]:
        """Join the jobs' rows (and their probe rows); returns row id → (flight, is probe)."""
        x0, cond, warm = self._prepare(jobs)
        flights = []
        probes: list[int] = []  # index into jobs
        probe_settings: list[tuple[int, float]] = []
        for i, (job, w) in enumerate(zip(jobs, warm, strict=True)):
            settings = None if w is None else self.policy.probe_row(job.max_steps, job.tolerance)
            flights.append(Flight(job, w, probe=settings is not None))
            if settings is not None:
                probes.append(i)
                probe_settings.append(settings)
        ids = list(range(first_id, first_id + len(jobs)))
        opt.join(
            ids,
            x0,
            cond,
            [j.max_steps for j in jobs],
            [j.tolerance for j in jobs],
            [w.row if w is not None else None for w in warm],
        )
        joined = {row_id: (flight, False) for row_id, flight in zip(ids, flights, strict=True)}
        if probes:
            probe_ids = list(range(first_id + len(jobs), first_id + len(jobs) + len(probes)))
            noise = torch.stack([self.policy.initial_noise(jobs[i].seed) for i in probes])
            opt.join(
                probe_ids,
                noise,
                cond[probes],
                [k for k, _ in probe_settings],
                [t for _, t in probe_settings],
            )
            joined.update(
                (pid, (flights[i], True)) for pid, i in zip(probe_ids, probes, strict=True)
            )
        return joined

    def _run_rf(self, jobs: list[Job]) -> None:
        if not jobs:
            return
        x0, cond, warm = self._prepare(jobs)
        self.observer.batch(len(jobs))
        outputs = self.policy.sample_rf(
            x0, cond, [j.max_steps for j in jobs], [j.seed for j in jobs], warm
        )
        self._resolve_all(list(zip(jobs, outputs, strict=True)))

    def _resolve_all(
        self, done: list[tuple[Job, PolicyOutput]], still_running: bool = False
    ) -> None:
        """Hand finished jobs to their event loops: one wake-up per loop, not one per job —
        each ``call_soon_threadsafe`` is a self-pipe write and a GIL hand-off to the loop.
        ``still_running``: rows stay in the optimisation after these answers.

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
            (job, JobResult(output, job.started - job.enqueued, finished - job.started))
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


def _answer_early(on_done: Callable[[JobResult], None], result: JobResult) -> None:
    """A job's worker-thread answer (``Job.on_done``); its failure leaves the loop to answer."""
    try:
        on_done(result)
    except Exception:
        log.exception("answering from the worker thread failed; the event loop answers")
