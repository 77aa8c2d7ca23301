"""Batch offline scoring: ``POST /v1/models/{model}/score`` over many observations.

The body holds N observations, by ``Content-Type``:

- ``application/x-ndjson`` (JSON lines): one observation map per line;
- ``application/msgpack``: a list of observation maps, or one map of arrays with a leading
  dimension N (a recorded episode);
- ``application/x-npz``: a NumPy ``.npz`` archive of arrays with leading dimension N (loaded
  without pickle; a prompt is a string array).
- ``application/vnd.apache.parquet``: a table of one observation per row, such as a LeRobot
  dataset's ``data/…/*.parquet`` file (``codec/parquet.py``: ``observation.state`` is read as
  ``observation/state``; ``task_index`` values look up the ``tasks`` query parameter, a JSON
  list of the dataset's task texts).

Query parameters ``max_steps``, ``tolerance`` apply to every item; item i gets ``seed + i``
when ``seed`` is given; ``return_actions=true`` adds each chunk. The reply streams JSON lines:
one ``{"index", "nfe", "ood_score", "ood", "converged"}`` per item in order, with the item's
``episode_index`` and ``frame_index`` when it carries them (a parquet row does) (or
``{"index", "error"}`` for an item that fails validation, without stopping the rest), then one
``{"summary": {count, errors, nfe mean/p50/p90/p99/max, ood rate, score histogram}}``
(``geco_client.summary``), with a per-episode table ``episodes`` when items carry an episode.

How it runs (docs/architecture.md, "Live calls and batch work"):

- The body is decoded a chunk at a time (``codec/items.py``, at most ``CHUNK_ITEMS`` items,
  each within the model's limits) in the decode pool, yielding to the event loop between
  chunks; an undecodable item refuses the whole body (400) before any line is sent.
- Each chunk becomes one batch job (``runtime/jobs.BatchJob``): its items validated, their
  images decoded, prepared as one batch, planned and their initial noise drawn — in the
  decode pool, while the worker computes the chunks before it. At most
  :data:`LOOKAHEAD_JOBS` chunks of one request are prepared or queued at once, besides those
  computing, so a large body never holds much more than that in tensors. A request's first
  chunks are small (:data:`FIRST_CHUNK_ITEMS`, doubling up to ``CHUNK_ITEMS``), so the worker
  starts computing after a few items, not a full chunk.
- The scheduler computes batch items in the ``batch`` class: ``--score-batch-size`` rows a
  step when no live call is recent, ``--score-live-rows`` while one is, and never while a live
  row is computing; live calls come first (``runtime/scheduler.py``).
- Each chunk's lines are encoded together and sent as one write.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from torch import Tensor

from geco.errors import ObservationError
from geco.execution import PolicyOutput
from geco.plan import CallPlan
from geco_client.summary import episode_stop_call, summarize
from geco_server.codec.bodies import encode_json
from geco_server.codec.images import decode_all, is_encoded
from geco_server.codec.items import CHUNK_BYTES, CHUNK_ITEMS, NDJSON, item_source
from geco_server.codec.limits import refusal_delay
from geco_server.http.body import connection_of, read_body
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.dataplane import InferRequest
from geco_server.runtime.errors import InvalidRequest, Overloaded, ServerError, Unavailable
from geco_server.runtime.jobs import BatchJob
from geco_server.runtime.parameters import RequestSplitter
from geco_server.runtime.service import InferenceService

#: The share of time a scoring upload may spend decoding (the rest it waits).
DECODE_DUTY = 0.5
#: Item keys echoed in the item's result, not given to the model (a LeRobot frame's place).
CARRIED_KEYS = ("episode_index", "frame_index")
#: Chunks of one request prepared or queued for compute at once.
LOOKAHEAD_JOBS = 3
#: Items of a request's first chunk; each next chunk doubles, up to ``CHUNK_ITEMS``.
FIRST_CHUNK_ITEMS = 32
#: Items prepared in one call: the most the preparing thread holds the GIL for in one go.
PREPARE_SLICE = 32


def scoring_router(service: InferenceService) -> APIRouter:
    router = APIRouter()

    def require_key(request: Request) -> None:
        service.check_key(request.headers.get("authorization"))

    @router.post(
        "/v1/models/{model}/score",
        tags=["inference"],
        response_class=StreamingResponse,
        responses={200: {"content": {NDJSON: {}}, "description": "JSON lines, summary last"}},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    NDJSON: {"schema": {"type": "string"}},
                    "application/msgpack": {"schema": {"type": "string", "format": "binary"}},
                    "application/x-npz": {"schema": {"type": "string", "format": "binary"}},
                },
            }
        },
    )
    async def score(
        model: str,
        request: Request,
        max_steps: int | None = Query(None, ge=1),
        tolerance: float | None = Query(None, ge=0),
        seed: int | None = Query(None, ge=0),
        return_actions: bool = Query(False),
        tasks: str | None = Query(
            None, description="parquet bodies: the JSON list of task texts task_index indexes"
        ),
    ) -> StreamingResponse:
        """Score many observations; streams one JSON line per item, then a summary line."""
        with service.count("http_score") as count:
            require_key(request)
            if not service.ready:
                raise Unavailable("the server is not ready")
            name, _ = service.model(model)  # 404 before reading the body
            count.model = name
            content_type = request.headers.get("content-type")
            task_texts = _task_list(tasks)
            extra = {
                k: v
                for k, v in (("max_steps", max_steps), ("tolerance", tolerance))
                if v is not None
            }
            job = ScoringJob(service, name, extra, seed, return_actions)
            async with refusal_delay():
                body = await read_body(request, service.settings.max_request_bytes)
                await job.decode(body, content_type, connection_of(request), task_texts)
            if not job.count:
                raise InvalidRequest("no observations to score")
            # Counted when its stream ends; here only if it is refused before streaming.
            return StreamingResponse(job.stream(count.detach()), media_type=NDJSON)

    return router


def chunk_sizes() -> Iterator[int]:
    """Items of a request's decode chunks, in turn: ``FIRST_CHUNK_ITEMS``, doubling up to
    ``CHUNK_ITEMS``, then ``CHUNK_ITEMS`` for ever."""
    size = FIRST_CHUNK_ITEMS
    while True:
        yield size
        size = min(2 * size, CHUNK_ITEMS)


def _is_index(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and bool(value >= 0)


def _task_list(tasks: str | None) -> list[str] | None:
    if tasks is None:
        return None
    try:
        value = json.loads(tasks)
    except json.JSONDecodeError:
        value = None
    if not isinstance(value, list) or not all(isinstance(t, str) for t in value):
        raise InvalidRequest("tasks must be a JSON list of strings (the dataset's task texts)")
    return value


@dataclass
class _Chunk:
    """One decode chunk of a scoring body: items ``base …``, then, once prepared, what each
    answers: an error line, or its place in the chunk's batch job."""

    base: int
    items: list[Any]
    size: int
    lines: dict[int, dict[str, Any]] = field(default_factory=dict)  # offset → error line
    wheres: dict[int, dict[str, int]] = field(default_factory=dict)  # offset → carried keys
    computed: list[int] = field(default_factory=list)  # offsets in the batch job, in order
    task: asyncio.Future[list[PolicyOutput] | None] | None = None


