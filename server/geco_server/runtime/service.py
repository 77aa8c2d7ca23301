"""The one data plane every transport calls: validate, schedule, answer.

``InferenceService.infer(request, model=…)`` takes a typed ``InferRequest`` (``dataplane.py``)
and returns a typed ``InferResponse`` (``actions`` float32 in robot units) or raises a
``ServerError``. Validation against the model happens here, before anything is queued, so a
bad request never reaches the model or disturbs other clients. Every transport counts its
requests through ``count(transport)`` (``accounting.py``), refusals before this point included.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Hashable
from dataclasses import replace

from geco.errors import ObservationError
from geco.policy import GeCOPolicy, PolicyOutput
from geco_server.codec.served import ServedCodec
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.auth import authorized
from geco_server.runtime.dataplane import InferRequest, InferResponse, Timings
from geco_server.runtime.errors import (
    InvalidRequest,
    ModelNotFound,
    Unauthenticated,
    Unavailable,
)
from geco_server.runtime.jobs import WorkClass
from geco_server.runtime.metadata import ModelMetadata, OodSetup
from geco_server.runtime.metrics import ServerMetrics
from geco_server.runtime.repository import Repository
from geco_server.runtime.scheduler import BatchLimits, Job, JobResult, Scheduler, SchedulerObserver
from geco_server.runtime.settings import ServerSettings
from geco_server.runtime.warmup import warm_up

log = logging.getLogger(__name__)


class _MetricsObserver(SchedulerObserver):
    def __init__(self, metrics: ServerMetrics, model: str, stops_early: bool) -> None:
        # ``stops_early``: the objective has a convergence test (GeCO); rectified flow always
        # runs its fixed step count, so "unconverged at the budget" does not apply to it.
        self.metrics, self.model, self.stops_early = metrics, model, stops_early

    def queue_depth(self, depth: int) -> None:
        self.metrics.set_queue_depth(self.model, depth)

    def batch(self, rows: int) -> None:
        self.metrics.observe_batch(self.model, rows)

    def class_queue_depth(self, work: WorkClass, depth: int) -> None:
        self.metrics.set_class_queue_depth(self.model, work, depth)

    def class_batch(self, work: WorkClass, rows: int) -> None:
        self.metrics.observe_class_batch(self.model, work, rows)

    def batch_outputs(self, outputs: list[PolicyOutput]) -> None:
        stops = self.stops_early
        self.metrics.observe_batch_items(
            self.model,
            (
                (o.nfe, o.ood_score, o.ood, stops and not o.converged, o.warm_started)
                for o in outputs
            ),
        )

    def result(self, result: JobResult) -> None:
        out = result.output
        self.metrics.observe_result(
            self.model,
            out.nfe,
            out.ood_score,
            out.ood,
            result.queue_s,
            result.compute_s,
            budget_exhausted=self.stops_early and not out.converged,
            warm=bool(getattr(out, "warm_started", False)),
        )


class InferenceService:
    def __init__(
        self,
        repository: Repository,
        settings: ServerSettings,
        metrics: ServerMetrics,
        api_keys: frozenset[str] = frozenset(),
        codec: ServedCodec | None = None,
    ) -> None:
        self.repository = repository
        self.settings = settings
        self.metrics = metrics
        self.api_keys = api_keys
        #: What decoding the models' requests needs (limits, decoder, image features); the
        #: transports read it. Built from the repository when not given.
        self.codec = codec or ServedCodec.build(repository.metadata, settings, repository.default)
        self.schedulers: dict[str, Scheduler] = {}
        self.ready = False
        #: The lame-duck phase after SIGTERM: every readiness probe says not ready while calls
        #: are still served (``lame_duck.py``).
        self.lame_duck = False
        self.draining = False
        self.in_flight = 0

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Warm up every model, then start its scheduler; ready only once all are up."""
        for name, policy in self.repository.policies.items():
            started = time.perf_counter()
            warm_up(policy)
            log.info("model %s warmed up in %.0f ms", name, (time.perf_counter() - started) * 1e3)
            scheduler = Scheduler(
                policy,
                name,
                max_batch_size=self.settings.max_batch_size,
                max_queue_delay_us=self.settings.max_queue_delay_us,
                max_queue_size=self.settings.max_queue_size,
                mode=self.settings.batching,
                batch_limits=BatchLimits(
                    rows=self.settings.score_batch_size,
                    rows_under_live=self.settings.score_live_rows,
                    live_window_s=self.settings.score_live_window_s,
                    threads=self.settings.score_threads,
                ),
                observer=_MetricsObserver(
                    self.metrics, name, stops_early=policy.variant.stops_early
                ),
            )
            self.metrics.set_queue_capacity(name, self.settings.max_queue_size)
            scheduler.start()
            self.schedulers[name] = scheduler
            cfg = policy.cfg
            self.metrics.set_model_info(name, cfg.version, cfg.objective.kind)
            self.metrics.set_ood_false_alarm_rate(name, OodSetup.of(cfg.ood).call_false_alarm_rate)
        self.ready = True

    def begin_drain(self) -> None:
        """Readiness false and new requests refused (503 / UNAVAILABLE); in-flight ones go on."""
        self.ready = False
        self.draining = True

    async def drained(self, timeout_s: float) -> bool:
        """Wait until no request is in flight (or the timeout passes)."""
        deadline = time.monotonic() + timeout_s
        while self.in_flight and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        return self.in_flight == 0

    def stop(self) -> None:
        """Readiness false, then every scheduler finishes what it has and ends."""
        self.ready = False
        for scheduler in self.schedulers.values():
            scheduler.stop(timeout=self.settings.shutdown_grace_s)

    # --- requests -----------------------------------------------------------------------------

    def check_key(self, header: str | None) -> None:
        if not authorized(header, self.api_keys):
            missing = not header
            raise Unauthenticated(
                "missing API key: send 'Authorization: Api-Key <key>'"
                if missing
                else "the API key is not valid"
            )

    def model(self, name: str | None) -> tuple[str, GeCOPolicy]:
        chosen = name or self.repository.default
        policy = self.repository.policies.get(chosen)
        if policy is None:
            raise ModelNotFound(
                f"model {chosen!r} not found; serving {sorted(self.repository.policies)}"
            )
        return chosen, policy

    def count(self, transport: str) -> RequestCount:
        """Open the one count of a request arriving on ``transport`` (``runtime/accounting``)."""
        return RequestCount(self.metrics, self.schedulers, transport)

    def metadata(self, name: str | None) -> ModelMetadata:
        chosen, _ = self.model(name)
        return self.repository.metadata[chosen]

    async def infer(
        self,
        request: InferRequest,
        *,
        model: str | None = None,
        timeout_s: float | None = None,
        connection: Hashable | None = None,
        reply: Callable[[InferResponse], None] | None = None,
    ) -> InferResponse:
        """Decode its encoded images, validate ``request`` against the model, queue it, and
        answer it (or raise).

        ``timeout_s``: the transport's deadline (a header, the gRPC deadline); the request's own
        ``timeout`` parameter wins when given. ``connection``: whose decode budget the images
        use (``codec/offload.py``; None: the request's own). Counting is the transport's.
        ``reply``: called on the model's worker thread with the result as soon as it is
        computed, before this coroutine resumes (``Job.on_done``): a transport that can write
        from that thread answers from there. The same result is then returned here.
        """
        started = time.perf_counter()
        self.in_flight += 1
        early: list[InferResponse] = []
        try:
            if self.draining:
                raise Unavailable("the server is shutting down; retry on another replica")
            name, policy = self.model(model)
            observation = await self.codec.decode_images(name, request.observation, connection)
            if observation is not request.observation:
                request = replace(request, observation=observation)
            job = self._job(policy, request, timeout_s)
            if reply is not None:

                def on_done(done: JobResult) -> None:  # the worker thread
                    early.append(_infer_response(name, policy, request, done, started))
                    reply(early[0])

                job.on_done = on_done
            result = await self.schedulers[name].submit(job)
        finally:
            self.in_flight -= 1
        return early[0] if early else _infer_response(name, policy, request, result, started)

    def _job(self, policy: GeCOPolicy, request: InferRequest, timeout_s: float | None) -> Job:
        """The request validated and planned (``GeCOPolicy.plan``), ready for the scheduler."""
        params = request.parameters
        try:
            batch = policy.prepare([dict(request.observation)])
            plan = policy.plan(request.policy_request())
        except ObservationError as exc:
            raise InvalidRequest(str(exc), key=exc.key) from exc
        timeout = params.timeout if params.timeout is not None else timeout_s
        loop = asyncio.get_running_loop()
        return Job(
            batch=batch,
            plan=plan,
            deadline=None if timeout is None else time.monotonic() + timeout,
            loop=loop,
            future=loop.create_future(),
        )


def _infer_response(
    name: str, policy: GeCOPolicy, request: InferRequest, result: JobResult, started: float
) -> InferResponse:
    """What a transport answers: the job's output with the model, version and timings."""
    out = result.output
    return InferResponse(
        model=name,
        version=str(policy.cfg.version),
        actions=out.actions,
        nfe=int(out.nfe),
        converged=bool(out.converged),
        ood_score=float(out.ood_score),
        ood=bool(out.ood),
        seed=int(out.seed),
        timings=Timings(
            queue_ms=result.queue_s * 1e3,
            compute_ms=result.compute_s * 1e3,
            total_ms=(time.perf_counter() - started) * 1e3,
            step_rows=result.step_rows,
        ),
        warm_started=bool(out.warm_started),
        residual_norms=(
            tuple(float(r) for r in out.residual_norms) if request.parameters.return_trace else None
        ),
    )
