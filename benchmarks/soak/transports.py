"""One blocking client per transport, each sending a request tagged with a unique id and
classifying the answer: ``ok`` (and the id came back), ``wrong_id``, ``refused`` (503 /
RESOURCE_EXHAUSTED / UNAVAILABLE backpressure), ``error_5xx`` (any other server error),
``invalid`` (4xx: a bug in this client) or ``lost`` (no answer: timeout, connection dropped).

The id rides in the request's seed on the native HTTP and WebSocket APIs (the response echoes
the seed it used), and in the request id on gRPC and the Open Inference Protocol.
Plain websockets / httpx / grpc, no client library: these must work with any client.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import grpc
import httpx
import numpy as np
import websockets.exceptions
import websockets.sync.client

from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc

TRANSPORTS = ("websocket", "http", "grpc", "oip_rest", "oip_grpc")
REFUSED_HTTP = {429, 503}
REFUSED_GRPC = {grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE}


@dataclass(frozen=True)
class Target:
    """Where the server is and what one observation of its model looks like."""

    host: str
    http_port: int
    grpc_port: int
    model: str
    spec: list[dict[str, Any]]  # the model's observation_spec (GET /v1/models/{model})
    prompt: str
    timeout_s: float = 30.0

    def observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        for feature in self.spec:
            if feature["kind"] == "prompt":
                obs[feature["key"]] = self.prompt
            else:
                dtype = np.uint8 if feature["kind"] == "image" else np.float32
                obs[feature["key"]] = np.zeros(feature["shape"], dtype=dtype)
        return obs


def describe(host: str, http_port: int, grpc_port: int, model: str | None) -> Target:
    """Ask the server for its (default) model's observation spec."""
    with httpx.Client(base_url=f"http://{host}:{http_port}", timeout=10.0, trust_env=False) as c:
        name = model or c.get("/v1/models").json()["default"]
        meta = c.get(f"/v1/models/{name}").json()
    prompts = meta.get("prompts") or [""]
    return Target(host, http_port, grpc_port, name, meta["observation_spec"], prompts[0])


class Client:
    """``send(request_id) -> outcome``; ``close()``. One connection, reused, reopened if lost."""

    transport = ""

    def __init__(self, target: Target) -> None:
        self.target = target
        self.obs = target.observation()

    def send(self, request_id: int) -> str:
        raise NotImplementedError

    def close(self) -> None:
        pass


class WebSocketClient(Client):
    transport = "websocket"

    def __init__(self, target: Target) -> None:
        super().__init__(target)
        self.ws: Any = None

    def _connect(self) -> Any:
        t = self.target
        ws = websockets.sync.client.connect(
            f"ws://{t.host}:{t.http_port}/ws/{t.model}",
            compression=None, max_size=None, open_timeout=t.timeout_s, proxy=None,
        )  # fmt: skip
        ws.recv(timeout=t.timeout_s)  # the metadata frame
        return ws

    def send(self, request_id: int) -> str:
        try:
            if self.ws is None:
                self.ws = self._connect()
            self.ws.send(msgpack_numpy.packb({**self.obs, "seed": request_id}))
            reply = self.ws.recv(timeout=self.target.timeout_s)
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException):
            self.close()
            return "lost"
        if isinstance(reply, str):  # an error text frame: "CODE: message"
            code = reply.split(":", 1)[0]
            if code in ("RESOURCE_EXHAUSTED", "UNAVAILABLE"):
                return "refused"
            return "invalid" if code in ("INVALID_ARGUMENT", "NOT_FOUND") else "error_5xx"
        return "ok" if msgpack_numpy.unpackb(reply)["seed"] == request_id else "wrong_id"

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
            self.ws = None


class _HttpClient(Client):
    def __init__(self, target: Target) -> None:
        super().__init__(target)
        self.http = httpx.Client(
            base_url=f"http://{target.host}:{target.http_port}",
            timeout=target.timeout_s,
            trust_env=False,
        )

    def post(self, path: str, **kwargs: Any) -> httpx.Response | None:
        try:
            return self.http.post(path, **kwargs)
        except httpx.HTTPError:
            return None

    @staticmethod
    def status_outcome(response: httpx.Response | None) -> str | None:
        if response is None:
            return "lost"
        if response.status_code in REFUSED_HTTP:
            return "refused"
        if response.status_code >= 500:
            return "error_5xx"
        if response.status_code != 200:
            return "invalid"
        return None

    def close(self) -> None:
        self.http.close()


