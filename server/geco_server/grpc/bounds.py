"""Count a request message's fields on the wire before protobuf parses it.

protobuf parses a whole message in one C call holding the GIL, before any of our code runs: a
message within the receive limit (``codec/limits.py``) but made of 40 000 tiny map entries or
140 000 empty inputs costs ~15 ms of the event loop each to parse, and is refused only after.
:class:`WireBoundsInterceptor` reads the serialized message first, field by field (tags and
lengths only: a length-delimited field is skipped, never copied), against a :class:`Shape`
per request type whose bounds are the served models' (the most observation tensors, inputs,
parameters, outputs and typed elements any of them can take): a message past a bound is
refused INVALID_ARGUMENT naming it, having cost a scan of the fields up to the bound.

Messages of at most :data:`SCAN_FROM_BYTES` bytes are not scanned: parsing them is cheap
whatever they hold. Anything the scan does not understand (a truncated or malformed message)
it leaves to protobuf, which refuses it (``interceptors.StrictDecodingInterceptor``).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import grpc

from geco_server.codec.limits import REFUSAL_DELAY_S, Limit, ServedLimits
from geco_server.codec.tensors import MAX_DIMS
from geco_server.grpc.common import abort
from geco_server.grpc.interceptors import Undecodable, WrappedHandlers
from geco_server.runtime.errors import ServerError

#: Messages up to this size are parsed without a scan (their parse takes well under 1 ms).
SCAN_FROM_BYTES = 16 * 1024
#: Occurrences of a singular field (a repeated one "last wins" in protobuf) or of a field the
#: schema does not know, per message.
SINGULAR = 4
UNKNOWN = 8


@dataclass(frozen=True)
class Shape:
    """What one message type may hold: per field number, its name, the most occurrences, and
    the shape of the message it holds (None: a scalar, string or bytes, skipped)."""

    name: str
    fields: Mapping[int, tuple[str, int, Shape | None]] = field(default_factory=dict)
    #: Stop at the first field that is not length-delimited (an unpacked repeated scalar):
    #: protobuf parses those without building objects, and scanning them here would not be.
    lengths_only: bool = False


class _Malformed(Exception):
    """The bytes are not a well-formed message: protobuf will say so."""


def _varint(data: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while pos < end:
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            break
    raise _Malformed


def _scan(data: memoryview, pos: int, end: int, shape: Shape, what: str, model: str) -> None:
    counts: dict[int, int] = {}
    unknown = 0
    while pos < end:
        tag, pos = _varint(data, pos, end)
        number, wire = tag >> 3, tag & 7
        if wire == 2:
            length, pos = _varint(data, pos, end)
            start, pos = pos, pos + length
            if pos > end:
                raise _Malformed
        elif shape.lengths_only:
            return
        elif wire == 0:
            _, pos = _varint(data, pos, end)
        elif wire in (1, 5):
            pos += 8 if wire == 1 else 4
        else:  # groups (3, 4) and invalid wire types: not proto3
            raise _Malformed
        spec = shape.fields.get(number)
        if spec is None:
            unknown += 1
            if unknown > UNKNOWN:
                raise Limit.COUNT.error(
                    f"{what}: {shape.name}", unknown, UNKNOWN, None, things="unknown fields"
                )
            continue
        name, bound, inner = spec
        counts[number] = count = counts.get(number, 0) + 1
        if count > bound:
            raise Limit.COUNT.error(what, count, bound, model or None, things=name)
        if inner is not None and wire == 2:
            _scan(data, start, pos, inner, what, model)
    if pos != end:
        raise _Malformed


def check_message(data: bytes, shape: Shape, what: str = "the request", model: str = "") -> None:
    """Refuse ``data`` (a serialized ``shape`` message) past one of its bounds; a malformed
    message passes (protobuf refuses it)."""
    if len(data) <= SCAN_FROM_BYTES:
        return
    view = memoryview(data)
    try:
        _scan(view, 0, len(view), shape, what, model)
    except _Malformed:
        return


def request_shapes(limits: ServedLimits) -> dict[str, Shape]:
    """The request message shapes of the inference methods, bounded by every served model."""
    models = list(limits.models.values())
    features = max(m.features for m in models)
    inputs = max(m.inputs for m in models)
    parameters = max(m.oip_max_parameters for m in models)
    outputs = max(m.oip_max_outputs for m in models)
    rows = max(m.rows for m in models) + SINGULAR
    dims = MAX_DIMS + 8  # unpacked dims count one each (packed: one field)

    tensor = Shape("Tensor", {1: ("dtype", SINGULAR, None), 2: ("dims", dims, None),
                              3: ("data", SINGULAR, None)})  # fmt: skip
    entry = Shape("an observation entry", {1: ("keys", SINGULAR, None),
                                           2: ("tensors", SINGULAR, tensor)})  # fmt: skip
    image_entry = Shape("an encoded image entry", {1: ("keys", SINGULAR, None),
                                                   2: ("images", SINGULAR, None)})  # fmt: skip
    geco_parameters = Shape(
        "InferParameters",
        {n: (f"field {n}", SINGULAR, tensor if n == 6 else None) for n in range(1, 8)},
    )
    infer = Shape(
        "InferRequest",
        {
            1: ("ids", SINGULAR, None),
            2: ("model names", SINGULAR, None),
            3: ("observation tensors", features, entry),
            4: ("prompts", SINGULAR, None),
            5: ("parameter messages", SINGULAR, geco_parameters),
            6: ("encoded images", features, image_entry),
        },
    )
    parameter = Shape("InferParameter", {n: (f"field {n}", SINGULAR, None) for n in range(1, 6)})
    parameter_entry = Shape("a parameter entry", {1: ("keys", SINGULAR, None),
                                                  2: ("values", SINGULAR, parameter)})  # fmt: skip
    # A numeric field arrives packed (one length-delimited field; unpacked elements end the
    # scan), BYTES elements one field each: a prompt or an encoded image, one a row per input.
    contents = Shape(
        "InferTensorContents",
        {
            **{n: ("packed runs", SINGULAR * 2, None) for n in range(1, 8)},
            8: ("BYTES elements", rows, None),
        },
        lengths_only=True,
    )
    tensor_input = Shape(
        "InferInputTensor",
        {
            1: ("names", SINGULAR, None),
            2: ("datatypes", SINGULAR, None),
            3: ("dims", dims, None),
            4: ("parameters", parameters, parameter_entry),
            5: ("contents", SINGULAR, contents),
        },
    )
    output = Shape(
        "InferRequestedOutputTensor",
        {1: ("names", SINGULAR, None), 2: ("parameters", parameters, parameter_entry)},
    )
    model_infer = Shape(
        "ModelInferRequest",
        {
            1: ("model names", SINGULAR, None),
            2: ("model versions", SINGULAR, None),
            3: ("ids", SINGULAR, None),
            4: ("parameters", parameters, parameter_entry),
            5: ("inputs", inputs, tensor_input),
            6: ("outputs", outputs, output),
            7: ("raw_input_contents", inputs, None),
        },
    )
    return {
        "/geco.v1.PolicyService/Infer": infer,
        "/geco.v1.PolicyService/StreamInfer": infer,
        "/inference.GRPCInferenceService/ModelInfer": model_infer,
        "/inference.GRPCInferenceService/ModelStreamInfer": model_infer,
    }


class WireBoundsInterceptor(grpc.aio.ServerInterceptor):
    """Scan each inference request's bytes (:func:`check_message`) before it is parsed.

    Placed outside ``StrictDecodingInterceptor``: a unary call's bytes reach its behaviour
    unparsed, and are refused here with INVALID_ARGUMENT; on a stream, a refused message
    becomes an ``Undecodable`` answered in-band like any other bad request.
    """

    def __init__(self, shapes: Mapping[str, Shape]) -> None:
        self.shapes = dict(shapes)
        self._bounded = WrappedHandlers(self._wrap)

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        shape = self.shapes.get(handler_call_details.method)
        if handler is None or shape is None:
            return handler
        return self._bounded(handler, handler_call_details.method)

    def _wrap(self, handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
        shape = self.shapes[method]
        deserialize = handler.request_deserializer
        if handler.request_streaming:
            behavior = handler.stream_stream or handler.stream_unary

            def bounded(data: bytes) -> Any:
                try:
                    check_message(data, shape)
                except ServerError as exc:
                    return Undecodable(exc.message)
                return deserialize(data) if deserialize is not None else data

            make = (
                grpc.stream_stream_rpc_method_handler
                if handler.response_streaming
                else grpc.stream_unary_rpc_method_handler
            )
            return make(
                behavior,
                request_deserializer=bounded,
                response_serializer=handler.response_serializer,
            )
        if handler.response_streaming or deserialize is not None:
            return handler  # a unary call whose bytes are parsed before any behaviour runs
        unary = handler.unary_unary

        async def checked(data: bytes, context: grpc.aio.ServicerContext) -> Any:
            try:
                check_message(data, shape)
            except ServerError as exc:
                await asyncio.sleep(REFUSAL_DELAY_S)  # as every limit refusal (limits.py)
                await abort(context, exc)
            return await unary(data, context)

        return grpc.unary_unary_rpc_method_handler(
            checked, request_deserializer=None, response_serializer=handler.response_serializer
        )
