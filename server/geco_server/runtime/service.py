"""The one data plane every transport calls: validate, schedule, answer, count.

``InferenceService.infer(payload, model=…, transport=…)`` takes a decoded request (a flat map
of observation keys and parameters), returns the response fields of DESIGN §5 (``actions`` as
a float32 array in robot units) or raises a ``ServerError``. Validation happens here, before
anything is queued, so a bad request never reaches the model or disturbs other clients.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from typing import Any

from geco.errors import ObservationError
from geco.policy import GeCOPolicy
from geco_server.runtime.auth import authorized
from geco_server.runtime.errors import (
    InvalidRequest,
    ModelNotFound,
    ServerError,
    Unauthenticated,
    Unavailable,
)
from geco_server.runtime.metrics import ServerMetrics
from geco_server.runtime.parameters import MAX_SEED, RequestParameters, split_request
from geco_server.runtime.repository import Repository, warm_up
from geco_server.runtime.scheduler import Job, JobResult, Scheduler, SchedulerObserver
from geco_server.runtime.settings import ServerSettings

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
        )


class InferenceService:
    def __init__(
        self,
        repository: Repository,
        settings: ServerSettings,
        metrics: ServerMetrics,
        api_keys: frozenset[str] = frozenset(),
    ) -> None:
        self.repository = repository
        self.settings = settings
        self.metrics = metrics
        self.api_keys = api_keys
        self.schedulers: dict[str, Scheduler] = {}
        self.ready = False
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
                mode=self.settings.batching,  # type: ignore[arg-type]
                observer=_MetricsObserver(
                    self.metrics, name, stops_early=policy.cfg.objective.kind == "geco"
                ),
            )
            self.metrics.set_queue_capacity(name, self.settings.max_queue_size)
            scheduler.start()
            self.schedulers[name] = scheduler
            cfg = policy.cfg
            self.metrics.set_model_info(name, cfg.version, cfg.objective.kind)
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

    async def infer(
        self,
        payload: Any,
        *,
        model: str | None = None,
        transport: str,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        started = time.perf_counter()
        # Unknown names are counted under one label: clients must not mint metric series.
        label = "_unknown"
        self.in_flight += 1
        try:
            if self.draining:
                raise Unavailable("the server is shutting down; retry on another replica")
            name, policy = self.model(model)
            label = name
            job, params = self._job(policy, payload, timeout_s)
            result = await self.schedulers[name].submit(job)
        except ServerError as exc:
            self.metrics.observe_request(
                label, transport, exc.outcome, time.perf_counter() - started
            )
            raise
        finally:
            self.in_flight -= 1
        response = self._response(name, policy, result, params.return_trace)
        total = time.perf_counter() - started
        response["server_timing"]["infer_ms"] = total * 1e3
        self.metrics.observe_request(name, transport, "ok", total)
        return response

    def _job(
        self, policy: GeCOPolicy, payload: Any, timeout_s: float | None
    ) -> tuple[Job, RequestParameters]:
        cfg = policy.cfg
        observation, params = split_request(payload, cfg.observation, self.settings.max_steps_limit)
        try:
            batch = policy.prepare([observation])
        except ObservationError as exc:
            raise InvalidRequest(str(exc), key=exc.key) from exc
        timeout = params.timeout if params.timeout is not None else timeout_s
        loop = asyncio.get_running_loop()
        job = Job(
            batch=batch,
            max_steps=params.max_steps or policy.default_max_steps,
            tolerance=cfg.sampler.tolerance if params.tolerance is None else params.tolerance,
            seed=secrets.randbelow(MAX_SEED) if params.seed is None else params.seed,
            deadline=None if timeout is None else time.monotonic() + timeout,
            loop=loop,
            future=loop.create_future(),
        )
        return job, params

    @staticmethod
    def _response(
        name: str, policy: GeCOPolicy, result: JobResult, return_trace: bool
    ) -> dict[str, Any]:
        out = result.output
        response: dict[str, Any] = {
            "actions": out.actions,
            "nfe": int(out.nfe),
            "ood_score": float(out.ood_score),
            "ood": bool(out.ood),
            "converged": bool(out.converged),
            "model": name,
            "version": policy.cfg.version,
            "seed": int(out.seed),
            "queue_ms": result.queue_s * 1e3,
            "policy_timing": {"infer_ms": result.compute_s * 1e3},
            "server_timing": {"queue_ms": result.queue_s * 1e3},
        }
        if return_trace:
            response["residual_norms"] = [float(r) for r in out.residual_norms]
        return response
