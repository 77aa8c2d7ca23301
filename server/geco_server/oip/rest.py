"""Open Inference Protocol REST bodies: inflate, split JSON header from binary tensors, decode
the inputs against the model (declared shapes first, data after), encode the outputs."""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from fastapi.responses import Response

from geco_server.codec.bodies import check_json, loads
from geco_server.codec.limits import (
    ByteCap,
    DecodeLimits,
    check_count,
)
from geco_server.oip import codec as oip
from geco_server.runtime.dataplane import InferResponse
from geco_server.runtime.errors import InvalidRequest, PayloadTooLarge
from geco_server.runtime.service import InferenceService

HEADER_LENGTH = "inference-header-content-length"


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
    responses: list[InferResponse],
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
