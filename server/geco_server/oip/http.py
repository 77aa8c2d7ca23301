"""The Open Inference Protocol (KServe v2) REST API under ``/v2``, for ``tritonclient.http``
and KServe's REST client.

Routes: ``GET /v2`` (server metadata), ``GET /v2/health/live`` and ``/v2/health/ready``
(``{"live": true}`` / ``{"ready": true}``, 503 when not ready), ``GET /v2/models``,
``GET /v2/models/{m}[/versions/{v}]`` (metadata), ``…/ready``, ``…/config`` (Triton's model
configuration, for perf_analyzer) and ``POST …/infer``.

An infer body is JSON, or — the binary tensor extension, ``tritonclient``'s default — a JSON
header of ``Inference-Header-Content-Length`` bytes followed by the inputs' raw bytes in input
order (each input's ``parameters.binary_data_size`` says how many are its own). Outputs come
back binary when the request's ``binary_data_output`` parameter or an output's ``binary_data``
parameter asks, otherwise as JSON ``data``. Content-Type is not relied on (tritonclient sends
none). Errors are ``{"error": "<message>"}`` with the status of ``geco_server.runtime.errors``.
Bodies are bounded by what ``--max-batch-size`` rows of the model can hold (``codec/limits.py``)
before they are parsed, and a large one decodes off the event loop (``codec/offload.py``).
How a model maps to tensors and parameters: ``oip_codec``. Metrics: transport ``oip_http``.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import zlib
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from geco_server.codec.bodies import check_json, loads
from geco_server.codec.limits import (
    ByteCap,
    DecodeLimits,
    check_count,
    refusal_delay,
    served_limits,
)
from geco_server.codec.offload import decoder_for
from geco_server.http.body import connection_of, read_body
from geco_server.oip import codec as oip
from geco_server.oip import metadata as oip_metadata
from geco_server.oip.dispatch import infer_rows, resolve_model, row_requests
from geco_server.runtime.dataplane import InferResult
from geco_server.runtime.errors import InvalidRequest, PayloadTooLarge, ServerError, Unavailable
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

TRANSPORT = "oip_http"
HEADER_LENGTH = "inference-header-content-length"


def _error(status: int, message: str, headers: Mapping[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status, headers=dict(headers or {}))


def oip_errors(
    route: Callable[..., Awaitable[Response | dict[str, Any]]],
) -> Callable[..., Awaitable[Response | dict[str, Any]]]:
    """Answer ``ServerError`` as the protocol's ``{"error": "<message>"}``, not GeCO's object."""

    @functools.wraps(route)
    async def wrapper(*args: Any, **kwargs: Any) -> Response | dict[str, Any]:
        try:
            return await route(*args, **kwargs)
        except ServerError as exc:
            return _error(exc.status, exc.message, exc.headers())
        except Exception:
            log.exception("unexpected error on an Open Inference Protocol route")
            return _error(500, "internal error")

    return wrapper


# --- request and response bodies ------------------------------------------------------------


def decompress(body: bytes, encoding: str | None, limit: int, cap: ByteCap | None = None) -> bytes:
    """``Content-Encoding`` gzip or deflate (tritonclient's options), capped at ``limit`` (413)
    or at the model's smaller ``cap`` (400 naming it); inflating stops there."""
    kind = (encoding or "identity").strip().lower()
    if kind == "identity":
        return body
    if kind not in ("gzip", "deflate"):
        raise InvalidRequest(f"unsupported Content-Encoding {encoding!r}; use gzip or deflate")
    bound = min(limit, cap.limit) if cap is not None else limit
    inflater = zlib.decompressobj(wbits=31 if kind == "gzip" else 15)
    try:
        out = inflater.decompress(body, bound + 1)
    except zlib.error as exc:
        raise InvalidRequest(f"body is not valid {kind} data: {exc}") from exc
    if len(out) > bound:
        if cap is not None and cap.limit < limit:
            raise ByteCap(cap.limit, cap.model, "the inflated body").error(len(out))
        raise PayloadTooLarge(f"body inflates past the limit of {limit} bytes")
    return out


def split_body(
    body: bytes, header_length: str | None, limits: DecodeLimits | None = None
) -> tuple[Any, memoryview]:
    """The JSON header (parsed) and the binary part after it.

    With ``limits`` (the model's), the JSON is bounded in bytes and separators by what
    ``--max-batch-size`` rows of the model can hold before it is parsed: a pure-JSON body's
    ``data`` included, so 3 M numbers for a ``[1, 39]`` tensor are refused unread.
    """
    if header_length is None:
        json_part, binary = body, memoryview(b"")
    else:
        if not header_length.strip().isdigit():
            raise InvalidRequest(
                f"Inference-Header-Content-Length must be a byte count, got {header_length!r}"
            )
        length = int(header_length)
        if length == 0:
            raise InvalidRequest(
                "raw binary requests (Inference-Header-Content-Length: 0) are not supported; "
                "send a JSON header naming the inputs"
            )
        if length > len(body):
            raise InvalidRequest(
                f"Inference-Header-Content-Length {length} exceeds the body's {len(body)} bytes"
            )
        json_part, binary = body[:length], memoryview(body)[length:]
    if limits is not None:
        what = "the inference request" if header_length is None else "the inference header"
        check_json(json_part, what, limits.oip_json_bytes, limits.oip_json_separators, limits.model)
    header = loads(json_part, "the inference request")
    if not isinstance(header, dict):
        raise InvalidRequest("the inference request must be a JSON object")
    return header, binary


def _field(entry: Mapping[str, Any], key: str, kind: type, where: str) -> Any:
    value = entry.get(key)
    if not isinstance(value, kind):
        raise InvalidRequest(f"{where}: {key!r} must be a {kind.__name__}, got {value!r}")
    return value


def decode_request(
    service: InferenceService,
    model: str,
    header: Mapping[str, Any],
    binary: memoryview,
    limits: DecodeLimits | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any], float | None]:
    """(observation rows, GeCO parameters, the ``timeout`` parameter in seconds)."""
    _, policy = service.model(model)
    features = {f.key: f for f in policy.cfg.observation.features}
    inputs = header.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise InvalidRequest("'inputs' must be a non-empty list of input tensors")
    if limits is not None:
        check_count("the inference request", "inputs", len(inputs), limits.inputs, model)
        params = header.get("parameters")
        if isinstance(params, dict):
            count = len(params)
            check_count(
                "the inference request", "parameters", count, limits.oip_max_parameters, model
            )
        outputs = header.get("outputs")
        if isinstance(outputs, list):
            count = len(outputs)
            check_count("the inference request", "outputs", count, limits.oip_max_outputs, model)
    sizes: dict[str, int | None] = {}
    arrays: dict[str, Any] = {}
    offset = 0
    for index, entry in enumerate(inputs):
        where = f"inputs[{index}]"
        if not isinstance(entry, dict):
            raise InvalidRequest(f"{where} must be an object")
        name = _field(entry, "name", str, where)
        datatype = _field(entry, "datatype", str, where)
        shape = oip.check_shape(name, _field(entry, "shape", list, where))
        if name in sizes:
            raise InvalidRequest(f"input {name!r} is given twice", name)
        sizes[name] = oip.check_input(oip.InputHeader(name, datatype, shape), features, model)
        params = entry.get("parameters") or {}
        if not isinstance(params, dict):
            raise InvalidRequest(f"input {name!r}: 'parameters' must be an object", name)
        size = params.get("binary_data_size")
        if size is not None:
            if isinstance(size, bool) or not isinstance(size, int) or size < 0:
                raise InvalidRequest(f"input {name!r}: binary_data_size must be a byte count", name)
            if offset + size > len(binary):
                raise InvalidRequest(
                    f"input {name!r}: binary_data_size {size} runs past the body's binary part "
                    f"({len(binary) - offset} bytes left)",
                    name,
                )
            arrays[name] = oip.decode_raw(name, datatype, shape, binary[offset : offset + size])
            offset += size
        elif "data" in entry:
            arrays[name] = oip.decode_list(name, datatype, shape, entry["data"])
        else:
            raise InvalidRequest(f"input {name!r} has neither 'data' nor binary_data_size", name)
    if offset != len(binary):
        raise InvalidRequest(f"{len(binary) - offset} bytes of binary data belong to no input")
    rows = oip.split_rows(arrays, sizes, oip.batch_size(sizes, service.settings.max_batch_size))
    params = header.get("parameters") or {}
    if not isinstance(params, dict):
        raise InvalidRequest("'parameters' must be an object")
    geco, timeout_s = oip.parameter_payload(params)
    return rows, geco, timeout_s


