"""The OpenTelemetry SDK side of ``tracing.py``: imported only when traces are on.

What a span holds and where it comes from is described in ``tracing.py``. Here: the
provider built from the ``OTEL_*`` variables, the incoming context readers (an ASGI front
for HTTP and WebSocket, a gRPC interceptor), and the two wrappers installed on the service
(``count``: a call's span, ``infer``: its result and timings).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping
from contextvars import ContextVar
from importlib import metadata
from types import TracebackType
from typing import Any

import grpc
from opentelemetry import propagate, trace
from opentelemetry.context import Context
from opentelemetry.sdk.resources import Resource
from opentelemetry.sdk.trace import SpanProcessor, TracerProvider
from opentelemetry.sdk.trace.export import BatchSpanProcessor, ConsoleSpanExporter, SpanExporter
from opentelemetry.trace import SpanKind, Status, StatusCode
from starlette.types import ASGIApp, Receive, Scope, Send

from geco_server.grpc.interceptors import WrappedHandlers
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.dataplane import InferResponse
from geco_server.runtime.errors import ServerError
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings

#: The caller's context for the calls of this task: an HTTP request's, a gRPC call's, or the
#: span of the WebSocket session the frames arrive on.
_parent: ContextVar[Context | None] = ContextVar("geco_trace_parent", default=None)
#: The call being counted (and traced) in this task, which ``service.infer`` reports to.
_call: ContextVar[TracedCount | None] = ContextVar("geco_traced_call", default=None)
#: The W3C headers (HTTP) and metadata keys (gRPC) read; both lower case on the wire.
_TRACE_KEYS = ("traceparent", "tracestate")
_TRACE_HEADERS = tuple(k.encode() for k in _TRACE_KEYS)


def _exporter(name: str, environ: Mapping[str, str]) -> SpanExporter:
    if name == "console":
        return ConsoleSpanExporter()
    if name != "otlp":
        raise ValueError(f"OTEL_TRACES_EXPORTER: {name!r} is not served (otlp, console or none)")
    protocol = (
        environ.get("OTEL_EXPORTER_OTLP_TRACES_PROTOCOL")
        or environ.get("OTEL_EXPORTER_OTLP_PROTOCOL")
        or "http/protobuf"
    ).strip()
    try:
        if protocol == "http/protobuf":
            from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
        elif protocol == "grpc":
            from opentelemetry.exporter.otlp.proto.grpc.trace_exporter import (  # type: ignore[assignment]
                OTLPSpanExporter,
            )
        else:
            raise ValueError(
                f"OTEL_EXPORTER_OTLP_PROTOCOL: {protocol!r} is not served (http/protobuf or grpc)"
            )
    except ImportError as exc:
        raise ValueError(
            f"OTLP traces over {protocol} need the tracing extra "
            f"(pip install 'geco-serve[tracing]'): {exc}"
        ) from None
    return OTLPSpanExporter()


def _version() -> str:
    try:
        return metadata.version("geco-serve")
    except metadata.PackageNotFoundError:
        return "unknown"


class Tracing:
    """The server's tracer, its provider and the hooks that feed it."""

    def __init__(self, provider: TracerProvider, settings: ServerSettings) -> None:
        self.provider = provider
        self.tracer = provider.get_tracer("geco_server", _version())
        self.batching = {"geco.batching": settings.batching,
                         "geco.max_batch_size": settings.max_batch_size}  # fmt: skip

    @classmethod
    def from_environment(cls, environ: Mapping[str, str], settings: ServerSettings) -> Tracing:
        names = [n.strip().lower() for n in environ.get("OTEL_TRACES_EXPORTER", "otlp").split(",")]
        exporters = [_exporter(n, environ) for n in names if n and n != "none"]
        resource = Resource.create(
            {"service.name": environ.get("OTEL_SERVICE_NAME") or "geco-serve",
             "service.version": _version()}
        )  # fmt: skip
        provider = TracerProvider(resource=resource)  # the sampler: OTEL_TRACES_SAMPLER[_ARG]
        for exporter in exporters:
            processor: SpanProcessor = BatchSpanProcessor(exporter)
            provider.add_span_processor(processor)
        return cls(provider, settings)

    # --- hooks --------------------------------------------------------------------------

    def instrument(self, service: InferenceService) -> None:
        """Every call ``service`` counts gets a span; every result it computes, its timings."""
        count, infer = service.count, service.infer

        def traced_count(transport: str) -> Any:
            return TracedCount(count(transport), self)

        async def traced_infer(*args: Any, **kwargs: Any) -> InferResponse:
            call = _call.get()
            if call is None:
                return await infer(*args, **kwargs)
            call.infer_ns = call.infer_ns or time.time_ns()
            result = await infer(*args, **kwargs)
            call.results.append(result)
            call.done_ns = time.time_ns()
            return result

        service.count = traced_count  # type: ignore[method-assign]
        service.infer = traced_infer  # type: ignore[method-assign]

    def asgi(self, app: ASGIApp) -> ASGIApp:
        return TraceContext(app, self)

    def grpc_interceptor(self) -> grpc.aio.ServerInterceptor:
        return TraceContextInterceptor()

    def shutdown(self) -> None:
        """Export what is left (bounded by the processors' own timeouts)."""
        self.provider.shutdown()

    # --- spans --------------------------------------------------------------------------

    def record(self, call: TracedCount, outcome: str, end_ns: int) -> None:
        started = call.started_ns or end_ns
        attributes: dict[str, Any] = {
            "geco.transport": call.transport,
            "geco.outcome": outcome,
            "geco.model": call.model,
        }
        results = call.results
        if len(results) == 1:
            attributes.update(_result_attributes(results[0]))
        elif results:
            attributes["geco.items"] = len(results)
            attributes["geco.nfe"] = sum(r.nfe for r in results)
            attributes["geco.ood_items"] = sum(r.ood for r in results)
        name = "score" if call.transport == "http_score" else "infer"
        span = self.tracer.start_span(
            name, context=call.parent, kind=SpanKind.SERVER, attributes=attributes,
            start_time=started,
        )  # fmt: skip
        if outcome == "error":
            span.set_status(Status(StatusCode.ERROR))
        if len(results) == 1 and call.done_ns is not None and span.is_recording():
            self._children(span, results[0], started, call.done_ns, end_ns)
        span.end(end_time=end_ns)

    def _children(
        self, span: trace.Span, result: InferResponse, started: int, done: int, end: int
    ) -> None:
        """decode, queue wait, compute and encode, placed back from when the result came."""
        inside = trace.set_span_in_context(span)
        compute_at = max(started, done - int(result.timings.compute_ms * 1e6))
        queued_at = max(started, compute_at - int(result.timings.queue_ms * 1e6))
        compute: dict[str, Any] = {"geco.nfe": result.nfe, **self.batching}
        compute["geco.step_rows"] = result.timings.step_rows
        for name, begin, finish, attributes in (
            ("decode", started, queued_at, {}),
            ("queue wait", queued_at, compute_at, {}),
            ("compute", compute_at, done, compute),
            ("encode", done, max(done, end), {}),
        ):
            child = self.tracer.start_span(
                name, context=inside, attributes=attributes, start_time=begin
            )
            child.end(end_time=finish)


