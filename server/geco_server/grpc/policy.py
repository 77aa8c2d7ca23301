"""``geco.v1.PolicyService``: GeCO's own gRPC API (``protos/geco/v1/policy.proto``).

A request's tensors are decoded without a copy (``np.frombuffer``) once their byte length is
checked against ``prod(shape) * itemsize`` in Python integers, so a shape claiming billions
of elements costs nothing; the observation, the prompt and the parameters then go to the one
data plane, ``InferenceService.infer``, which validates them against the model. ``Infer``
records metrics under transport ``grpc``, ``StreamInfer`` under ``grpc_stream``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import AsyncIterator, Mapping
from typing import Any

import grpc
import numpy as np

from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
from geco_server.codec.bodies import encode_json
from geco_server.grpc.common import (
    StreamRegistry,
    Undecodable,
    ordered_stream,
    remaining_s,
    unary_handler,
)
from geco_server.runtime.errors import InvalidRequest, ServerError
from geco_server.runtime.repository import model_metadata
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
MAX_DIMS = 8
#: Largest product of a shape's non-zero dimensions: far above any real tensor, below numpy's.
MAX_SHAPE_PRODUCT = 2**48
#: Tensor dtypes accepted on the wire (numpy names), decoded as little-endian.
DTYPES = {
    name: np.dtype(name).newbyteorder("<")
    for name in (
        "bool",
        "uint8",
        "uint16",
        "uint32",
        "uint64",
        "int8",
        "int16",
        "int32",
        "int64",
        "float16",
        "float32",
        "float64",
    )
}


# --- codec --------------------------------------------------------------------------------


def decode_tensor(key: str, tensor: pb.Tensor) -> np.ndarray:
    """The array a ``Tensor`` holds: a read-only view of its bytes, checked before use."""
    dtype = DTYPES.get(tensor.dtype)
    if dtype is None:
        raise InvalidRequest(
            f"tensor {key!r}: unsupported dtype {tensor.dtype!r}; use one of {list(DTYPES)}", key
        )
    shape = list(tensor.shape)
    if len(shape) > MAX_DIMS or any(d < 0 for d in shape):
        raise InvalidRequest(
            f"tensor {key!r}: shape {shape} must have at most {MAX_DIMS} non-negative dimensions",
            key,
        )
    # Even an empty tensor ([0, 2**62]) must have a shape numpy can represent (found by
    # fuzzing: reshape raised ValueError, which reached the client as INTERNAL).
    if math.prod(max(d, 1) for d in shape) > MAX_SHAPE_PRODUCT:
        raise InvalidRequest(f"tensor {key!r}: shape {shape} is too large", key)
    expected = math.prod(shape) * dtype.itemsize  # Python integers: never overflows
    data = tensor.data  # each read of a bytes field is a fresh copy: read it once
    if len(data) != expected:
        raise InvalidRequest(
            f"tensor {key!r}: {len(data)} bytes of data, but {tensor.dtype} {shape} "
            f"takes {expected}",
            key,
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def encode_tensor(array: np.ndarray) -> pb.Tensor:
    array = np.asarray(array)
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=little.tobytes())


def prompt_key(service: InferenceService, model: str | None) -> str:
    """The key of the model's prompt feature ("prompt" for a model without one)."""
    _, policy = service.model(model)
    for feature in policy.cfg.observation.features:
        if feature.kind == "prompt":
            return feature.key
    return "prompt"


def request_payload(
    service: InferenceService, request: pb.InferRequest, remaining: float | None
) -> tuple[dict[str, Any], float | None]:
    """The data plane's flat request, and the call's remaining deadline in seconds."""
    payload: dict[str, Any] = {
        key: decode_tensor(key, tensor) for key, tensor in request.observation.items()
    }
    if request.HasField("prompt"):
        key = prompt_key(service, request.model or None)
        if key in payload:
            raise InvalidRequest(f"{key!r} is given both as a tensor and as the prompt", key)
        payload[key] = request.prompt
    params = request.parameters
    if params.HasField("max_steps"):
        payload["max_steps"] = params.max_steps
    if params.HasField("tolerance"):
        payload["tolerance"] = params.tolerance
    if params.HasField("seed"):
        payload["seed"] = params.seed
    if params.return_trace:
        payload["return_trace"] = True
    if params.HasField("timeout_s"):
        # The earlier of the parameter and the call's deadline wins; the data plane checks it.
        timeout = params.timeout_s
        payload["timeout"] = (
            remaining if remaining is not None and 0 < remaining < timeout else timeout
        )
    return payload, remaining


