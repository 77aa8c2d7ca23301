"""Batch offline scoring: ``POST /v1/models/{model}/score`` over many observations.

The body holds N observations, by ``Content-Type``:

- ``application/x-ndjson`` (JSON lines): one observation map per line;
- ``application/msgpack``: a list of observation maps, or one map of arrays with a leading
  dimension N (a recorded episode);
- ``application/x-npz``: a NumPy ``.npz`` archive of arrays with leading dimension N (loaded
  without pickle; a prompt is a string array).

Query parameters ``max_steps``, ``tolerance`` apply to every item; item i gets ``seed + i``
when ``seed`` is given; ``return_actions=true`` adds each chunk. The reply streams JSON lines:
one ``{"index", "nfe", "ood_score", "ood", "converged"}`` per item in order (or
``{"index", "error"}`` for an item that fails validation, without stopping the rest), then one
``{"summary": {count, errors, nfe mean/p50/p90/p99/max, ood rate, score histogram}}``.
Items go through the same scheduler as live traffic, at most ``max_batch_size`` at a time, so a
big scoring job batches well without starving robots.
"""

from __future__ import annotations

import asyncio
import io
import json
import zipfile
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from geco_client import msgpack_numpy
from geco_server.codec.bodies import encode_json, is_msgpack
from geco_server.http.body import read_body
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.errors import InvalidRequest, ServerError, Unavailable
from geco_server.runtime.parameters import split_request
from geco_server.runtime.service import InferenceService

NDJSON = "application/x-ndjson"
NPZ_TYPES = ("application/x-npz", "application/npz")
HISTOGRAM_EDGES = (0.0, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4, 12.8, float("inf"))


def parse_items(body: bytes, content_type: str | None) -> list[dict[str, Any]]:
    kind = (content_type or "").split(";")[0].strip().lower()
    if kind in (NDJSON, "application/jsonl", "application/json-lines"):
        items = []
        for number, line in enumerate(body.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                items.append(json.loads(line))
            except RecursionError as exc:
                raise InvalidRequest(f"line {number} is nested too deeply") from exc
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InvalidRequest(f"line {number} is not valid JSON: {exc}") from exc
        return items
    if is_msgpack(content_type):
        try:
            data = msgpack_numpy.unpackb(body)
        except msgpack_numpy.CodecError as exc:
            raise InvalidRequest(f"body is not valid msgpack-numpy: {exc}") from exc
        if isinstance(data, list):
            return data
        if isinstance(data, dict):
            return _unstack(data)
        raise InvalidRequest("msgpack body must be a list of observations or a map of arrays")
    if kind in NPZ_TYPES:
        try:
            loaded = np.load(io.BytesIO(body), allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise InvalidRequest("body is a single .npy array; send an .npz archive of arrays")
            with loaded as archive:
                return _unstack({k: archive[k] for k in archive.files})
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise InvalidRequest(f"body is not a readable .npz archive (no pickle): {exc}") from exc
    raise InvalidRequest(
        f"unsupported Content-Type {content_type!r} for scoring; use {NDJSON}, "
        f"application/msgpack or application/x-npz"
    )


def _unstack(columns: dict[str, Any]) -> list[dict[str, Any]]:
    """A map of arrays with a common leading dimension N → N observation maps."""
    arrays = {k: np.asarray(v) for k, v in columns.items()}
    lengths = {k: a.shape[0] if a.ndim else None for k, a in arrays.items()}
    n = next(iter(lengths.values()), None)
    if n is None or None in lengths.values() or len(set(lengths.values())) != 1:
        raise InvalidRequest(f"every array needs the same leading dimension N, got {lengths}")
    items = []
    for i in range(n):
        item = {}
        for key, array in arrays.items():
            value = array[i]
            item[key] = str(value) if array.dtype.kind in "US" else value
        items.append(item)
    return items


def summarize(results: list[dict[str, Any]]) -> dict[str, Any]:
    good = [r for r in results if "error" not in r]
    summary: dict[str, Any] = {"count": len(results), "errors": len(results) - len(good)}
    if not good:
        return summary
    nfe = np.array([r["nfe"] for r in good], dtype=np.float64)
    scores = np.array([r["ood_score"] for r in good], dtype=np.float64)
    counts, _ = np.histogram(scores, bins=np.array(HISTOGRAM_EDGES))
    summary |= {
        "nfe": {
            "mean": float(nfe.mean()),
            "p50": float(np.percentile(nfe, 50)),
            "p90": float(np.percentile(nfe, 90)),
            "p99": float(np.percentile(nfe, 99)),
            "max": int(nfe.max()),
        },
        "converged_rate": float(np.mean([r["converged"] for r in good])),
        "ood_rate": float(np.mean([r["ood"] for r in good])),
        "ood_score": {
            "mean": float(scores.mean()),
            "p50": float(np.percentile(scores, 50)),
            "p99": float(np.percentile(scores, 99)),
            "histogram": {
                "edges": [e if np.isfinite(e) else None for e in HISTOGRAM_EDGES],
                "counts": counts.tolist(),
            },
        },
    }
    return summary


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
    ) -> StreamingResponse:
        """Score many observations; streams one JSON line per item, then a summary line."""
        with service.count("http_score") as count:
            require_key(request)
            if not service.ready:
                raise Unavailable("the server is not ready")
            name, _ = service.model(model)  # 404 before reading the body
            count.model = name
            body = await read_body(request, service.settings.max_request_bytes)
            items = parse_items(body, request.headers.get("content-type"))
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

    async def one(index: int, item: Any) -> dict[str, Any]:
        async with limiter:
            if not isinstance(item, dict):
                error = InvalidRequest(
                    f"item must be an observation map, got {type(item).__name__}"
                )
                return {"index": index, **error.body()}
            payload = {**item, **extra}
            if seed is not None:
                payload["seed"] = seed + index
            try:
                response = await service.infer(split_request(payload, spec, limit), model=model)
            except ServerError as exc:
                return {"index": index, **exc.body()}
            result: dict[str, Any] = {
                "index": index,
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
            yield encode_json({"summary": summarize(results)}) + b"\n"
        finally:
            for task in tasks:
                task.cancel()
