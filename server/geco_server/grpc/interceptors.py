"""The gRPC server's interceptors: API keys, the call cap, and strict protobuf decoding.

Refusals of inference calls (``INFERENCE_METHODS``) are counted in ``geco_requests_total``
like every other transport's (``runtime/accounting.py``).
"""

from __future__ import annotations

import inspect
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

import grpc

from geco_server.grpc.common import abort
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.errors import Overloaded, ServerError, Unauthenticated
from geco_server.runtime.service import InferenceService


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for any method outside ``open_methods`` without a valid API key.

    The key travels as ``authorization`` metadata, ``Api-Key <key>`` or ``Bearer <key>`` (the
    HTTP header's forms). Health, reflection and the liveness/readiness probes stay open, as
    ``/healthz`` and ``/readyz`` are over HTTP, so orchestrators need no key.
    """

    def __init__(self, service: InferenceService, open_methods: Iterable[str]) -> None:
        self.service = service
        self.open_methods = frozenset(open_methods)

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        method = handler_call_details.method
        if handler is None or not self.service.api_keys or self._open(method):
            return handler
        header = None
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                header = value if isinstance(value, str) else value.decode("latin-1")
        try:
            self.service.check_key(header)
        except Unauthenticated as exc:
            return _denying(handler, exc, self._count(method))
        return handler

    def _count(self, method: str) -> RequestCount | None:
        """The count of a refused call, for the inference methods (the others are not requests)."""
        transport = INFERENCE_METHODS.get(method.rpartition("/")[2])
        return None if transport is None else self.service.count(transport)

    def _open(self, method: str) -> bool:
        return any(
            method == m or (m.endswith("/") and method.startswith(m)) for m in self.open_methods
        )


#: The inference methods of both services, by name, and the transport label they count under.
INFERENCE_METHODS = {
    "Infer": "grpc",
    "StreamInfer": "grpc_stream",
    "ModelInfer": "oip_grpc",
    "ModelStreamInfer": "oip_grpc",
}


class CallLimitInterceptor(grpc.aio.ServerInterceptor):
    """RESOURCE_EXHAUSTED at once for a call beyond ``limit`` in flight (streams count as one).

    gRPC's own ``maximum_concurrent_rpcs`` refuses such calls inside the C core, where they
    cannot be counted; this does the same where ``geco_requests_total`` sees them.
    """

    def __init__(self, service: InferenceService, limit: int) -> None:
        self.service = service
        self.limit = limit
        self.in_flight = 0
        self._tracking = WrappedHandlers(self._track)

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        if handler is None:
            return handler
        if self.in_flight >= self.limit:
            transport = INFERENCE_METHODS.get(handler_call_details.method.rpartition("/")[2])
            count = None if transport is None else self.service.count(transport)
            error = Overloaded(f"{self.in_flight} gRPC calls are in flight, the most served")
            return _denying(handler, error, count)
        return self._tracking(handler)

    def _track(self, handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
        limiter = self

        if handler.response_streaming:
            behavior = handler.stream_stream or handler.unary_stream

            async def streaming(request: Any, context: grpc.aio.ServicerContext) -> Any:
                limiter.in_flight += 1
                try:
                    answers = behavior(request, context)
                    if inspect.isawaitable(answers):  # a refusal (``_denying``): no answers
                        await answers
                        return
                    async for answer in answers:
                        yield answer
                finally:
                    limiter.in_flight -= 1

            wrapped: Any = streaming
        else:
            behavior = handler.unary_unary or handler.stream_unary

            async def unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
                limiter.in_flight += 1
                try:
                    return await behavior(request, context)
                finally:
                    limiter.in_flight -= 1

            wrapped = unary
        return _handler_like(handler, wrapped)


class WrappedHandlers:
    """Each method handler wrapped once, by ``wrap``, and the wrapper reused on every call.

    gRPC hands an interceptor the same registered handler for every call of a method, so a
    wrapper built per call would only add objects (a closure and a handler each) to the
    per-call path. Keyed by the handler itself (a tuple of its behaviour and (de)serializers)
    and ``extra`` (what else the wrapper depends on); bounded by the methods served.
    """

    def __init__(self, wrap: Callable[..., grpc.RpcMethodHandler]) -> None:
        self.wrap = wrap
        self.made: dict[Any, grpc.RpcMethodHandler] = {}

    def __call__(self, handler: grpc.RpcMethodHandler, *extra: Any) -> grpc.RpcMethodHandler:
        key = (handler, *extra)
        made = self.made.get(key)
        if made is None:
            made = self.made[key] = self.wrap(handler, *extra)
        return made


def _handler_like(handler: grpc.RpcMethodHandler, behavior: Any) -> grpc.RpcMethodHandler:
    """A handler of ``handler``'s kind and (de)serializers that runs ``behavior``."""
    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    make = kinds[(bool(handler.request_streaming), bool(handler.response_streaming))]
    return make(
        behavior,
        request_deserializer=handler.request_deserializer,
        response_serializer=handler.response_serializer,
    )


def _denying(
    handler: grpc.RpcMethodHandler, error: ServerError, count: RequestCount | None
) -> grpc.RpcMethodHandler:
    """A handler answering ``error`` (counted in ``count`` when it is an inference call)."""

    async def deny(request: Any, context: grpc.aio.ServicerContext) -> None:
        if count is not None:
            with count:
                count.refused(error)
        await abort(context, error)

    return _handler_like(handler, deny)


# --- undecodable messages -----------------------------------------------------------------


class Undecodable:
    """What a stream hands its handler for a message that is not valid protobuf."""

    def __init__(self, message: str) -> None:
        self.message = message


class StrictDecodingInterceptor(grpc.aio.ServerInterceptor):
    """INVALID_ARGUMENT, not gRPC's UNKNOWN, for a request that is not valid protobuf.

    A unary call's bytes are parsed here, and a parse error ends the call INVALID_ARGUMENT; on
    a stream each undecodable message reaches the handler as an ``Undecodable``, to be
    answered in-band like any other bad request. Only the methods under ``prefixes``.
    """

    def __init__(self, prefixes: Iterable[str]) -> None:
        self.prefixes = tuple(prefixes)
        self._strict = WrappedHandlers(self._wrap)

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        if handler is None or not handler_call_details.method.startswith(self.prefixes):
            return handler
        return self._strict(handler)

    @staticmethod
    def _wrap(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
        deserialize = handler.request_deserializer
        if deserialize is None:
            return handler
        if handler.request_streaming:

            def lenient(data: bytes) -> Any:
                try:
                    return deserialize(data)
                except Exception as exc:
                    return Undecodable(f"the message is not valid protobuf: {exc}")

            make = (
                grpc.stream_stream_rpc_method_handler
                if handler.response_streaming
                else grpc.stream_unary_rpc_method_handler
            )
            behavior = handler.stream_stream or handler.stream_unary
            return make(
                behavior,
                request_deserializer=lenient,
                response_serializer=handler.response_serializer,
            )
        if handler.response_streaming:
            return handler  # no unary-stream methods in these services
        behavior = handler.unary_unary

        async def strict(data: bytes, context: grpc.aio.ServicerContext) -> Any:
            try:
                request = deserialize(data)
            except Exception as exc:
                await context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"the request is not valid protobuf: {exc}",
                )
            return await behavior(request, context)

        return grpc.unary_unary_rpc_method_handler(
            strict, request_deserializer=None, response_serializer=handler.response_serializer
        )
