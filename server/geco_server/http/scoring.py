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
Items go through the same scheduler as live traffic, at most ``max_batch_size`` at a time, so a
big scoring job batches well without starving robots. The body is decoded item by item, each
item within the model's limits (``codec/items.py``), a chunk at a time in the decode pool, so
a 64 MiB upload never holds the event loop.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from geco_client.summary import episode_stop_call, summarize
from geco_server.codec.bodies import encode_json
from geco_server.codec.items import CHUNK_BYTES, NDJSON, item_source
from geco_server.codec.limits import refusal_delay
from geco_server.http.body import connection_of, read_body
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.errors import InvalidRequest, ServerError, Unavailable
from geco_server.runtime.parameters import split_request
from geco_server.runtime.service import InferenceService

#: The share of time a scoring upload may spend decoding (the rest it waits).
DECODE_DUTY = 0.5
#: Item keys echoed in the item's result, not given to the model (a LeRobot frame's place).
CARRIED_KEYS = ("episode_index", "frame_index")


async def decode_items(
    service: InferenceService,
    name: str,
    body: bytes,
    content_type: str | None,
    connection: Any,
    tasks: list[str] | None = None,
) -> list[Any]:
    """Every item of a scoring body, decoded a chunk at a time (``codec/items.py``): in the
    decode pool when the body is large, yielding to the event loop between chunks, each item
    within the model's limits. Any undecodable item refuses the whole body (400)."""
    metadata = service.metadata(name)
    source = item_source(
        body,
        content_type,
        service.codec.limits.of(name),
        service.settings.max_request_bytes,
        tasks,
        metadata.prompt_key,
        [f.key for f in metadata.observation],
    )
    decoder = service.codec.decoder
    items: list[Any] = []
    while True:
        size = min(len(body), CHUNK_BYTES)
        started = time.perf_counter()
        chunk = await decoder.run(size, connection, source.take)
        if not chunk:
            return items
        items.extend(chunk)
        # A bounded rate: decoding at most half the time, so the pool's thread (which holds
        # the GIL while it decodes) leaves the loop and the model's worker theirs.
        await asyncio.sleep((time.perf_counter() - started) * (1 - DECODE_DUTY) / DECODE_DUTY)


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
            async with refusal_delay():
                body = await read_body(request, service.settings.max_request_bytes)
                connection = connection_of(request)
                items = await decode_items(
                    service, name, body, content_type, connection, task_texts
                )
            if not items:
                raise InvalidRequest("no observations to score")
            extra = {
                k: v
                for k, v in (("max_steps", max_steps), ("tolerance", tolerance))
                if v is not None
            }
            # Counted when its stream ends; here only if it is refused before streaming.
            stream = _stream(service, name, items, extra, seed, return_actions, count.detach())
            return StreamingResponse(stream, media_type=NDJSON)

    return router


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


async def _stream(
    service: InferenceService,
    model: str,
    items: list[dict[str, Any]],
    extra: dict[str, Any],
    seed: int | None,
    return_actions: bool,
    count: RequestCount,
) -> AsyncIterator[bytes]:
    window = max(1, service.settings.max_batch_size)
    limiter = asyncio.Semaphore(window)
    _, policy = service.model(model)
    spec, limit = policy.cfg.observation, service.settings.max_steps_limit
    metadata = service.metadata(model)
    stop_call = episode_stop_call(getattr(metadata.ood, "episode", None))
    prompts: dict[int, str] = {}  # an episode's prompt, for the episode-level test

    async def one(index: int, item: Any) -> dict[str, Any]:
        async with limiter:
            if not isinstance(item, dict):
                error = InvalidRequest(
                    f"item must be an observation map, got {type(item).__name__}"
                )
                return {"index": index, **error.body()}
            where = {k: item.pop(k) for k in CARRIED_KEYS if k in item}
            if not all(_is_index(v) for v in where.values()):
                error = InvalidRequest(f"{', '.join(where)} must be non-negative integers")
                return {"index": index, **error.body()}
            where = {k: int(v) for k, v in where.items()}
            prompt = item.get(metadata.prompt_key) if metadata.prompt_key else None
            if "episode_index" in where and isinstance(prompt, str):
                prompts.setdefault(where["episode_index"], prompt)
            payload = {**item, **extra}
            if seed is not None:
                payload["seed"] = seed + index
            try:
                response = await service.infer(split_request(payload, spec, limit), model=model)
            except ServerError as exc:
                return {"index": index, **where, **exc.body()}
            result: dict[str, Any] = {
                "index": index,
                **where,
                "nfe": response.nfe,
                "ood_score": response.ood_score,
                "ood": response.ood,
                "converged": response.converged,
            }
            if return_actions:
                result["actions"] = response.actions
            return result

    with count:
        tasks = [asyncio.ensure_future(one(i, item)) for i, item in enumerate(items)]
        results = []
        try:
            for task in tasks:
                result = await task
                results.append(result)
                yield encode_json(result) + b"\n"
            yield encode_json({"summary": summarize(results, stop_call, prompts)}) + b"\n"
        finally:
            for task in tasks:
                task.cancel()