def decode_body(
    service: InferenceService,
    model: str,
    body: bytes,
    encoding: str | None,
    header_length: str | None,
    limits: DecodeLimits,
) -> tuple[Any, list[dict[str, Any]], dict[str, Any], float | None, list[str], dict[str, bool]]:
    """A whole infer body, inflated, split and decoded within the model's limits (in the decode
    pool when it is large): (header, rows, GeCO parameters, timeout, outputs, binary outputs)."""
    body = decompress(body, encoding, service.settings.max_request_bytes, limits.oip_body_cap())
    header, binary = split_body(body, header_length, limits)
    rows, params, timeout_s = decode_request(service, model, header, binary, limits)
    names, binary_outputs = requested(header)
    names = oip.requested_outputs(names, params.get("return_trace") is True)
    return header, rows, params, timeout_s, names, binary_outputs


def requested(header: Mapping[str, Any]) -> tuple[list[str], dict[str, bool]]:
    """Requested output names, and which of them want binary data."""
    outputs = header.get("outputs") or []
    if not isinstance(outputs, list):
        raise InvalidRequest("'outputs' must be a list")
    params = header.get("parameters") or {}
    default = bool(params.get("binary_data_output", False)) if isinstance(params, dict) else False
    names, binary = [], {}
    for index, entry in enumerate(outputs):
        if not isinstance(entry, dict):
            raise InvalidRequest(f"outputs[{index}] must be an object")
        name = _field(entry, "name", str, f"outputs[{index}]")
        names.append(name)
        out_params = entry.get("parameters") or {}
        binary[name] = bool(out_params.get("binary_data", default))
    binary["*"] = default
    return names, binary


