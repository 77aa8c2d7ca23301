"""``geco.v1.PolicyService``: GeCO's own gRPC API (``protos/geco/v1/policy.proto``).

A request's tensors are decoded without a copy (``np.frombuffer``) once their byte length is
checked against ``prod(shape) * itemsize`` in Python integers, so a shape claiming billions
of elements costs nothing (a message is bounded by the receive limit the served models' specs
derive, ``codec/limits.py``, and its tensors are counted before any is decoded); the
observation, the prompt and the parameters then go to the one data plane,
``InferenceService.infer``, which validates them against the model. ``Infer`` records metrics
under transport ``grpc``, ``StreamInfer`` under ``grpc_stream``. An image may come encoded
(``encoded_images``: JPEG or PNG bytes by key), which the data plane decodes
(``codec/images.py``).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np

from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
from geco_server.codec import tensors
from geco_server.codec.bodies import encode_json
from geco_server.codec.limits import check_count, refusal_delay
from geco_server.grpc.common import remaining_s, unary_handler
from geco_server.grpc.interceptors import Undecodable
from geco_server.grpc.streams import StreamRegistry, ordered_stream
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.dataplane import InferRequest, InferResponse
from geco_server.runtime.errors import InvalidRequest, ServerError
from geco_server.runtime.parameters import parse_parameters, split_request
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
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
    shape = tensors.check_shape(key, tensor.shape, "tensor")
    data = tensor.data  # each read of a bytes field is a fresh copy: read it once
    return tensors.from_bytes(key, dtype, tensor.dtype, shape, data, list(DTYPES), "tensor")


def encode_tensor(array: np.ndarray) -> pb.Tensor:
    array = np.asarray(array)
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=little.tobytes())


def infer_request(
    service: InferenceService, request: pb.InferRequest, remaining: float | None
) -> InferRequest:
    """The data plane's typed request; the call's deadline caps the ``timeout_s`` parameter."""
    name, policy = service.model(request.model or None)
    limits = service.codec.limits.of(name)
    # protobuf has parsed the message (within the receive limit the specs derive); count
    # before decoding: no more tensors than the model declares.
    size = len(request.observation) + len(request.encoded_images)
    check_count("the request", "observation tensors", size, limits.features, name)
    observation: dict[str, Any] = {
        key: decode_tensor(key, tensor) for key, tensor in request.observation.items()
    }
    for key, data in request.encoded_images.items():  # decoded by the data plane
        if key in observation:
            raise InvalidRequest(f"{key!r} is given both as a tensor and as an encoded image", key)
        observation[key] = data
    if request.HasField("prompt"):
        key = service.repository.metadata[name].prompt_key or "prompt"
        if key in observation:
            raise InvalidRequest(f"{key!r} is given both as a tensor and as the prompt", key)
        observation[key] = request.prompt
    params = request.parameters
    raw: dict[str, Any] = {}
    if params.HasField("max_steps"):
        raw["max_steps"] = params.max_steps
    if params.HasField("tolerance"):
        raw["tolerance"] = params.tolerance
    if params.HasField("seed"):
        raw["seed"] = params.seed
    if params.return_trace:
        raw["return_trace"] = True
    if params.HasField("prev_actions"):
        raw["prev_actions"] = decode_tensor("prev_actions", params.prev_actions)
    if params.HasField("inference_delay"):
        raw["inference_delay"] = params.inference_delay
    if params.HasField("timeout_s"):
        # The earlier of the parameter and the call's deadline wins; the data plane checks it.
        timeout = params.timeout_s
        raw["timeout"] = remaining if remaining is not None and 0 < remaining < timeout else timeout
    spec, limit = policy.cfg.observation, service.settings.max_steps_limit
    if not observation.keys() <= {f.key for f in spec.features}:
        # The same refusal as a flat request's (it names the key and what the model takes).
        split_request({**observation, **raw}, spec, limit)
    return InferRequest(observation, parse_parameters(raw, limit))


def response_message(
    request_id: str, result: InferResponse, prev_total_ms: float | None = None
) -> pb.InferResponse:
    """The reply, its sub-messages filled in place (no intermediate messages to copy in)."""
    response = pb.InferResponse(
        id=request_id,
        nfe=result.nfe,
        ood_score=result.ood_score,
        ood=result.ood,
        converged=result.converged,
        model=result.model,
        version=result.version,
        seed=result.seed,
        warm_started=result.warm_started,
    )
    actions = np.asarray(result.actions, dtype=np.float32)
    little = np.ascontiguousarray(actions, dtype=actions.dtype.newbyteorder("<"))
    tensor = response.actions
    tensor.SetInParent()
    tensor.dtype, tensor.data = "float32", little.tobytes()
    tensor.shape.extend(actions.shape)
    if result.residual_norms:
        response.residual_norms.extend(result.residual_norms)
    timing, timings = response.timing, result.timings
    timing.SetInParent()  # present even when every figure is 0
    timing.queue_ms = timings.queue_ms
    timing.policy_infer_ms = timings.compute_ms
    timing.server_infer_ms = timings.total_ms
    if prev_total_ms is not None:
        timing.prev_total_ms = prev_total_ms
    return response


def metadata_message(service: InferenceService, model: str | None) -> pb.ModelMetadata:
    meta = service.metadata(model)
    message = pb.ModelMetadata(
        model=meta.model,
        name=meta.name,
        version=meta.version,
        objective=meta.objective,
        network=meta.network,
        observation=[
            pb.ObservationFeature(key=f.key, kind=f.kind, dtype=f.dtype, shape=list(f.shape))
            for f in meta.observation
        ],
        prompts=list(meta.prompts),
        action=pb.ActionSpec(
            key=meta.action.key,
            horizon=meta.action.horizon,
            dim=meta.action.dim,
            dtype=meta.action.dtype,
            steps_per_call=meta.action.steps_per_call,
        ),
        sampler=pb.SamplerDefaults(
            max_steps=meta.sampler.max_steps,
            tolerance=meta.sampler.tolerance,
            step_sizes=list(meta.sampler.step_sizes),
        ),
        ood=pb.OodSetup(
            detector=meta.ood.detector,
            calibrated=meta.ood.calibrated,
            score=meta.ood.score,
            episode_test=meta.ood.episode is not None,
        ),
        models=sorted(service.repository.policies),
        default_model=service.repository.default,
        json=encode_json(meta.wire()).decode(),
        image_encodings=list(meta.image_encodings),
        replanning=pb.Replanning(
            mode=meta.replanning.mode,
            steps_per_call=meta.replanning.steps_per_call,
            calibrated_kinds=list(meta.replanning.calibrated_kinds),
        ),
    )
    if meta.ood.score_threshold is not None:
        message.ood.score_threshold = meta.ood.score_threshold
    if meta.ood.call_false_alarm_rate is not None:
        message.ood.call_false_alarm_rate = meta.ood.call_false_alarm_rate
    return message


def error_message(exc: ServerError) -> pb.Error:
    return pb.Error(code=exc.grpc_code, message=exc.message, key=exc.key or "")


# --- the service --------------------------------------------------------------------------


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, service: InferenceService, streams: StreamRegistry) -> None:
        self.service = service
        self.streams = streams

    async def _infer(
        self,
        request: pb.InferRequest,
        remaining: float | None,
        count: RequestCount,
        connection: Any = None,
    ) -> InferResponse:
        count.model = request.model or self.service.repository.default
        async with refusal_delay():
            typed = infer_request(self.service, request, remaining)
        return await self.service.infer(
            typed, model=request.model or None, timeout_s=remaining, connection=connection
        )

    @unary_handler
    async def Infer(
        self, request: pb.InferRequest, context: grpc.aio.ServicerContext
    ) -> pb.InferResponse:
        with self.service.count("grpc") as count:
            peer = ("grpc", context.peer())
            result = await self._infer(request, remaining_s(context), count, peer)
            return response_message(request.id, result)

    async def StreamInfer(
        self, request_iterator: AsyncIterator[pb.InferRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamInferResponse]:
        previous: list[float | None] = [None]

        async def handle(request: pb.InferRequest) -> tuple[str, InferResponse | ServerError]:
            with self.service.count("grpc_stream") as count:
                if isinstance(request, Undecodable):
                    error = InvalidRequest(request.message)
                    count.refused(error)
                    return "", error
                try:
                    return request.id, await self._infer(request, remaining_s(context), count)
                except ServerError as exc:
                    count.refused(exc)
                    return request.id, exc

        async for request_id, result in ordered_stream(
            request_iterator, _safe(handle), self.streams, context
        ):
            if isinstance(result, ServerError):
                yield pb.StreamInferResponse(id=request_id, error=error_message(result))
                continue
            message = response_message(request_id, result, previous[0])
            previous[0] = result.timings.total_ms
            yield pb.StreamInferResponse(id=request_id, response=message)

    @unary_handler
    async def GetMetadata(
        self, request: pb.GetMetadataRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelMetadata:
        return metadata_message(self.service, request.model or None)


def _safe(handle: Any) -> Any:
    """``handle``, with an unexpected exception answered as an in-band INTERNAL error."""

    async def wrapped(request: pb.InferRequest) -> tuple[str, InferResponse | ServerError]:
        try:
            return await handle(request)
        except Exception:
            log.exception("unexpected error on a StreamInfer request")
            return request.id, ServerError("internal error")

    return wrapped
