"""The Open Inference Protocol (KServe v2) mapping of a GeCO model, shared by gRPC and REST.

**Inputs** are the observation keys the model declares, by name: a state is ``FP32``
``[B, dim]``, an image ``UINT8`` ``[B, H, W, 3]`` or, encoded, ``BYTES`` ``[B]`` (each element
JPEG or PNG bytes; base64 text in JSON ``data``; ``codec/images.py`` decodes them), the prompt
``BYTES`` ``[B]`` (``[B, 1]`` is accepted too, for an encoded image as well). The batch
dimension may be left out for one observation (``[dim]``, ``[H, W, 3]``, ``[]``). Datatypes
are checked strictly, as Triton does: a state sent as ``FP64`` is refused, naming the input
and the datatype expected.

**Outputs** always carry the batch dimension, Triton's convention for a model with
``max_batch_size > 0`` (what ``tritonclient`` users index with ``[0]``): ``actions`` ``FP32``
``[B, horizon, action_dim]`` in robot units, ``nfe`` ``INT32`` ``[B]``, ``ood_score`` ``FP32``
``[B]``, ``ood`` ``BOOL`` ``[B]``, ``converged`` ``BOOL`` ``[B]``, and with ``return_trace``
``residual_norms`` ``FP32`` ``[B, K]`` (rows shorter than the longest padded with NaN).

**Parameters** (request ``parameters``): GeCO's ``max_steps``, ``tolerance``, ``seed`` and
``return_trace``; Triton's ``timeout`` in **microseconds** (what ``tritonclient``'s
``infer(timeout=…)`` sends; GeCO's own APIs take seconds). Triton's ``priority``,
``sequence_id``, ``sequence_start``, ``sequence_end``, ``binary_data_output`` and ``triton_*``
names are accepted and have no effect; any other name is refused. With ``B > 1`` rows each go
to the scheduler as their own request (so they batch with other clients'), row ``i`` with
seed ``seed + i`` when a seed is given; a batch answers only when all its rows have.

**Tensor bytes** are little-endian and row-major; a ``BYTES`` element is a 4-byte
little-endian length and its bytes; limits and refusals are the server's one tensor codec,
``geco_server.codec.tensors``.

This module only maps between tensors and the data plane; sending rows to the service is
``dispatch.py``'s, and what the protocol reports about models is ``metadata.py``'s.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geco.config import ObservationFeature
from geco_server.codec import tensors
from geco_server.runtime.dataplane import InferResponse
from geco_server.runtime.errors import InvalidRequest

#: Fixed-size datatypes: numpy dtype (little-endian).
NUMERIC: dict[str, np.dtype[Any]] = {
    "BOOL": np.dtype(np.bool_),
    "UINT8": np.dtype("<u1"),
    "UINT16": np.dtype("<u2"),
    "UINT32": np.dtype("<u4"),
    "UINT64": np.dtype("<u8"),
    "INT8": np.dtype("<i1"),
    "INT16": np.dtype("<i2"),
    "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"),
    "FP16": np.dtype("<f2"),
    "FP32": np.dtype("<f4"),
    "FP64": np.dtype("<f8"),
}
DATATYPES = (*NUMERIC, "BYTES")
#: The datatype each kind of observation feature must arrive as.
FEATURE_DATATYPE = {"state": "FP32", "image": "UINT8", "prompt": "BYTES"}
#: An image may also arrive encoded: one JPEG or PNG a ``BYTES`` element.
ENCODED_IMAGE = "BYTES"
#: Outputs in the order they are returned, and their datatypes.
OUTPUTS = {
    "actions": "FP32",
    "nfe": "INT32",
    "ood_score": "FP32",
    "ood": "BOOL",
    "converged": "BOOL",
    "warm_started": "BOOL",
}
TRACE_OUTPUT = "residual_norms"
#: GeCO parameters passed to the data plane as they are.
GECO_PARAMETERS = ("max_steps", "tolerance", "seed", "return_trace", "inference_delay")
#: The optional warm-start input: FP32 ``[B, n, action_dim]`` (or ``[n, action_dim]``), robot units.
PREV_ACTIONS = "prev_actions"
#: Triton's reserved request parameters: accepted, and without effect here (``timeout`` aside).
TRITON_PARAMETERS = (
    "sequence_id",
    "sequence_start",
    "sequence_end",
    "priority",
    "binary_data_output",
    "headers",
)


# --- tensors ------------------------------------------------------------------------------


def check_shape(name: str, shape: Iterable[Any]) -> tuple[int, ...]:
    return tensors.check_shape(name, shape)


def decode_raw(name: str, datatype: str, shape: tuple[int, ...], data: bytes | memoryview) -> Any:
    """The array that ``data`` holds, a zero-copy view (BYTES: an object array of bytes)."""
    if datatype == "BYTES":
        return tensors.bytes_elements(name, shape, data)
    return tensors.from_bytes(name, NUMERIC.get(datatype), datatype, shape, data, DATATYPES)


def decode_list(name: str, datatype: str, shape: tuple[int, ...], values: Any) -> Any:
    """An array from JSON ``data`` or typed gRPC contents (flat or nested, row-major)."""
    count = math.prod(shape)
    Refusal = tensors.Refusal
    if datatype != "BYTES" and datatype not in NUMERIC:
        raise Refusal.UNSUPPORTED_DTYPE.error(name, dtype=datatype, allowed=list(DATATYPES))
    flat = tensors.flatten(name, values)
    if len(flat) != count:
        raise Refusal.ELEMENT_COUNT.error(name, got=len(flat), shape=list(shape), expected=count)
    if datatype == "BYTES":
        if not all(isinstance(item, str | bytes) for item in flat):
            raise Refusal.BYTES_NOT_STRINGS.error(name)
        items = [item.encode("utf-8") if isinstance(item, str) else item for item in flat]
        return tensors.object_array(items, shape)
    kinds = {"BOOL": (bool,), "FP16": (int, float), "FP32": (int, float), "FP64": (int, float)}
    allowed = kinds.get(datatype, (int,))
    if any(
        not isinstance(v, allowed) or (bool not in allowed and isinstance(v, bool)) for v in flat
    ):
        raise Refusal.ELEMENT_KIND.error(name, dtype=datatype, kind=_kind_word(datatype))
    try:
        array = np.asarray(flat, dtype=NUMERIC[datatype])
    except (OverflowError, ValueError, TypeError) as exc:
        raise Refusal.ELEMENT_RANGE.error(name, dtype=datatype, detail=exc) from exc
    return array.reshape(shape)


def _kind_word(datatype: str) -> str:
    if datatype == "BOOL":
        return "true/false values"
    return "numbers" if datatype.startswith("FP") else "integers"


# --- requests -----------------------------------------------------------------------------


@dataclass(frozen=True)
class InputHeader:
    """An input tensor's declared name, datatype and shape, before its data is read."""

    name: str
    datatype: str
    shape: tuple[int, ...]