def _json_data(array: np.ndarray) -> list[Any]:
    flat = array.reshape(-1).tolist()
    if array.dtype.kind == "f":
        return [None if not math.isfinite(v) else v for v in flat]
    return flat


def response_body(
    model: str,
    version: str,
    request_id: Any,
    responses: list[InferResult],
    names: list[str],
    binary: Mapping[str, bool],
) -> Response:
    arrays = oip.output_arrays(responses)
    outputs: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    for name in names:
        array = arrays[name]
        entry: dict[str, Any] = {
            "name": name,
            "datatype": oip.output_datatype(name),
            "shape": list(array.shape),
        }
        if binary.get(name, binary["*"]):
            blob = array.tobytes()
            entry["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            entry["data"] = _json_data(array)
        outputs.append(entry)
    body: dict[str, Any] = {"model_name": model, "model_version": version}
    if request_id is not None:
        body["id"] = request_id
    body["parameters"] = oip.response_parameters(responses)
    body["outputs"] = outputs
    head = json.dumps(body, separators=(",", ":")).encode()
    if not blobs:
        return Response(head, media_type="application/json")
    return Response(
        b"".join([head, *blobs]),
        media_type="application/octet-stream",
        headers={"Inference-Header-Content-Length": str(len(head))},
    )


# --- routes -------------------------------------------------------------------------------


def oip_router(service: InferenceService) -> APIRouter:
    router = APIRouter(tags=["open inference protocol"])
    limits = served_limits(service)  # once, at start: what each model's requests may hold
    decoder = decoder_for(service)

    def require_key(request: Request) -> None:
        service.check_key(request.headers.get("authorization"))

    def both(path: str, method: str = "GET") -> Callable[[Any], Any]:
        """Register a model route with and without ``/versions/{version}``."""

        def register(fn: Any) -> Any:
            add = router.get if method == "GET" else router.post
            add(f"/v2/models/{{model}}{path}")(fn)
            add(f"/v2/models/{{model}}/versions/{{version}}{path}", include_in_schema=False)(fn)
            return fn

        return register

    @router.get("/v2")
    @oip_errors
    async def server_metadata(request: Request) -> dict[str, Any]:
        """The server's name, version and supported protocol extensions."""
        require_key(request)
        return oip_metadata.server_metadata()

    @router.get("/v2/health/live")
    async def live() -> dict[str, Any]:
        """Liveness: the process serves requests."""
        return {"live": True}

    @router.get("/v2/health/ready")
    async def ready() -> JSONResponse:
        """Readiness: every model warmed up and the server not draining (else 503)."""
        if service.ready:
            return JSONResponse({"ready": True})
        return JSONResponse({"ready": False, "error": "the server is not ready"}, status_code=503)

    @router.get("/v2/models")
    @oip_errors
    async def models(request: Request) -> dict[str, Any]:
        """The served models (KServe's listing)."""
        require_key(request)
        return {
            "models": [
                {"name": name, "version": str(p.cfg.version), "ready": service.ready}
                for name, p in service.repository.policies.items()
            ]
        }

    @both("")
    @oip_errors
    async def model_metadata(request: Request, model: str, version: str | None = None) -> Any:
        """A model's inputs and outputs (the batch dimension as -1)."""
        require_key(request)
        name, policy = resolve_model(service, model, version)
        return oip_metadata.model_metadata(name, policy)

    @both("/ready")
    @oip_errors
    async def model_ready(model: str, version: str | None = None) -> Any:
        """Whether a model is ready (503 when not)."""
        name, _ = resolve_model(service, model, version)
        if service.ready and name in service.schedulers:
            return {"name": name, "ready": True}
        return JSONResponse(
            {"name": name, "ready": False, "error": f"model {name!r} is not ready"},
            status_code=503,
        )

    @both("/config")
    @oip_errors
    async def model_config(request: Request, model: str, version: str | None = None) -> Any:
        """Triton's model configuration of a model (what perf_analyzer reads)."""
        require_key(request)
        name, policy = resolve_model(service, model, version)
        return oip_metadata.model_config(name, policy, service)

    @both("/infer", method="POST")
    @oip_errors
    async def infer(request: Request, model: str, version: str | None = None) -> Response:
        """One inference: JSON, or JSON + binary tensors (``Inference-Header-Content-Length``)."""
        with service.count(TRANSPORT) as count:
            require_key(request)
            if not service.ready:
                raise Unavailable("the server is not ready")
            name, policy = resolve_model(service, model, version)
            count.model = name
            limit = service.settings.max_request_bytes
            model_limits = limits.of(name)
            encoding = request.headers.get("content-encoding")
            compressed = (encoding or "identity").strip().lower() != "identity"
            async with refusal_delay():
                body = await read_body(request, limit, model_limits.oip_body_cap(compressed))
                header, rows, params, timeout_s, names, binary_outputs = await decoder.run(
                    len(body),
                    connection_of(request),
                    decode_body,
                    service,
                    name,
                    body,
                    encoding,
                    request.headers.get(HEADER_LENGTH),
                    model_limits,
                )
            requests = row_requests(rows, params, service.settings.max_steps_limit)
            results = await infer_rows(service, name, requests, timeout_s)
            # Responses go uncompressed whatever Accept-Encoding says: a few hundred bytes.
            return response_body(
                name, str(policy.cfg.version), header.get("id"), results, names, binary_outputs
            )

    return router