class _Place:
    """One chunk's place in a request's lookahead window, given up once (whichever comes
    first: its items all computing, or the chunk done)."""

    def __init__(self, window: asyncio.Semaphore) -> None:
        self._window: asyncio.Semaphore | None = window

    def leave(self) -> None:
        if self._window is not None:
            self._window.release()
            self._window = None


class ScoringJob:
    """One ``/score`` request: its chunks decoded (:meth:`decode`), each prepared and computed
    as a batch job as soon as it is decoded, its lines streamed in order (:meth:`stream`)."""

    def __init__(
        self,
        service: InferenceService,
        model: str,
        extra: dict[str, Any],
        seed: int | None,
        return_actions: bool,
    ) -> None:
        self.service, self.model = service, model
        self.extra, self.seed, self.return_actions = extra, seed, return_actions
        _, self.policy = service.model(model)
        self.scheduler = service.schedulers[model]
        self.metadata = service.metadata(model)
        self.splitter = RequestSplitter(
            self.policy.cfg.observation, service.settings.max_steps_limit
        )
        self.images = service.codec.images.get(model, {})
        self.chunks: list[_Chunk] = []
        self.count = 0
        self.prompts: dict[int, str] = {}  # an episode's prompt, for the episode-level test
        self._window = asyncio.Semaphore(LOOKAHEAD_JOBS)

    # --- decoding (before the reply starts) ---------------------------------------------------

    async def decode(
        self,
        body: bytes,
        content_type: str | None,
        connection: Any,
        tasks: list[str] | None = None,
    ) -> None:
        """Every item of the body, a chunk at a time in the decode pool, each chunk's compute
        started as soon as it is decoded; an undecodable item cancels them and refuses the
        body (400)."""
        metadata = self.metadata
        source = item_source(
            body,
            content_type,
            self.service.codec.limits.of(self.model),
            self.service.settings.max_request_bytes,
            tasks,
            metadata.prompt_key,
            [f.key for f in metadata.observation],
        )
        source.pause = self.scheduler.yield_to_live
        decoder = self.service.codec.decoder
        try:
            for chunk_items in chunk_sizes():
                size = min(len(body), CHUNK_BYTES)
                started = time.perf_counter()
                items = await decoder.run(size, connection, source.take, chunk_items)
                if not items:
                    return
                chunk = _Chunk(self.count, items, len(items))
                self.count += len(items)
                self.chunks.append(chunk)
                chunk.task = asyncio.ensure_future(self._compute(chunk))
                # A bounded rate: decoding at most half the time, so the pool's thread (which
                # holds the GIL while it decodes) leaves the loop and the model's worker theirs.
                pause = (time.perf_counter() - started) * (1 - DECODE_DUTY) / DECODE_DUTY
                await asyncio.sleep(pause)
        except BaseException:
            self.cancel()
            raise

    def cancel(self) -> None:
        for chunk in self.chunks:
            if chunk.task is not None:
                chunk.task.cancel()

    # --- preparing and computing (a chunk at a time, in order) ----------------------------------

    async def _compute(self, chunk: _Chunk) -> list[PolicyOutput] | None:
        """Prepare the chunk in the decode pool and compute it as a batch job (None: no item
        of it reached the model). A ``ServerError`` answers each of its items.

        The chunk holds a place in the lookahead window while it is prepared or queued, and
        gives it up as soon as all its items are computing, not when the last is answered: the
        next chunk is then prepared while this one's slowest rows run out, and the worker's
        batch never waits for it."""
        await self._window.acquire()
        window = _Place(self._window)
        try:
            loop = asyncio.get_running_loop()
            preparer = self.scheduler.batch_preparer
            prepared = await loop.run_in_executor(preparer, self._prepare, chunk)
            if prepared is None:
                return None
            if self.service.draining:
                raise Unavailable("the server is shutting down; retry on another replica")
            batch, plans, noise = prepared
            job = BatchJob(
                batch, plans, loop, loop.create_future(), on_computing=window.leave, noise=noise
            )
            self.service.in_flight += 1
            try:
                while True:
                    try:
                        return await self.scheduler.submit_batch(job)
                    except Overloaded:
                        # The queue admitted this request already: a later chunk of it waits
                        # for its own earlier one to leave the queue rather than be refused.
                        earlier = self._pending_before(chunk)
                        if earlier is None:
                            raise
                        await asyncio.wait({earlier})
            finally:
                self.service.in_flight -= 1
        finally:
            window.leave()

    def _pending_before(self, chunk: _Chunk) -> asyncio.Future[Any] | None:
        """The nearest earlier chunk of this request still computing, if any."""
        for other in reversed(self.chunks[: self.chunks.index(chunk)]):
            if other.task is not None and not other.task.done():
                return other.task
        return None

    def _prepare(self, chunk: _Chunk) -> tuple[dict[str, Tensor], list[CallPlan], Tensor] | None:
        """The chunk's items checked, split and planned, their observations prepared as one
        batch (the decode pool's thread). Each item that fails gets its error line."""
        requests: list[tuple[int, InferRequest]] = []
        pause = self.scheduler.yield_to_live
        for offset, item in enumerate(chunk.items):
            pause()
            index = chunk.base + offset
            if not isinstance(item, dict):
                error = InvalidRequest(
                    f"item must be an observation map, got {type(item).__name__}"
                )
                chunk.lines[offset] = {"index": index, **error.body()}
                continue
            where = {k: item.pop(k) for k in CARRIED_KEYS if k in item}
            if not all(_is_index(v) for v in where.values()):
                error = InvalidRequest(f"{', '.join(where)} must be non-negative integers")
                chunk.lines[offset] = {"index": index, **error.body()}
                continue
            where = {k: int(v) for k, v in where.items()}
            if where:
                chunk.wheres[offset] = where
            key = self.metadata.prompt_key
            prompt = item.get(key) if key else None
            if "episode_index" in where and isinstance(prompt, str):
                self.prompts.setdefault(where["episode_index"], prompt)
            payload = {**item, **self.extra}
            if self.seed is not None:
                payload["seed"] = self.seed + index
            try:
                request = self.splitter(payload)
                request = self._decoded(request)
            except ServerError as exc:
                chunk.lines[offset] = {"index": index, **where, **exc.body()}
                continue
            requests.append((offset, request))
        chunk.items = []  # what is left of them is in the requests
        return self._plan(chunk, requests)

    def _decoded(self, request: InferRequest) -> InferRequest:
        """The request with its encoded images decoded (``codec/images``)."""
        if not self.images:
            return request
        observation = request.observation
        keys = [k for k in self.images if k in observation and is_encoded(observation[k])]
        if not keys:
            return request
        return replace(request, observation=decode_all(self.images, observation, keys))

    def _plan(
        self, chunk: _Chunk, requests: list[tuple[int, InferRequest]]
    ) -> tuple[dict[str, Tensor], list[CallPlan], Tensor] | None:
        """Prepare the requests' observations and plan each, a slice at a time (giving way to
        live calls between slices); an item the policy refuses gets its error line, as a live
        call's would (prepare first, then plan)."""
        policy, pause = self.policy, self.scheduler.yield_to_live
        parts: list[dict[str, Tensor]] = []
        kept: list[tuple[int, InferRequest]] = []
        for start in range(0, len(requests), PREPARE_SLICE):
            pause()
            part = requests[start : start + PREPARE_SLICE]
            try:
                parts.append(policy.prepare([dict(r.observation) for _, r in part]))
            except ObservationError:  # find which: one at a time
                part = [r for r in part if self._prepares(chunk, *r)]
                if part:
                    parts.append(policy.prepare([dict(r.observation) for _, r in part]))
            kept += part
        planned: list[tuple[int, CallPlan]] = []
        rows: list[int] = []  # of the prepared batch, the rows whose plan stands
        for row, (offset, request) in enumerate(kept):
            try:
                plan = policy.plan(request.policy_request())
            except ObservationError as exc:
                self._refuse(chunk, offset, exc)
                continue
            planned.append((offset, plan))
            rows.append(row)
        if not planned:
            return None
        batch = (
            parts[0] if len(parts) == 1 else {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        )
        if len(rows) < len(kept):
            index = torch.tensor(rows)
            batch = {k: v.index_select(0, index) for k, v in batch.items()}
        chunk.computed = [offset for offset, _ in planned]
        plans = [plan for _, plan in planned]
        # Each item's initial noise, drawn here rather than by the model's worker.
        noise = torch.stack([policy.initial_noise(plan.seed) for plan in plans])
        return batch, plans, noise

    def _prepares(self, chunk: _Chunk, offset: int, request: InferRequest) -> bool:
        try:
            self.policy.prepare([dict(request.observation)])
        except ObservationError as exc:
            self._refuse(chunk, offset, exc)
            return False
        return True

    def _refuse(self, chunk: _Chunk, offset: int, exc: ObservationError) -> None:
        error = InvalidRequest(str(exc), key=exc.key)
        where = chunk.wheres.get(offset, {})
        chunk.lines[offset] = {"index": chunk.base + offset, **where, **error.body()}

    # --- answering ------------------------------------------------------------------------------

    async def stream(self, count: RequestCount) -> AsyncIterator[bytes]:
        """Each chunk's lines in order as its batch job is answered, then the summary."""
        stop_call = episode_stop_call(getattr(self.metadata.ood, "episode", None))
        results: list[dict[str, Any]] = []
        with count:
            try:
                for chunk in self.chunks:
                    lines = await self._lines(chunk)
                    results += lines
                    yield self._encode(lines)
                summary = summarize(results, stop_call, self.prompts)
                yield encode_json({"summary": summary}) + b"\n"
            finally:
                self.cancel()

    async def _lines(self, chunk: _Chunk) -> list[dict[str, Any]]:
        assert chunk.task is not None
        outputs: list[PolicyOutput] | None = None
        failure: dict[str, Any] | None = None
        try:
            outputs = await chunk.task
        except ServerError as exc:
            failure = exc.body()
        done = dict(zip(chunk.computed, outputs or (), strict=False))
        lines = []
        for offset in range(chunk.size):
            line = chunk.lines.get(offset)
            if line is None:
                index, where = chunk.base + offset, chunk.wheres.get(offset, {})
                out = done.get(offset)
                if out is None:
                    line = {"index": index, **where, **(failure or {})}
                else:
                    line = {
                        "index": index,
                        **where,
                        "nfe": out.nfe,
                        "ood_score": out.ood_score,
                        "ood": out.ood,
                        "converged": out.converged,
                    }
                    if self.return_actions:
                        line["actions"] = out.actions
            lines.append(line)
        return lines

    def _encode(self, lines: list[dict[str, Any]]) -> bytes:
        """The lines as JSON lines, one bytes object; a scored item's line is formatted
        directly (the same text ``encode_json`` gives it), any other through ``encode_json``."""
        if self.return_actions:
            return b"".join(encode_json(line) + b"\n" for line in lines)
        return "".join(_line(line) for line in lines).encode()


def _line(line: dict[str, Any]) -> str:
    """One result line as ``encode_json`` writes it; a scored item's formatted directly."""
    if "nfe" not in line or "actions" in line:
        return encode_json(line).decode() + "\n"
    where = "".join(f',"{k}":{line[k]:d}' for k in CARRIED_KEYS if k in line)
    score = float(line["ood_score"])
    text = repr(score) if math.isfinite(score) else "null"
    ood = "true" if line["ood"] else "false"
    converged = "true" if line["converged"] else "false"
    return (
        f'{{"index":{line["index"]:d}{where},"nfe":{int(line["nfe"]):d},"ood_score":{text},'
        f'"ood":{ood},"converged":{converged}}}\n'
    )