def check_input(
    header: InputHeader, features: Mapping[str, ObservationFeature], model: str
) -> int | None:
    """Refuse an unknown name, a wrong datatype or shape before any data is read.

    Returns the input's batch size, or None for an input without the batch dimension.
    """
    if header.name == PREV_ACTIONS:
        return _check_prev_actions(header)
    feature = features.get(header.name)
    if feature is None:
        raise InvalidRequest(
            f"unknown input {header.name!r}; model {model!r} takes inputs {sorted(features)}",
            header.name,
        )
    expected = FEATURE_DATATYPE[feature.kind]
    encoded = feature.kind == "image" and header.datatype == ENCODED_IMAGE
    if header.datatype != expected and not encoded:
        also = f" (or {ENCODED_IMAGE}, JPEG or PNG)" if feature.kind == "image" else ""
        raise InvalidRequest(
            f"input {header.name!r} has datatype {header.datatype!r}, expected {expected}{also}",
            header.name,
        )
    # An element is a whole observation value (a prompt, an encoded image).
    dims, shape = (() if encoded else tuple(feature.shape)), header.shape
    if shape == dims:
        return None
    if len(shape) == len(dims) + 1 and shape[1:] == dims:
        return shape[0]
    if not dims and len(shape) == 2 and shape[1] == 1:
        return shape[0]
    raise InvalidRequest(
        f"input {header.name!r} has shape {list(shape)}, expected {[-1, *dims]} "
        f"(or {list(dims)} for one observation)",
        header.name,
    )


def _check_prev_actions(header: InputHeader) -> int | None:
    if header.datatype != "FP32":
        raise InvalidRequest(
            f"input {PREV_ACTIONS!r} has datatype {header.datatype!r}, expected FP32", PREV_ACTIONS
        )
    if len(header.shape) == 3:
        return header.shape[0]
    if len(header.shape) == 2:
        return None
    raise InvalidRequest(
        f"input {PREV_ACTIONS!r} has shape {list(header.shape)}, expected [-1, n, action_dim] "
        "(or [n, action_dim] for one observation)",
        PREV_ACTIONS,
    )