def response_message(
    request_id: str, response: Mapping[str, Any], prev_total_ms: float | None = None
) -> pb.InferResponse:
    timing = pb.Timing(
        queue_ms=float(response["queue_ms"]),
        policy_infer_ms=float(response["policy_timing"]["infer_ms"]),
        server_infer_ms=float(response["server_timing"]["infer_ms"]),
    )
    if prev_total_ms is not None:
        timing.prev_total_ms = prev_total_ms
    return pb.InferResponse(
        id=request_id,
        actions=encode_tensor(np.asarray(response["actions"], dtype=np.float32)),
        nfe=int(response["nfe"]),
        ood_score=float(response["ood_score"]),
        ood=bool(response["ood"]),
        converged=bool(response["converged"]),
        model=str(response["model"]),
        version=str(response["version"]),
        residual_norms=list(response.get("residual_norms", ())),
        seed=int(response["seed"]),
        timing=timing,
    )


def metadata_message(service: InferenceService, model: str | None) -> pb.ModelMetadata:
    name, policy = service.model(model)
    meta = model_metadata(name, policy)
    action, sampler, ood = meta["action_spec"], meta["sampler"], meta["ood"]
    message = pb.ModelMetadata(
        model=name,
        name=str(meta["name"]),
        version=str(meta["version"]),
        objective=str(meta["objective"]),
        network=str(meta["network"]),
        observation=[
            pb.ObservationFeature(key=f["key"], kind=f["kind"], dtype=f["dtype"], shape=f["shape"])
            for f in meta["observation_spec"]  # type: ignore[attr-defined]
        ],
        prompts=list(meta["prompts"]),  # type: ignore[call-overload]
        action=pb.ActionSpec(
            key=action["key"],  # type: ignore[index]
            horizon=action["horizon"],  # type: ignore[index]
            dim=action["dim"],  # type: ignore[index]
            dtype=action["dtype"],  # type: ignore[index]
            steps_per_call=action["steps_per_call"],  # type: ignore[index]
        ),
        sampler=pb.SamplerDefaults(
            max_steps=sampler["max_steps"],  # type: ignore[index]
            tolerance=sampler["tolerance"],  # type: ignore[index]
            step_sizes=sampler["step_sizes"],  # type: ignore[index]
        ),
        ood=pb.OodSetup(
            detector=ood["detector"],  # type: ignore[index]
            calibrated=ood["calibrated"],  # type: ignore[index]
        ),
        models=sorted(service.repository.policies),
        default_model=service.repository.default,
        json=encode_json(meta).decode(),
    )
    if ood["score_threshold"] is not None:  # type: ignore[index]
        message.ood.score_threshold = ood["score_threshold"]  # type: ignore[index]
    return message


def error_message(exc: ServerError) -> pb.Error:
    return pb.Error(code=exc.grpc_code, message=exc.message, key=exc.key or "")


# --- the service --------------------------------------------------------------------------


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, service: InferenceService, streams: StreamRegistry) -> None:
        self.service = service
        self.streams = streams

    async def _infer(
        self, request: pb.InferRequest, transport: str, remaining: float | None
    ) -> dict[str, Any]:
        started = time.perf_counter()
        try:
            payload, timeout_s = request_payload(self.service, request, remaining)
        except ServerError as exc:  # refused before the data plane: count it here
            chosen = request.model or self.service.repository.default
            label = chosen if chosen in self.service.schedulers else "_unknown"
            elapsed = time.perf_counter() - started
            self.service.metrics.observe_request(label, transport, exc.outcome, elapsed)
            raise
        return await self.service.infer(
            payload, model=request.model or None, transport=transport, timeout_s=timeout_s
        )

    @unary_handler
    async def Infer(
        self, request: pb.InferRequest, context: grpc.aio.ServicerContext
    ) -> pb.InferResponse:
        response = await self._infer(request, "grpc", remaining_s(context))
        return response_message(request.id, response)

    async def StreamInfer(
        self, request_iterator: AsyncIterator[pb.InferRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamInferResponse]:
        previous: list[float | None] = [None]

        async def handle(request: pb.InferRequest) -> tuple[str, dict[str, Any] | ServerError]:
            if isinstance(request, Undecodable):
                return "", InvalidRequest(request.message)
            try:
                return request.id, await self._infer(request, "grpc_stream", remaining_s(context))
            except ServerError as exc:
                return request.id, exc

        async for request_id, result in ordered_stream(
            request_iterator, _safe(handle), self.streams, context
        ):
            if isinstance(result, ServerError):
                yield pb.StreamInferResponse(id=request_id, error=error_message(result))
                continue
            message = response_message(request_id, result, previous[0])
            previous[0] = float(result["server_timing"]["infer_ms"])
            yield pb.StreamInferResponse(id=request_id, response=message)

    @unary_handler
    async def GetMetadata(
        self, request: pb.GetMetadataRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelMetadata:
        return metadata_message(self.service, request.model or None)


def _safe(handle: Any) -> Any:
    """``handle``, with an unexpected exception answered as an in-band INTERNAL error."""

    async def wrapped(request: pb.InferRequest) -> tuple[str, dict[str, Any] | ServerError]:
        try:
            return await handle(request)
        except Exception:
            log.exception("unexpected error on a StreamInfer request")
            return request.id, ServerError("internal error")

    return wrapped