class HttpClient(_HttpClient):
    transport = "http"

    def send(self, request_id: int) -> str:
        body = msgpack_numpy.packb({**self.obs, "seed": request_id})
        headers = {"Content-Type": "application/msgpack"}
        response = self.post(f"/v1/models/{self.target.model}/infer", content=body, headers=headers)
        outcome = self.status_outcome(response)
        if outcome:
            return outcome
        assert response is not None
        return "ok" if msgpack_numpy.unpackb(response.content)["seed"] == request_id else "wrong_id"


class OipRestClient(_HttpClient):
    transport = "oip_rest"

    def send(self, request_id: int) -> str:
        inputs = []
        for key, value in self.obs.items():
            if isinstance(value, str):
                inputs.append({"name": key, "datatype": "BYTES", "shape": [1], "data": [value]})
            else:
                datatype = "UINT8" if value.dtype == np.uint8 else "FP32"
                inputs.append({"name": key, "datatype": datatype, "shape": [1, *value.shape],
                               "data": value.ravel().tolist()})  # fmt: skip
        body = json.dumps({"id": str(request_id), "inputs": inputs})
        response = self.post(
            f"/v2/models/{self.target.model}/infer",
            content=body,
            headers={"Content-Type": "application/json"},
        )
        outcome = self.status_outcome(response)
        if outcome:
            return outcome
        assert response is not None
        return "ok" if response.json().get("id") == str(request_id) else "wrong_id"


class _GrpcClient(Client):
    def __init__(self, target: Target) -> None:
        super().__init__(target)
        self.channel = grpc.insecure_channel(f"{target.host}:{target.grpc_port}")

    def call(self, method: Any, request: Any) -> tuple[Any, str | None]:
        try:
            return method(request, timeout=self.target.timeout_s), None
        except grpc.RpcError as exc:
            code = exc.code()
            if code in REFUSED_GRPC:
                return None, "refused"
            if code in (grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED):
                return None, "lost"
            if code in (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND):
                return None, "invalid"
            return None, "error_5xx"

    def close(self) -> None:
        self.channel.close()


class GrpcClient(_GrpcClient):
    transport = "grpc"

    def __init__(self, target: Target) -> None:
        super().__init__(target)
        self.stub = policy_pb2_grpc.PolicyServiceStub(self.channel)
        self.tensors = {
            k: pb.Tensor(dtype=v.dtype.name, shape=list(v.shape), data=v.tobytes())
            for k, v in self.obs.items()
            if not isinstance(v, str)
        }
        self.prompt = next((v for v in self.obs.values() if isinstance(v, str)), None)

    def send(self, request_id: int) -> str:
        request = pb.InferRequest(
            id=str(request_id), model=self.target.model, observation=self.tensors,
            prompt=self.prompt, parameters=pb.InferParameters(seed=request_id),
        )  # fmt: skip
        response, outcome = self.call(self.stub.Infer, request)
        if outcome:
            return outcome
        same = response.id == str(request_id) and response.seed == request_id
        return "ok" if same else "wrong_id"


class OipGrpcClient(_GrpcClient):
    transport = "oip_grpc"

    def __init__(self, target: Target) -> None:
        super().__init__(target)
        self.stub = grpc_inference_pb2_grpc.GRPCInferenceServiceStub(self.channel)
        self.inputs = []
        for key, value in self.obs.items():
            if isinstance(value, str):
                raw = value.encode()
                self.inputs.append((key, "BYTES", [1], struct.pack("<I", len(raw)) + raw))
            else:
                datatype = "UINT8" if value.dtype == np.uint8 else "FP32"
                self.inputs.append((key, datatype, [1, *value.shape], value.tobytes()))

    def send(self, request_id: int) -> str:
        request = oip_pb.ModelInferRequest(model_name=self.target.model, id=str(request_id))
        for name, datatype, shape, data in self.inputs:
            request.inputs.add(name=name, datatype=datatype, shape=shape)
            request.raw_input_contents.append(data)
        response, outcome = self.call(self.stub.ModelInfer, request)
        if outcome:
            return outcome
        return "ok" if response.id == str(request_id) else "wrong_id"


CLIENTS: dict[str, type[Client]] = {
    c.transport: c for c in (WebSocketClient, HttpClient, GrpcClient, OipRestClient, OipGrpcClient)
}
