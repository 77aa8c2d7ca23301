"""The lean request paths, in process: the raw WebSocket route's path matching, the
per-model request splitter, the gRPC reply built in place, and the header deadline on both of
uvicorn's HTTP protocols (through the real protocol classes)."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
from uvicorn.config import Config
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.server import ServerState

from geco.checkpoint import load_config
from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_server.grpc.policy import response_message
from geco_server.http.connections import http_protocol, slow_client_protocol
from geco_server.runtime.dataplane import InferResponse, Timings
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.parameters import DEFAULTS, RequestSplitter, split_request
from geco_server.websocket.openpi import route_model

WAIT_S = 10.0


@pytest.mark.parametrize(
    ("path", "expected"),
    [
        ("/", (True, None)),
        ("/ws/toy", (True, "toy")),
        ("/ws/", (False, None)),
        ("/ws/toy/more", (False, None)),
        ("/other", (False, None)),
        ("/wsx/toy", (False, None)),
    ],
)
def test_only_openpi_paths_take_the_raw_route(path: str, expected: tuple[bool, Any]) -> None:
    assert route_model(path) == expected


@pytest.fixture(scope="module")
def spec(tiny_checkpoint: Any) -> Any:
    return load_config(tiny_checkpoint).observation


def test_the_splitter_answers_as_split_request_does(spec: Any) -> None:
    splitter = RequestSplitter(spec, 64)
    payload = {STATE_KEY: np.zeros(3, np.float32), PROMPT_KEY: "go", "seed": 7, "max_steps": 4}
    assert splitter(payload) == split_request(payload, spec, 64)
    assert splitter({STATE_KEY: np.zeros(3), PROMPT_KEY: "go"}).parameters is DEFAULTS
    for bad in ({**payload, "sede": 1}, {**payload, 3: 1}, [1, 2], {**payload, "max_steps": 65}):
        with pytest.raises(InvalidRequest) as ours:
            splitter(bad)
        with pytest.raises(InvalidRequest) as reference:
            split_request(bad, spec, 64)
        assert (ours.value.message, ours.value.key) == (
            reference.value.message,
            reference.value.key,
        )


def test_grpc_reply_built_in_place_keeps_every_field() -> None:
    actions = np.arange(12, dtype=np.float32).reshape(4, 3)
    result = InferResponse(
        model="toy", version="1", actions=actions, nfe=3, converged=True, ood_score=0.5,
        ood=False, seed=9, timings=Timings(0.0, 0.0, 0.0), residual_norms=(2.0, 1.0),
    )  # fmt: skip
    reply = pb.InferResponse.FromString(response_message("r1", result).SerializeToString())
    assert reply.HasField("timing") and reply.HasField("actions")  # present though all zero
    assert (reply.id, reply.nfe, reply.seed, reply.model) == ("r1", 3, 9, "toy")
    assert list(reply.residual_norms) == [2.0, 1.0]
    assert list(reply.actions.shape) == [4, 3] and reply.actions.dtype == "float32"
    assert np.array_equal(np.frombuffer(reply.actions.data, "<f4").reshape(4, 3), actions)
    assert not reply.timing.HasField("prev_total_ms")
    assert response_message("r2", result, 1.5).timing.prev_total_ms == 1.5


class _Transport(asyncio.Transport):
    def __init__(self, protocol: asyncio.Protocol) -> None:
        super().__init__()
        self.protocol, self.closed = protocol, asyncio.Event()

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"peername": ("127.0.0.1", 5000), "sockname": ("127.0.0.1", 8000)}.get(name, default)

    def get_protocol(self) -> asyncio.BaseProtocol:
        return self.protocol

    def is_closing(self) -> bool:
        return self.closed.is_set()

    def close(self) -> None:
        self.closed.set()

    def write(self, data: Any) -> None: ...


async def _noop_app(scope: Any, receive: Any, send: Any) -> None: ...


@pytest.mark.parametrize("base", [H11Protocol, None], ids=["h11", "default"])
def test_header_deadline_closes_a_silent_connection_on_either_protocol(base: Any) -> None:
    async def main() -> bool:
        config = Config(app=_noop_app, lifespan="off", log_config=None)
        config.load()
        protocol = slow_client_protocol(0.05, base)(
            config=config, server_state=ServerState(), app_state={}
        )
        transport = _Transport(protocol)
        protocol.connection_made(transport)
        protocol.data_received(b"POST / HT")  # a start, never the end of the headers
        await asyncio.wait_for(transport.closed.wait(), WAIT_S)
        protocol.connection_lost(None)
        return True

    assert asyncio.run(main())
    assert issubclass(slow_client_protocol(1.0), http_protocol())


def test_grpc_interceptors_wrap_a_method_once_not_per_call() -> None:
    """The interceptors that wrap a handler (call cap, wire bounds, strict decoding) build the
    wrapper on a method's first call and reuse it: no closure and handler per call."""
    import grpc

    from geco_server.grpc.bounds import Shape, WireBoundsInterceptor
    from geco_server.grpc.interceptors import CallLimitInterceptor, StrictDecodingInterceptor

    async def behave(request: Any, context: Any) -> Any:
        return request

    async def behave_too(request: Any, context: Any) -> Any:
        return request

    parse = pb.InferRequest.FromString
    parsed = {
        "infer": grpc.unary_unary_rpc_method_handler(behave, request_deserializer=parse),
        "other": grpc.unary_unary_rpc_method_handler(behave_too, request_deserializer=parse),
    }
    # What WireBoundsInterceptor sees: the strict decoder's handler takes the bytes unparsed.
    raw = {k: grpc.unary_unary_rpc_method_handler(h.unary_unary) for k, h in parsed.items()}

    class Details:
        def __init__(self, method: str) -> None:
            self.method, self.invocation_metadata = method, ()

    async def wrapped(interceptor: Any, handler: Any, method: str) -> Any:
        async def continuation(_: Any) -> Any:
            return handler

        return await interceptor.intercept_service(continuation, Details(method))

    method = "/geco.v1.PolicyService/Infer"
    interceptors = [
        (CallLimitInterceptor(None, 8), parsed),  # type: ignore[arg-type]
        (StrictDecodingInterceptor(["/geco.v1.PolicyService/"]), parsed),
        (WireBoundsInterceptor({method: Shape("geco.v1.InferRequest")}), raw),
    ]
    for interceptor, handlers in interceptors:
        first = asyncio.run(wrapped(interceptor, handlers["infer"], method))
        again = asyncio.run(wrapped(interceptor, handlers["infer"], method))
        assert first is again and first is not handlers["infer"], type(interceptor).__name__
        assert asyncio.run(wrapped(interceptor, handlers["other"], method)) is not first
