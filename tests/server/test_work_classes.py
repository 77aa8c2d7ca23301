"""The scheduler's two classes of work, in process on a tiny policy: live calls come first, a
live call waits behind batch work for at most one step, batch rows use only what live calls
leave (small steps while live calls are recent, full-size ones when none is), and a cancelled
batch job leaves the queue. Observed through the scheduler's counters and its observer."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import pytest
from waiting import async_wait_for

from geco.policy import GeCOPolicy, PolicyRequest
from geco.toy import STATE_KEY, label_state
from geco_server.runtime.jobs import BatchJob, Job, WorkClass
from geco_server.runtime.scheduler import BatchLimits, Scheduler, SchedulerObserver

WAIT_S = 30.0
LONG = 40  # steps of a batch item that never converges (τ = 0)


class Steps(SchedulerObserver):
    """Every step's class and rows, and every live answer, in the worker's order."""

    def __init__(self) -> None:
        self.events: list[tuple[str, int]] = []
        self.lock = threading.Lock()

    def class_batch(self, work: WorkClass, rows: int) -> None:
        with self.lock:
            self.events.append((work, rows))

    def result(self, result: Any) -> None:
        with self.lock:
            self.events.append(("answer", 0))

    def of(self, work: str) -> list[int]:
        with self.lock:
            return [rows for kind, rows in self.events if kind == work]


@pytest.fixture(scope="module")
def policy(tiny_checkpoint: Any) -> GeCOPolicy:
    return GeCOPolicy.from_checkpoint(tiny_checkpoint)


def _observation(label: int) -> dict[str, Any]:
    return {STATE_KEY: label_state(label, 3), "prompt": f"go to target {label}"}


def _live(policy: GeCOPolicy, loop: asyncio.AbstractEventLoop, seed: int, steps: int = 3) -> Job:
    obs = _observation(seed % 3)
    request = PolicyRequest(obs, max_steps=steps, tolerance=0.0, seed=seed)
    return Job(policy.prepare([obs]), policy.plan(request), None, loop, loop.create_future())


def _batch(
    policy: GeCOPolicy, loop: asyncio.AbstractEventLoop, n: int, steps: int = LONG, seed: int = 0
) -> BatchJob:
    observations = [_observation(i % 3) for i in range(n)]
    plans = [
        policy.plan(PolicyRequest(obs, max_steps=steps, tolerance=0.0, seed=seed + i))
        for i, obs in enumerate(observations)
    ]
    return BatchJob(policy.prepare(observations), plans, loop, loop.create_future())


def _scheduler(policy: GeCOPolicy, observer: Steps, window_s: float) -> Scheduler:
    limits = BatchLimits(rows=64, rows_under_live=4, live_window_s=window_s)
    scheduler = Scheduler(policy, "toy", observer=observer, batch_limits=limits)
    scheduler.start()
    return scheduler


def test_a_live_call_waits_behind_batch_work_for_at_most_one_step(policy: GeCOPolicy) -> None:
    observer = Steps()

    async def main() -> tuple[list[Job], list[Any], Scheduler]:
        loop = asyncio.get_running_loop()
        scheduler = _scheduler(policy, observer, window_s=60.0)
        try:
            big = _batch(policy, loop, 200)
            scoring = asyncio.ensure_future(scheduler.submit_batch(big))
            await async_wait_for(lambda: scheduler.steps["batch"] > 0, WAIT_S, "batch steps")
            jobs = []
            for seed in range(12):  # one robot, lock-step, while the batch job computes
                job = _live(policy, loop, seed)
                await scheduler.submit(job)
                jobs.append(job)
            outputs = await scoring
            return jobs, outputs, scheduler
        finally:
            scheduler.stop()

    jobs, outputs, scheduler = asyncio.run(main())
    assert len(outputs) == 200 and all(out.nfe == LONG for out in outputs)
    assert all(job.batch_steps_waited <= 1 for job in jobs), [j.batch_steps_waited for j in jobs]
    assert scheduler.max_batch_steps_waited <= 1
    # While a live call computes, no batch row steps: from a call's first step to its answer,
    # every step is live.
    computing = False
    for kind, _ in observer.events:
        if kind == "live":
            computing = True
        elif kind == "answer":
            computing = False
        else:
            assert not computing, "a batch step ran while a live call was computing"
    # The batch job started with no live call recent, at full size; live calls came while it
    # ran, and no batch item joined until it shrank below the small cap.
    assert max(observer.of("batch")) == 64
    assert set(observer.of("live")) == {1}  # a live step is the robot's row alone


def test_while_live_calls_are_recent_batch_steps_stay_small(policy: GeCOPolicy) -> None:
    observer = Steps()

    async def main() -> int:
        loop = asyncio.get_running_loop()
        scheduler = _scheduler(policy, observer, window_s=60.0)
        try:
            await scheduler.submit(_live(policy, loop, 0))  # a robot is active
            scoring = asyncio.ensure_future(scheduler.submit_batch(_batch(policy, loop, 50)))
            for seed in range(1, 6):
                await scheduler.submit(_live(policy, loop, seed))
            outputs = await scoring
            return len(outputs)
        finally:
            scheduler.stop()

    assert asyncio.run(main()) == 50
    rows = observer.of("batch")
    assert max(rows) == 4  # the small cap, kept full
    assert sum(rows) == 50 * LONG


def test_batch_steps_are_full_size_when_no_live_call_is_recent(policy: GeCOPolicy) -> None:
    observer = Steps()

    async def main() -> list[Any]:
        loop = asyncio.get_running_loop()
        scheduler = _scheduler(policy, observer, window_s=0.0)
        try:
            return await asyncio.gather(
                scheduler.submit_batch(_batch(policy, loop, 100, steps=5)),
                scheduler.submit_batch(_batch(policy, loop, 100, steps=5, seed=100)),
            )
        finally:
            scheduler.stop()

    first, second = asyncio.run(main())
    assert len(first) == len(second) == 100
    rows = observer.of("batch")
    assert max(rows) == 64  # the full-size cap, filled across the two jobs
    assert sum(rows) == 200 * 5  # every item's 5 steps, each row counted once
    assert not observer.of("live")


def test_batch_outputs_match_the_policy_called_directly(policy: GeCOPolicy) -> None:
    async def main() -> list[Any]:
        loop = asyncio.get_running_loop()
        scheduler = _scheduler(policy, Steps(), window_s=0.0)
        try:
            observations = [_observation(i % 3) for i in range(40)]
            plans = [
                policy.plan(PolicyRequest(obs, seed=7 + i)) for i, obs in enumerate(observations)
            ]
            job = BatchJob(policy.prepare(observations), plans, loop, loop.create_future())
            return await scheduler.submit_batch(job)
        finally:
            scheduler.stop()

    served = asyncio.run(main())
    direct = policy.infer([PolicyRequest(_observation(i % 3), seed=7 + i) for i in range(40)])
    assert [o.nfe for o in served] == [o.nfe for o in direct]
    assert [o.ood_score for o in served] == pytest.approx([o.ood_score for o in direct], rel=1e-5)


def test_a_cancelled_batch_job_leaves_the_queue_and_live_calls_go_on(policy: GeCOPolicy) -> None:
    async def main() -> tuple[int, int]:
        loop = asyncio.get_running_loop()
        scheduler = _scheduler(policy, Steps(), window_s=0.0)
        try:
            running = asyncio.ensure_future(scheduler.submit_batch(_batch(policy, loop, 64)))
            queued = asyncio.ensure_future(scheduler.submit_batch(_batch(policy, loop, 64)))
            await async_wait_for(lambda: scheduler.steps["batch"] > 0, WAIT_S, "batch steps")
            queued.cancel()
            running.cancel()
            await asyncio.gather(running, queued, return_exceptions=True)
            await async_wait_for(lambda: scheduler.batch_queued == 0, WAIT_S, "an empty queue")
            answer = await scheduler.submit(_live(policy, loop, 1))
            return scheduler.batch_queued, answer.output.nfe
        finally:
            scheduler.stop()

    left, nfe = asyncio.run(main())
    assert left == 0
    assert nfe == 3


def test_a_batch_job_says_when_all_its_items_are_computing(policy: GeCOPolicy) -> None:
    """``on_computing`` runs once, on the job's loop, when its last item joins the executor:
    while items still compute (what lets ``/score`` prepare its next chunk meanwhile)."""

    async def main() -> tuple[list[tuple[int, int, bool]], int]:
        loop = asyncio.get_running_loop()
        scheduler = _scheduler(policy, Steps(), window_s=0.0)  # 64 rows a step
        try:
            calls: list[tuple[int, int, bool]] = []  # (admitted, left, answered) at each call
            job = _batch(policy, loop, 100)  # 100 rows of LONG steps: two admissions at least
            job.on_computing = lambda: calls.append((job.admitted, job.left, job.future.done()))
            outputs = await scheduler.submit_batch(job)
            return calls, len(outputs)
        finally:
            scheduler.stop()

    calls, answered = asyncio.run(main())
    assert answered == 100
    assert len(calls) == 1
    admitted, left, done = calls[0]
    assert admitted == 100 and left > 0 and not done
