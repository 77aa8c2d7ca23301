"""The scheduler in-process, on a real (tiny) policy: joins, modes, backpressure, deadlines."""

import asyncio
import threading
import time

import numpy as np
import pytest
import torch
from waiting import async_wait_for

from geco.policy import GeCOPolicy, PolicyRequest
from geco.toy import STATE_KEY, label_state
from geco_server.runtime.errors import DeadlineExceeded, Overloaded, Unavailable
from geco_server.runtime.scheduler import Job, Scheduler, SchedulerObserver

WAIT_S = 10.0


class Recorder(SchedulerObserver):
    def __init__(self) -> None:
        self.batches: list[int] = []
        self.results = 0

    def batch(self, rows: int) -> None:
        self.batches.append(rows)

    def result(self, result) -> None:
        self.results += 1


@pytest.fixture(scope="module")
def policy(tiny_checkpoint):
    return GeCOPolicy.from_checkpoint(tiny_checkpoint)


def _job(
    policy, loop, label=0, max_steps=30, tolerance=0.4, seed=0, timeout=None, prev=None, delay=0
):
    obs = {STATE_KEY: label_state(label, 3), "prompt": f"go to target {label}"}
    request = PolicyRequest(
        obs,
        max_steps=max_steps,
        tolerance=tolerance,
        seed=seed,
        prev_actions=prev,
        inference_delay=delay,
    )
    return Job(
        batch=policy.prepare([obs]),
        plan=policy.plan(request),
        deadline=None if timeout is None else time.monotonic() + timeout,
        loop=loop,
        future=loop.create_future(),
    )


def _run(coro):
    return asyncio.run(coro)