def _result_attributes(result: InferResponse) -> dict[str, Any]:
    return {
        "geco.version": result.version,
        "geco.nfe": result.nfe,
        "geco.ood_score": result.ood_score,
        "geco.ood": result.ood,
        "geco.warm_started": result.warm_started,
        "geco.converged": result.converged,
        "geco.queue_ms": result.timings.queue_ms,
        "geco.compute_ms": result.timings.compute_ms,
    }


def _outcome(error: BaseException | None, in_band: str | None) -> str:
    """The outcome ``RequestCount`` counts, by the same rules (``runtime/accounting.py``)."""
    if isinstance(error, ServerError):
        return error.outcome
    if isinstance(error, asyncio.CancelledError | GeneratorExit):
        return "cancelled"
    if error is not None:
        return "error"
    return in_band or "ok"


class TracedCount:
    """A ``RequestCount`` that also makes the call's span when it closes."""

    def __init__(self, inner: RequestCount, tracing: Tracing) -> None:
        self.inner = inner
        self.tracing = tracing
        self.started_ns: int | None = None
        self.parent: Context | None = None
        self.infer_ns: int | None = None
        self.done_ns: int | None = None
        self.results: list[InferResponse] = []
        self._in_band: str | None = None
        self._detached = False
        self._token: Any = None

    @property
    def transport(self) -> str:
        return self.inner.transport

    @property
    def model(self) -> str:
        return self.inner.model

    @model.setter
    def model(self, name: str | None) -> None:
        self.inner.model = name

    def refused(self, error: ServerError) -> None:
        self.inner.refused(error)
        self._in_band = error.outcome

    def detach(self) -> TracedCount:
        """As ``RequestCount.detach``: the returned count ends the same span."""
        self._detached = True
        other = TracedCount(self.inner.detach(), self.tracing)
        other.started_ns, other.parent = self.started_ns, self.parent
        return other

    def __enter__(self) -> TracedCount:
        if self.started_ns is None:
            self.started_ns = time.time_ns()
            self.parent = _parent.get()
        self._token = _call.set(self)
        self.inner.__enter__()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        end = time.time_ns()
        self.inner.__exit__(kind, error, traceback)
        with contextlib.suppress(ValueError):  # a generator closed in another context
            _call.reset(self._token)
        if error is None and self._detached:
            return
        self.tracing.record(self, _outcome(error, self._in_band), end)