def batch_size(sizes: Mapping[str, int | None], max_rows: int) -> int:
    """The request's batch size, which every batched input must agree on."""
    batched = {name: size for name, size in sizes.items() if size is not None}
    values = set(batched.values())
    if len(values) > 1:
        raise InvalidRequest(f"inputs disagree on the batch size: {batched}")
    rows = values.pop() if values else 1
    if rows > 1 and len(batched) < len(sizes):
        unbatched = sorted(set(sizes) - set(batched))
        raise InvalidRequest(
            f"inputs {unbatched} have no batch dimension while the others have {rows} rows"
        )
    if not 1 <= rows <= max_rows:
        raise InvalidRequest(f"batch size {rows} is outside [1, {max_rows}]")
    return rows


def split_rows(
    arrays: Mapping[str, Any], sizes: Mapping[str, int | None], rows: int
) -> list[dict[str, Any]]:
    """One observation per row; a BYTES element becomes its bytes."""
    out: list[dict[str, Any]] = [{} for _ in range(rows)]
    for name, array in arrays.items():
        for i in range(rows):
            value = array if sizes[name] is None else array[i]
            if isinstance(value, np.ndarray) and value.dtype == object and value.size == 1:
                value = value.reshape(-1)[0]
            out[i][name] = value
    return out


def parameter_payload(params: Mapping[str, Any]) -> tuple[dict[str, Any], float | None]:
    """GeCO parameters for the data plane, and Triton's ``timeout`` (µs) in seconds."""
    geco: dict[str, Any] = {}
    timeout_s = None
    for key, value in params.items():
        if key in GECO_PARAMETERS:
            geco[key] = value
        elif key == "timeout":
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise InvalidRequest(
                    f"parameter 'timeout' is in microseconds and must be an integer > 0, "
                    f"got {value!r}",
                    "timeout",
                )
            timeout_s = value / 1e6
        elif key in TRITON_PARAMETERS or key.startswith("triton_"):
            continue
        else:
            raise InvalidRequest(
                f"unknown parameter {key!r}; GeCO takes {list(GECO_PARAMETERS)} and 'timeout' "
                f"(microseconds)",
                key,
            )
    return geco, timeout_s


# --- responses ----------------------------------------------------------------------------


def output_arrays(results: Sequence[InferResponse]) -> dict[str, np.ndarray]:
    """The outputs of a batch of answers, each with the batch dimension first."""
    arrays = {
        "actions": np.stack([np.asarray(r.actions, dtype="<f4") for r in results]),
        "nfe": np.array([r.nfe for r in results], dtype="<i4"),
        "ood_score": np.array([r.ood_score for r in results], dtype="<f4"),
        "ood": np.array([r.ood for r in results], dtype=np.bool_),
        "converged": np.array([r.converged for r in results], dtype=np.bool_),
        "warm_started": np.array([r.warm_started for r in results], dtype=np.bool_),
    }
    if any(r.residual_norms is not None for r in results):
        traces = [r.residual_norms or () for r in results]
        longest = max((len(t) for t in traces), default=0)
        padded = np.full((len(traces), longest), np.nan, dtype="<f4")
        for i, trace in enumerate(traces):
            padded[i, : len(trace)] = trace
        arrays[TRACE_OUTPUT] = padded
    return arrays


def output_datatype(name: str) -> str:
    return OUTPUTS.get(name, "FP32")


def requested_outputs(requested: Sequence[str], return_trace: bool) -> list[str]:
    """The outputs to return, in order, checked before any compute: the requested ones, or all."""
    available = [*OUTPUTS, TRACE_OUTPUT] if return_trace else list(OUTPUTS)
    if not requested:
        return available
    for name in requested:
        if name == TRACE_OUTPUT and not return_trace:
            raise InvalidRequest(
                f"output {name!r} is only returned with the parameter return_trace", name
            )
        if name not in available:
            raise InvalidRequest(f"unknown output {name!r}; the model returns {available}", name)
    if len(set(requested)) != len(requested):
        raise InvalidRequest(f"outputs are requested more than once: {list(requested)}")
    return list(requested)


def response_parameters(results: Sequence[InferResponse]) -> dict[str, Any]:
    """Server timings (ms; the slowest row's) and, for one row, the seed used."""
    params: dict[str, Any] = {
        "queue_ms": max(r.timings.queue_ms for r in results),
        "policy_infer_ms": max(r.timings.compute_ms for r in results),
        "server_infer_ms": max(r.timings.total_ms for r in results),
    }
    if len(results) == 1:
        params["seed"] = results[0].seed
    return params
