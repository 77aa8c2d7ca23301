"""One client per transport, each ``call(seed)`` = one request answered and decoded.

WebSocket uses the stock ``openpi_client.WebsocketClientPolicy`` (on ``/`` the default model,
else ``/ws/{model}``), HTTP posts msgpack-numpy to ``/v1/models/{model}/infer`` with httpx (a
generic client) or with ours (``geco_client.connect("http://…")``: one ``http.client``
keep-alive connection, what a robot runs), gRPC uses the generated stubs:
``PolicyService/Infer`` on one channel, ``StreamInfer`` lock-step on one stream, and the Open
Inference Protocol's ``ModelInfer`` with raw tensor contents.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from typing import Any

import grpc
import httpx
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

import geco_client
from benchmarks.serving.common import Call
from geco.policy import GeCOPolicy, PolicyRequest
from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc as oip_grpc

Client = tuple[Call, Callable[[], None]]  # (call, close)
TRANSPORTS = ("websocket", "http_msgpack", "grpc_unary", "grpc_stream", "oip_grpc")
LABELS = {
    "in_process": "in-process `policy.infer` (floor)",
    "websocket": "WebSocket (stock openpi client)",
    "http_msgpack": "HTTP msgpack (`POST /v1/models/{m}/infer`, httpx)",
    "http_geco_client": "HTTP msgpack (`POST /v1/models/{m}/infer`, geco_client)",
    "grpc_unary": "gRPC unary (`PolicyService/Infer`)",
    "grpc_stream": "gRPC stream (`StreamInfer`, lock-step)",
    "oip_grpc": "OIP gRPC (`ModelInfer`)",
}


def in_process(policy: GeCOPolicy, obs: dict[str, Any]) -> Client:
    def call(seed: int) -> object:
        return policy.infer([PolicyRequest(obs, seed=seed)])

    return call, lambda: None


def websocket(port: int, obs: dict[str, Any], model: str | None = None) -> Client:
    host = "127.0.0.1" if model is None else f"ws://127.0.0.1:{port}/ws/{model}"
    ws = WebsocketClientPolicy(host=host, port=port if model is None else None)

    def call(seed: int) -> object:
        return ws.infer({**obs, "seed": seed})

    return call, ws._ws.close


def http_msgpack(port: int, model: str, obs: dict[str, Any]) -> Client:
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30.0)
    headers = {"content-type": "application/msgpack"}
    url = f"/v1/models/{model}/infer"

    def call(seed: int) -> object:
        body = msgpack_numpy.packb({**obs, "seed": seed})
        reply = client.post(url, content=body, headers=headers)
        reply.raise_for_status()
        return msgpack_numpy.unpackb(reply.content)

    return call, client.close


def http_geco_client(
    port: int, model: str, obs: dict[str, Any], api_key: str | None = None
) -> Client:
    policy = geco_client.connect(f"http://127.0.0.1:{port}", api_key, model=model, timeout=30.0)

    def call(seed: int) -> object:
        return policy.infer({**obs, "seed": seed})

    return call, policy.close


def _tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=array.tobytes())


def _infer_request(model: str, obs: dict[str, Any]) -> pb.InferRequest:
    arrays = {k: np.asarray(v) for k, v in obs.items() if not isinstance(v, str)}
    request = pb.InferRequest(model=model, observation={k: _tensor(a) for k, a in arrays.items()})
    for value in obs.values():
        if isinstance(value, str):
            request.prompt = value
    return request


def _with_seed(base: pb.InferRequest, seed: int) -> pb.InferRequest:
    request = pb.InferRequest()
    request.CopyFrom(base)
    request.parameters.seed = seed
    return request


def grpc_unary(port: int, model: str, obs: dict[str, Any]) -> Client:
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.PolicyServiceStub(channel)
    base = _infer_request(model, obs)

    def call(seed: int) -> object:
        return stub.Infer(_with_seed(base, seed), timeout=60)

    return call, channel.close


def grpc_stream(port: int, model: str, obs: dict[str, Any]) -> Client:
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.PolicyServiceStub(channel)
    base = _infer_request(model, obs)
    requests: queue.Queue[pb.InferRequest | None] = queue.Queue()
    stream = stub.StreamInfer(iter(requests.get, None))

    def call(seed: int) -> object:
        requests.put(_with_seed(base, seed))
        return next(stream)

    def close() -> None:
        requests.put(None)
        channel.close()

    return call, close


def oip_grpc_client(port: int, model: str, obs: dict[str, Any]) -> Client:
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = oip_grpc.GRPCInferenceServiceStub(channel)
    base = oip_pb.ModelInferRequest(model_name=model)
    for key, value in obs.items():
        if isinstance(value, str):
            raw = len(value.encode()).to_bytes(4, "little") + value.encode()
            base.inputs.add(name=key, datatype="BYTES", shape=[1])
        else:
            a = np.ascontiguousarray(value)
            dtype = {"float32": "FP32", "uint8": "UINT8"}[a.dtype.name]
            base.inputs.add(name=key, datatype=dtype, shape=[1, *a.shape])
            raw = a.tobytes()
        base.raw_input_contents.append(raw)

    def call(seed: int) -> object:
        request = oip_pb.ModelInferRequest()
        request.CopyFrom(base)
        request.parameters["seed"].int64_param = seed
        return stub.ModelInfer(request, timeout=60)

    return call, channel.close


def transport(name: str, http_port: int, grpc_port: int, model: str, obs: dict) -> Client:
    """The client of transport ``name`` against a server serving ``model`` as its default."""
    if name == "websocket":
        return websocket(http_port, obs)
    if name == "http_msgpack":
        return http_msgpack(http_port, model, obs)
    if name == "grpc_unary":
        return grpc_unary(grpc_port, model, obs)
    if name == "grpc_stream":
        return grpc_stream(grpc_port, model, obs)
    if name == "oip_grpc":
        return oip_grpc_client(grpc_port, model, obs)
    raise ValueError(f"unknown transport {name!r}; known: {TRANSPORTS}")