# --- the incoming context -----------------------------------------------------------------


class TraceContext:
    """ASGI front: an HTTP request's ``traceparent`` parents its call; a WebSocket handshake's
    parents the session's span, which parents each frame's call."""

    def __init__(self, app: ASGIApp, tracing: Tracing) -> None:
        self.app = app
        self.tracing = tracing

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        carrier = {k.decode(): v.decode("latin-1") for k, v in scope["headers"]
                   if k in _TRACE_HEADERS}  # fmt: skip
        parent = propagate.extract(carrier) if carrier else None
        if kind == "http":
            token = _parent.set(parent)
            try:
                await self.app(scope, receive, send)
            finally:
                _parent.reset(token)
            return
        session = self.tracing.tracer.start_span(
            "websocket session", context=parent, kind=SpanKind.SERVER,
            attributes={"geco.transport": "websocket", "url.path": scope["path"]},
        )  # fmt: skip
        token = _parent.set(trace.set_span_in_context(session))
        try:
            await self.app(scope, receive, send)
        finally:
            _parent.reset(token)
            session.end()


def _from_metadata(metadata: Iterable[Any] | None) -> Context | None:
    carrier = {}
    for key, value in metadata or ():
        if key in _TRACE_KEYS:
            carrier[key] = value if isinstance(value, str) else value.decode("latin-1")
    return propagate.extract(carrier) if carrier else None


class TraceContextInterceptor(grpc.aio.ServerInterceptor):
    """A gRPC call's ``traceparent`` metadata parents its call (each message's, on a stream)."""

    def __init__(self) -> None:
        self._wrapped = WrappedHandlers(_with_context)

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        return handler if handler is None else self._wrapped(handler)


def _with_context(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    if handler.response_streaming:
        behavior = handler.stream_stream or handler.unary_stream

        async def streaming(request: Any, context: grpc.aio.ServicerContext) -> Any:
            token = _parent.set(_from_metadata(context.invocation_metadata()))
            try:
                answers = behavior(request, context)
                if inspect.isawaitable(answers):  # a refusal: no answers
                    await answers
                    return
                async for answer in answers:
                    yield answer
            finally:
                with contextlib.suppress(ValueError):
                    _parent.reset(token)

        wrapped: Any = streaming
    else:
        behavior = handler.unary_unary or handler.stream_unary

        async def unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
            token = _parent.set(_from_metadata(context.invocation_metadata()))
            try:
                return await behavior(request, context)
            finally:
                _parent.reset(token)

        wrapped = unary
    make = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }[(bool(handler.request_streaming), bool(handler.response_streaming))]
    return make(
        wrapped,
        request_deserializer=handler.request_deserializer,
        response_serializer=handler.response_serializer,
    )