def test_results_match_the_policy_called_directly(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy")
        scheduler.start()
        try:
            jobs = [_job(policy, loop, label=i % 3, seed=i, max_steps=5 + i) for i in range(6)]
            return await asyncio.gather(*(scheduler.submit(j) for j in jobs))
        finally:
            scheduler.stop()

    results = _run(main())
    for i, result in enumerate(results):
        obs = {STATE_KEY: label_state(i % 3, 3), "prompt": f"go to target {i % 3}"}
        (direct,) = policy.infer([PolicyRequest(obs, max_steps=5 + i, seed=i)])
        assert result.output.nfe == direct.nfe
        assert np.allclose(result.output.actions, direct.actions, atol=1e-5)


def test_a_short_request_joins_a_running_batch_and_leaves_first(policy):
    async def main(mode):
        loop = asyncio.get_running_loop()
        recorder = Recorder()
        scheduler = Scheduler(policy, "toy", mode=mode, observer=recorder)
        scheduler.start()
        try:
            long_job = _job(policy, loop, max_steps=1000, tolerance=0.0)
            long_task = asyncio.ensure_future(scheduler.submit(long_job))
            await async_wait_for(lambda: long_job.started, WAIT_S, "the long job to start")
            short = await scheduler.submit(_job(policy, loop, max_steps=1, seed=5))
            still_running = not long_task.done()
            await long_task
            return short, still_running, recorder.batches
        finally:
            scheduler.stop()

    short, long_still_running, batches = _run(main("iteration"))
    assert short.output.nfe == 1
    assert long_still_running  # the short one did not wait for the long one
    assert 2 in batches  # one step ran both rows
    _, long_still_running, batches = _run(main("batch"))
    assert not long_still_running  # batch mode: it had to wait for the whole batch
    assert max(batches) == 1


def test_full_queue_refuses_at_once_and_recovers(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy", max_batch_size=1, max_queue_size=2, mode="none")
        scheduler.start()
        try:
            tasks = [
                asyncio.ensure_future(
                    scheduler.submit(_job(policy, loop, max_steps=100, tolerance=0.0))
                )
                for _ in range(8)
            ]
            outcomes = await asyncio.gather(*tasks, return_exceptions=True)
            after = await scheduler.submit(_job(policy, loop, max_steps=2))
            return outcomes, after
        finally:
            scheduler.stop()

    outcomes, after = _run(main())
    refused = [o for o in outcomes if isinstance(o, Overloaded)]
    assert refused and len(refused) < len(outcomes)
    assert all(o.headers()["Retry-After"].isdigit() for o in refused)
    assert after.output.nfe <= 2


def test_request_past_its_deadline_is_dropped_before_compute(policy):
    async def main():
        loop = asyncio.get_running_loop()
        recorder = Recorder()
        scheduler = Scheduler(policy, "toy", max_batch_size=1, mode="none", observer=recorder)
        scheduler.start()
        try:
            blocker_job = _job(policy, loop, max_steps=8000, tolerance=0.0)
            blocker = asyncio.ensure_future(scheduler.submit(blocker_job))
            await async_wait_for(lambda: blocker_job.started, WAIT_S, "the blocker to start")
            with pytest.raises(DeadlineExceeded, match="deadline"):
                await scheduler.submit(_job(policy, loop, timeout=0.001))
            assert not blocker.done()  # it expired in the queue, behind the blocker
            await blocker
            return recorder.results
        finally:
            scheduler.stop()

    assert _run(main()) == 1  # only the blocker was computed


def test_stop_finishes_in_flight_work_then_refuses(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy")
        scheduler.start()
        jobs = [_job(policy, loop, seed=i) for i in range(4)]
        tasks = [asyncio.ensure_future(scheduler.submit(job)) for job in jobs]
        # Every job submitted: each waits in the queue or the worker has taken it.
        await async_wait_for(
            lambda: scheduler.queued + sum(bool(job.started) for job in jobs) == len(jobs),
            WAIT_S,
            "all four jobs to be submitted",
        )
        await asyncio.to_thread(scheduler.stop)
        results = await asyncio.gather(*tasks)
        with pytest.raises(Unavailable):
            await scheduler.submit(_job(policy, loop))
        return results

    assert len(_run(main())) == 4


def test_a_queued_request_fails_at_its_deadline_not_when_reached(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy", max_batch_size=1, mode="none")
        scheduler.start()
        try:
            blocker_job = _job(policy, loop, max_steps=8000, tolerance=0.0)
            blocker = asyncio.ensure_future(scheduler.submit(blocker_job))
            await async_wait_for(lambda: blocker_job.started, WAIT_S, "the blocker to start")
            started = time.perf_counter()
            with pytest.raises(DeadlineExceeded):
                await scheduler.submit(_job(policy, loop, timeout=0.02))
            waited = time.perf_counter() - started
            still_running = not blocker.done()
            await blocker
            return waited, still_running
        finally:
            scheduler.stop()

    waited, still_running = _run(main())
    assert still_running and waited < 0.3


def test_a_cancelled_request_frees_its_queue_slot(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy", max_batch_size=1, max_queue_size=1, mode="none")
        scheduler.start()
        try:
            blocker_job = _job(policy, loop, max_steps=8000, tolerance=0.0)
            blocker = asyncio.ensure_future(scheduler.submit(blocker_job))
            await async_wait_for(lambda: blocker_job.started, WAIT_S, "the blocker to start")
            waiting = asyncio.ensure_future(scheduler.submit(_job(policy, loop)))
            await async_wait_for(lambda: scheduler.queued == 1, WAIT_S, "one job queued")
            waiting.cancel()
            await async_wait_for(lambda: scheduler.queued == 0, WAIT_S, "the queue to empty")
            assert not blocker.done()  # the slot was freed by the cancel, not by the worker
            queued_again = asyncio.ensure_future(scheduler.submit(_job(policy, loop, seed=1)))
            await blocker
            return await queued_again
        finally:
            scheduler.stop()

    assert _run(main()).output.nfe >= 1


def _prev(policy, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, size=(n, policy.cfg.action.dim)).astype(np.float32)


def _warm_job(policy, loop, prev, delay=0, **kwargs):
    return _job(policy, loop, prev=prev, delay=delay, **kwargs)


def test_warm_and_cold_jobs_share_steps_and_match_the_policy_alone(policy):
    """Warm rows (own iterate, offset, held prefix), their probe rows and cold rows in one
    iteration-level batch; each reply as if the request had been alone."""
    horizon = policy.cfg.action.horizon
    # Warm rows at the served budget (K_max 10): their secant steps depend on differences of
    # successive field values, so 30 steps on this unconverged tiny field would let the float
    # rounding of different batch sizes grow past 1e-5.
    specs = [
        dict(label=0, seed=1),
        dict(label=1, seed=2, prev=_prev(policy, horizon - 1, 1), delay=1, max_steps=10),
        dict(label=2, seed=3, max_steps=4),
        dict(label=0, seed=4, prev=_prev(policy, 1, 2), delay=0, max_steps=10),
        dict(label=1, seed=5, prev=_prev(policy, horizon, 3), delay=2, max_steps=10),
    ]

    async def main():
        loop = asyncio.get_running_loop()
        recorder = Recorder()
        scheduler = Scheduler(policy, "toy", observer=recorder)
        scheduler.start()
        try:
            jobs = []
            for s in specs:
                kw = {k: v for k, v in s.items() if k not in ("prev", "delay")}
                if "prev" in s:
                    jobs.append(_warm_job(policy, loop, s["prev"], s["delay"], **kw))
                else:
                    jobs.append(_job(policy, loop, **kw))
            return await asyncio.gather(*(scheduler.submit(j) for j in jobs)), recorder.batches
        finally:
            scheduler.stop()

    results, batches = _run(main())
    assert max(batches) > 1
    # Each result says how batched the step that finished it was (the tracing span's rows).
    assert max(r.step_rows for r in results) > 1
    assert all(1 <= r.step_rows <= max(batches) for r in results)
    for s, result in zip(specs, results, strict=True):
        label = s["label"]
        obs = {STATE_KEY: label_state(label, 3), "prompt": f"go to target {label}"}
        request = PolicyRequest(
            obs,
            max_steps=s.get("max_steps", 30),
            tolerance=0.4,
            seed=s["seed"],
            prev_actions=s.get("prev"),
            inference_delay=s.get("delay", 0),
        )
        (direct,) = policy.infer([request])
        out = result.output
        assert out.warm_started == ("prev" in s) == direct.warm_started
        assert out.nfe == direct.nfe and out.probe_nfe == direct.probe_nfe
        assert np.allclose(out.actions, direct.actions, atol=1e-5)
        assert out.ood_score == pytest.approx(direct.ood_score, rel=1e-5, abs=1e-5)
        if s.get("delay"):
            d = s["delay"]
            assert out.actions[:d].tobytes() == s["prev"][:d].tobytes()


def test_a_warm_job_takes_two_rows_with_its_probe(policy):
    from geco.config import replace

    cfg = replace(policy.cfg, sampler={"warm_start": {"ood_score": "probe"}})
    probed = GeCOPolicy(cfg, policy.model)

    async def main():
        loop = asyncio.get_running_loop()
        recorder = Recorder()
        scheduler = Scheduler(probed, "toy", max_batch_size=2, observer=recorder)
        scheduler.start()
        try:
            job = _warm_job(probed, loop, _prev(policy, 2), max_steps=3, tolerance=0.0)
            result = await scheduler.submit(job)
            return result, recorder.batches
        finally:
            scheduler.stop()

    result, batches = _run(main())
    probe = probed.cfg.sampler.warm_start.probe
    assert result.output.warm_started and result.output.probe_nfe == probe.max_steps
    assert batches[0] == 2  # the warm row and its probe row in one step
    (direct,) = probed.infer(
        [
            PolicyRequest(
                {STATE_KEY: label_state(0, 3), "prompt": "go to target 0"},
                max_steps=3,
                tolerance=0.0,
                seed=0,
                prev_actions=_prev(policy, 2),
            )
        ]
    )
    assert result.output.ood_score == pytest.approx(direct.ood_score, rel=1e-5)


def _answered_early(job: Job, seen: list[tuple[str, bool, object]]) -> Job:
    """``job`` with an ``on_done`` recording (thread, was the future already set, result)."""
    job.on_done = lambda r: seen.append((threading.current_thread().name, job.future.done(), r))
    return job


def test_an_idle_worker_answers_from_its_own_thread_before_the_loop(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy")
        scheduler.start()
        try:
            seen: list = []
            results = []
            for i in range(3):  # one at a time: the worker has nothing else to do
                results.append(
                    await scheduler.submit(_answered_early(_job(policy, loop, seed=i), seen))
                )
            return seen, results
        finally:
            scheduler.stop()

    seen, results = _run(main())
    assert [(thread, set_yet) for thread, set_yet, _ in seen] == [("scheduler-toy", False)] * 3
    assert [r for _, _, r in seen] == results  # the very result the loop then returns


def test_a_busy_worker_leaves_the_answer_to_the_loop(policy):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy")
        scheduler.start()
        try:
            long_seen: list = []
            short_seen: list = []
            long_job = _job(policy, loop, max_steps=5000, tolerance=0.0)  # outlasts the short one
            long_job = _answered_early(long_job, long_seen)
            long_task = asyncio.ensure_future(scheduler.submit(long_job))
            await async_wait_for(lambda: long_job.started, WAIT_S, "the long job to start")
            short_job = _answered_early(_job(policy, loop, max_steps=1, seed=5), short_seen)
            short = await scheduler.submit(short_job)
            still_running = not long_task.done()
            await long_task
            return short, still_running, long_seen, short_seen
        finally:
            scheduler.stop()

    short, still_running, long_seen, short_seen = _run(main())
    assert still_running and short.output.nfe == 1
    assert short_seen == []  # it finished beside the long row: the worker went straight on
    assert len(long_seen) == 1  # the long one finished alone


def test_a_failing_early_answer_leaves_the_job_to_the_loop(policy, caplog):
    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(policy, "toy")
        scheduler.start()
        try:
            job = _job(policy, loop, seed=1)
            job.on_done = lambda r: 1 / 0
            return await scheduler.submit(job)
        finally:
            scheduler.stop()

    result = _run(main())
    assert result.output.nfe >= 1
    assert "answering from the worker thread failed" in caplog.text


def _variant(policy, name):
    """The tiny policy as each variant the scheduler must execute like ``infer``."""
    from geco.config import replace
    from geco.model import GeCOModel

    if name == "rf":
        cfg = replace(policy.cfg, objective={"kind": "rf"}, network={"time_conditioning": True})
        torch.manual_seed(0)
        return GeCOPolicy(cfg, GeCOModel(cfg))
    warm_start = {
        "plain": {},
        "probe": {"ood_score": "probe", "probe": {"max_steps": 3, "tolerance": 0.0}},
        "contrast": {"ood_score": "contrast", "probe": {"max_steps": 3, "tolerance": 0.0}},
    }[name]
    return GeCOPolicy(replace(policy.cfg, sampler={"warm_start": warm_start}), policy.model)


@pytest.mark.parametrize("variant", ["plain", "probe", "contrast", "rf"])
@pytest.mark.parametrize("kind", ["first", "cold", "warm", "warm_prefix"])
def test_the_scheduler_executes_a_plan_exactly_as_infer_does(policy, variant, kind):
    """One call at a time through the scheduler: the same actions (bit for bit), NFE, score,
    flag, probe and kind as ``GeCOPolicy.infer`` for the same request and seed."""
    model = _variant(policy, variant)
    horizon = model.cfg.action.horizon
    obs = {STATE_KEY: label_state(2, 3), "prompt": "go to target 2"}
    warm = kind.startswith("warm")
    request = PolicyRequest(
        obs,
        seed=11,
        prev_actions=_prev(model, horizon - 1, 4) if warm else None,
        inference_delay=1 if kind == "warm_prefix" else 0,
        episode_start=kind == "first",
    )

    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(model, "toy")
        scheduler.start()
        try:
            job = Job(
                batch=model.prepare([obs]),
                plan=model.plan(request),
                deadline=None,
                loop=loop,
                future=loop.create_future(),
            )
            return await scheduler.submit(job)
        finally:
            scheduler.stop()

    served = _run(main()).output
    (direct,) = model.infer([request])
    assert served.actions.tobytes() == direct.actions.tobytes()
    assert (served.nfe, served.converged, served.ood, served.kind) == (
        direct.nfe,
        direct.converged,
        direct.ood,
        direct.kind,
    )
    assert served.ood_score == direct.ood_score and served.seed == direct.seed == 11
    assert served.residual_norms == direct.residual_norms
    assert (served.probe_nfe, served.probe_residual_norms) == (
        direct.probe_nfe,
        direct.probe_residual_norms,
    )
    assert served.warm_started == warm and served.kind.value == kind


@pytest.mark.parametrize("mode", ["iteration", "batch"])
def test_no_step_holds_more_rows_than_the_cap_with_the_contrast_probe(policy, mode):
    """Warm calls of a model that scores them with the contrast take two rows each (their own
    and the probe): the scheduler counts both, so no step exceeds ``max_batch_size``."""
    model = _variant(policy, "contrast")
    cap = 4

    async def main():
        loop = asyncio.get_running_loop()
        recorder = Recorder()
        scheduler = Scheduler(model, "toy", max_batch_size=cap, mode=mode, observer=recorder)
        scheduler.start()
        try:
            jobs = [
                _job(model, loop, label=i % 3, seed=i, max_steps=3, prev=_prev(model, 3, i))
                if i % 4
                else _job(model, loop, label=i % 3, seed=i, max_steps=5)
                for i in range(16)
            ]
            await asyncio.gather(*(scheduler.submit(j) for j in jobs))
            return recorder.batches
        finally:
            scheduler.stop()

    batches = _run(main())
    assert max(batches) <= cap
    assert cap in batches  # the cap was reached: the test saw concurrent warm calls


@pytest.mark.parametrize("variant", ["plain", "probe", "rf"])
@pytest.mark.parametrize("warm", [False, True])
def test_a_batch_job_s_noise_drawn_when_prepared_is_what_the_worker_would_draw(
    policy, variant, warm
):
    """``/score`` draws each item's initial noise while preparing it (``BatchJob.noise``), off
    the worker: the items compute exactly as ``infer`` does. Noise of other seeds changes a
    cold item's actions, so the drawn noise is what the executor starts from."""
    from geco_server.runtime.jobs import BatchJob

    model = _variant(policy, variant)
    horizon = model.cfg.action.horizon
    observations = [
        {STATE_KEY: label_state(i % 3, 3), "prompt": f"go to target {i % 3}"} for i in range(5)
    ]
    requests = [
        PolicyRequest(obs, seed=20 + i, prev_actions=_prev(model, horizon - 1, i) if warm else None)
        for i, obs in enumerate(observations)
    ]

    def batch_job(loop, seeds):
        plans = [model.plan(r) for r in requests]
        noise = torch.stack([model.initial_noise(s) for s in seeds])
        future = loop.create_future()
        return BatchJob(model.prepare(observations), plans, loop, future, noise=noise)

    async def main():
        loop = asyncio.get_running_loop()
        scheduler = Scheduler(model, "toy")
        scheduler.start()
        try:
            own = await scheduler.submit_batch(batch_job(loop, [r.seed for r in requests]))
            other = await scheduler.submit_batch(batch_job(loop, [900 + r.seed for r in requests]))
            return own, other
        finally:
            scheduler.stop()

    own, other = _run(main())
    direct = model.infer(requests)
    for served, expected in zip(own, direct, strict=True):
        assert served.actions.tobytes() == expected.actions.tobytes()
        assert (served.nfe, served.ood_score, served.ood) == (
            expected.nfe,
            expected.ood_score,
            expected.ood,
        )
    if not warm:  # a cold row starts from its noise (a warm one from prev_actions)
        pairs = zip(own, other, strict=True)
        assert any(a.actions.tobytes() != b.actions.tobytes() for a, b in pairs)


def test_preparing_threads_hand_the_gil_over_every_yield_interval(policy, monkeypatch):
    """Between items, batch preparation hands the GIL over (a zero-length sleep) once per
    ``YIELD_EVERY_S`` it has held it, not at every item: each hand-off is a system call."""
    from geco_server.runtime import scheduler as module

    handoffs = []
    monkeypatch.setattr(module.time, "sleep", lambda s: handoffs.append(s))
    scheduler = Scheduler(policy, "toy")
    started = time.perf_counter()
    for _ in range(20_000):
        scheduler.yield_to_live()
    held = time.perf_counter() - started
    assert handoffs and set(handoffs) == {0}
    assert len(handoffs) <= held / module.YIELD_EVERY_S + 1
    assert len(handoffs) < 20_000 // 4  # far fewer than one per item
