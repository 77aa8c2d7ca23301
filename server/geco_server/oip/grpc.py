"""``inference.GRPCInferenceService``: the Open Inference Protocol on gRPC, for
``tritonclient.grpc``, KServe clients and ``perf_analyzer``.

How a GeCO model maps onto the protocol (inputs, outputs, parameters, batches) is in
``oip_codec``. Outputs always go back in ``raw_output_contents`` (``tritonclient``'s
``as_numpy`` reads nothing else for numbers); inputs may come raw or as typed contents.
``ModelInfer`` and ``ModelStreamInfer`` record metrics under transport ``oip_grpc``.
A message is bounded by the gRPC receive limit (what the largest model can take,
``codec/limits.py``); its counts of inputs, parameters and outputs, and each typed input's
element count, are checked before anything is decoded, and a large one decodes off the loop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator, Mapping
from typing import Any

import grpc

from geco_client.proto.inference import grpc_inference_pb2 as pb
from geco_client.proto.inference import grpc_inference_pb2_grpc as pb_grpc
from geco_server.codec import tensors
from geco_server.codec.limits import DecodeLimits, check_count, refusal_delay
from geco_server.grpc.common import remaining_s, unary_handler
from geco_server.grpc.interceptors import Undecodable
from geco_server.grpc.streams import StreamRegistry, ordered_stream
from geco_server.oip import codec as oip
from geco_server.oip import metadata as oip_metadata
from geco_server.oip.dispatch import earliest, infer_rows, resolve_model, row_requests
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.dataplane import InferResponse
from geco_server.runtime.errors import InvalidRequest, ServerError
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["GRPCInferenceService"].full_name
TRANSPORT = "oip_grpc"  # ModelInfer and each ModelStreamInfer message alike
#: Which typed-contents field carries each datatype (FP16 and BF16 only travel raw).
TYPED_FIELD = {
    "BOOL": "bool_contents",
    "INT8": "int_contents",
    "INT16": "int_contents",
    "INT32": "int_contents",
    "INT64": "int64_contents",
    "UINT8": "uint_contents",
    "UINT16": "uint_contents",
    "UINT32": "uint_contents",
    "UINT64": "uint64_contents",
    "FP32": "fp32_contents",
    "FP64": "fp64_contents",
    "BYTES": "bytes_contents",
}


def parameter_value(name: str, param: pb.InferParameter) -> Any:
    choice = param.WhichOneof("parameter_choice")
    if choice is None:
        raise InvalidRequest(f"parameter {name!r} has no value", name)
    return getattr(param, choice)


def set_parameter(target: Any, key: str, value: Any) -> None:
    if isinstance(value, bool):
        target[key].bool_param = value
    elif isinstance(value, int):
        target[key].int64_param = value
    elif isinstance(value, float):
        target[key].double_param = value
    else:
        target[key].string_param = str(value)


def decode_input(tensor: pb.ModelInferRequest.InferInputTensor, shape: tuple[int, ...]) -> Any:
    field = TYPED_FIELD.get(tensor.datatype)
    if field is None:
        raise InvalidRequest(
            f"input {tensor.name!r}: {tensor.datatype} data must be sent in raw_input_contents",
            tensor.name,
        )
    values = getattr(tensor.contents, field)
    count = math.prod(shape)  # the shape is checked against the model's: this is bounded
    if len(values) != count:  # before a Python list of them is built
        raise tensors.Refusal.ELEMENT_COUNT.error(
            tensor.name, got=len(values), shape=list(shape), expected=count
        )
    return oip.decode_list(tensor.name, tensor.datatype, shape, values)


def check_counts(request: pb.ModelInferRequest, limits: DecodeLimits) -> None:
    """Refuse more inputs, raw contents, parameters or outputs than the model can take, before
    any tensor is looked at (protobuf has parsed the message; nothing is decoded yet)."""
    what, model = "the inference request", limits.model
    check_count(what, "inputs", len(request.inputs), limits.inputs, model)
    check_count(what, "raw_input_contents", len(request.raw_input_contents), limits.inputs, model)
    check_count(what, "parameters", len(request.parameters), limits.oip_max_parameters, model)
    check_count(what, "outputs", len(request.outputs), limits.oip_max_outputs, model)


def decode_request(
    service: InferenceService,
    request: pb.ModelInferRequest,
    model: str,
    limits: DecodeLimits | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any], float | None]:
    """(observation rows, GeCO parameters, the ``timeout`` parameter in seconds)."""
    _, policy = service.model(model)
    if limits is not None:
        check_counts(request, limits)
    features = {f.key: f for f in policy.cfg.observation.features}
    raw = request.raw_input_contents
    if raw and len(raw) != len(request.inputs):
        raise InvalidRequest(
            f"{len(raw)} raw_input_contents for {len(request.inputs)} inputs; send one per input"
        )
    sizes: dict[str, int | None] = {}
    arrays: dict[str, Any] = {}
    for i, tensor in enumerate(request.inputs):
        header = oip.InputHeader(
            tensor.name, tensor.datatype, oip.check_shape(tensor.name, tensor.shape)
        )
        if header.name in sizes:
            raise InvalidRequest(f"input {header.name!r} is given twice", header.name)
        sizes[header.name] = oip.check_input(header, features, model)
        if raw:
            arrays[header.name] = oip.decode_raw(header.name, header.datatype, header.shape, raw[i])
        else:
            arrays[header.name] = decode_input(tensor, header.shape)
    rows = oip.split_rows(arrays, sizes, oip.batch_size(sizes, service.settings.max_batch_size))
    params = {k: parameter_value(k, v) for k, v in request.parameters.items()}
    geco, timeout_s = oip.parameter_payload(params)
    return rows, geco, timeout_s


def response_message(
    model: str,
    version: str,
    request_id: str,
    responses: list[InferResponse],
    names: list[str],
) -> pb.ModelInferResponse:
    arrays = oip.output_arrays(responses)
    message = pb.ModelInferResponse(model_name=model, model_version=version, id=request_id)
    for key, value in oip.response_parameters(responses).items():
        set_parameter(message.parameters, key, value)
    for name in names:
        array = arrays[name]
        message.outputs.add(name=name, datatype=oip.output_datatype(name), shape=array.shape)
        message.raw_output_contents.append(array.tobytes())
    return message


def model_config_message(config: Mapping[str, Any]) -> pb.ModelConfig:
    def tensor(entry: Mapping[str, Any], kind: Any) -> Any:
        out = kind(name=entry["name"], data_type=pb.DataType.Value(entry["data_type"]))
        out.dims.extend(entry["dims"])
        if "reshape" in entry:
            out.reshape.shape.extend(entry["reshape"]["shape"])
            if not entry["reshape"]["shape"]:
                out.reshape.SetInParent()
        return out

    return pb.ModelConfig(
        name=config["name"],
        platform=config["platform"],
        backend=config["backend"],
        max_batch_size=config["max_batch_size"],
        input=[tensor(e, pb.ModelInput) for e in config["input"]],
        output=[tensor(e, pb.ModelOutput) for e in config["output"]],
        dynamic_batching=pb.ModelDynamicBatching(
            max_queue_delay_microseconds=config["dynamic_batching"]["max_queue_delay_microseconds"]
        ),
    )


class InferenceServicer(pb_grpc.GRPCInferenceServiceServicer):
    def __init__(self, service: InferenceService, streams: StreamRegistry) -> None:
        self.service = service
        self.streams = streams
        self.limits = service.codec.limits  # once, at start
        self.decoder = service.codec.decoder

    async def _infer(
        self,
        request: pb.ModelInferRequest,
        remaining: float | None,
        count: RequestCount,
        peer: str = "",
    ) -> pb.ModelInferResponse:
        service = self.service
        name, policy = resolve_model(service, request.model_name, request.model_version)
        count.model = name
        limits = self.limits.of(name)
        async with refusal_delay():
            check_counts(request, limits)
            rows, params, timeout_s = await self.decoder.run(
                request.ByteSize(), ("grpc", peer), decode_request, service, request, name, limits
            )
        names = oip.requested_outputs(
            [o.name for o in request.outputs], params.get("return_trace") is True
        )
        requests = row_requests(rows, params, service.settings.max_steps_limit)
        results = await infer_rows(service, name, requests, earliest(timeout_s, remaining))
        return response_message(name, str(policy.cfg.version), request.id, results, names)

    @unary_handler
    async def ServerLive(
        self, request: pb.ServerLiveRequest, context: grpc.aio.ServicerContext
    ) -> pb.ServerLiveResponse:
        return pb.ServerLiveResponse(live=True)

    @unary_handler
    async def ServerReady(
        self, request: pb.ServerReadyRequest, context: grpc.aio.ServicerContext
    ) -> pb.ServerReadyResponse:
        return pb.ServerReadyResponse(ready=self.service.ready and not self.service.lame_duck)

    @unary_handler
    async def ModelReady(
        self, request: pb.ModelReadyRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelReadyResponse:
        name, _ = resolve_model(self.service, request.name, request.version)
        ready = self.service.ready and not self.service.lame_duck
        return pb.ModelReadyResponse(ready=ready and name in self.service.schedulers)

    @unary_handler
    async def ServerMetadata(
        self, request: pb.ServerMetadataRequest, context: grpc.aio.ServicerContext
    ) -> pb.ServerMetadataResponse:
        return pb.ServerMetadataResponse(**oip_metadata.server_metadata())

    @unary_handler
    async def ModelMetadata(
        self, request: pb.ModelMetadataRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelMetadataResponse:
        name, policy = resolve_model(self.service, request.name, request.version)
        meta = oip_metadata.model_metadata(name, policy)
        tensor = pb.ModelMetadataResponse.TensorMetadata
        return pb.ModelMetadataResponse(
            name=meta["name"],
            versions=meta["versions"],
            platform=meta["platform"],
            inputs=[tensor(**t) for t in meta["inputs"]],
            outputs=[tensor(**t) for t in meta["outputs"]],
            properties=meta["properties"],
        )

    @unary_handler
    async def ModelConfig(
        self, request: pb.ModelConfigRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelConfigResponse:
        name, policy = resolve_model(self.service, request.name, request.version)
        config = oip_metadata.model_config(name, policy, self.service)
        return pb.ModelConfigResponse(config=model_config_message(config))

    @unary_handler
    async def ModelInfer(
        self, request: pb.ModelInferRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelInferResponse:
        with self.service.count(TRANSPORT) as count:
            return await self._infer(request, remaining_s(context), count, context.peer())

    async def ModelStreamInfer(
        self,
        request_iterator: AsyncIterator[pb.ModelInferRequest],
        context: grpc.aio.ServicerContext,
    ) -> AsyncIterator[pb.ModelStreamInferResponse]:
        async def handle(request: pb.ModelInferRequest) -> pb.ModelStreamInferResponse:
            with self.service.count(TRANSPORT) as count:
                if isinstance(request, Undecodable):
                    error: ServerError = InvalidRequest(request.message)
                    count.refused(error)
                    return pb.ModelStreamInferResponse(error_message=error.text())
                try:
                    response = await self._infer(
                        request, remaining_s(context), count, context.peer()
                    )
                except ServerError as exc:
                    error = exc
                except Exception:
                    log.exception("unexpected error on a ModelStreamInfer request")
                    error = ServerError("internal error")
                else:
                    return pb.ModelStreamInferResponse(infer_response=response)
                count.refused(error)
                return pb.ModelStreamInferResponse(
                    error_message=error.text(), infer_response=pb.ModelInferResponse(id=request.id)
                )

        async for answer in ordered_stream(request_iterator, handle, self.streams, context):
            yield answer
