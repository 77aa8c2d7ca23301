"""``geco.v1.PolicyService`` over gRPC (needs the ``grpc`` extra).

Every call carries a fresh request id, which the server echoes; a reply with any other id is
refused. A call past its timeout is cancelled by gRPC's deadline, so its reply never arrives.
A failed connection is replaced by a new channel (gRPC's own reconnect backoff can grow to
minutes; a robot wants the restarted server as soon as it is up).
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np

from geco_client._tracecontext import trace_headers
from geco_client._transport import PARAMETER_KEYS, Dropped, Transport
from geco_client.errors import (
    ClientError,
    InvalidRequest,
    RequestTimeout,
    ServerError,
    ServerUnavailable,
    error_for,
)

try:
    import grpc

    from geco_client.proto.geco.v1 import policy_pb2 as pb
    from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("grpc:// needs the grpc extra: pip install 'geco-client[grpc]'") from exc

MAX_MESSAGE_BYTES = 256 * 2**20
_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 1000),
]


class GrpcTransport(Transport):
    def __init__(
        self,
        url: str,
        target: str,
        model: str | None,
        headers: Mapping[str, str],
        root_certificates: bytes | None,
        secure: bool,
    ) -> None:
        self.url = url
        self.target = target
        self.model = model or ""
        self._metadata = tuple((k.lower(), v) for k, v in headers.items())
        self._roots = root_certificates
        self._secure = secure
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.PolicyServiceStub | None = None
        self.prompt_key = "prompt"

    @property
    def is_open(self) -> bool:
        return self._stub is not None

    def open(self, timeout_s: float) -> dict[str, Any]:
        self.close()
        if self._secure:
            credentials = grpc.ssl_channel_credentials(self._roots)
            self._channel = grpc.secure_channel(self.target, credentials, options=_OPTIONS)
        else:
            self._channel = grpc.insecure_channel(self.target, options=_OPTIONS)
        stub = pb_grpc.PolicyServiceStub(self._channel)
        try:
            message = stub.GetMetadata(
                pb.GetMetadataRequest(model=self.model), timeout=timeout_s, metadata=self._metadata
            )
        except grpc.RpcError as exc:
            self.close()
            error = _rpc_error(self.url, exc)
            if isinstance(error, (Dropped, RequestTimeout)):
                raise ServerUnavailable(error.message) from None
            raise error from None
        self._stub = stub
        metadata = json.loads(message.json)
        for feature in metadata.get("observation_spec", ()):
            if feature.get("kind") == "prompt":
                self.prompt_key = feature["key"]
        return metadata

    def call(self, request: Mapping[str, Any], timeout_s: float) -> Mapping[str, Any]:
        if self._stub is None:
            raise Dropped(f"{self.url}: not connected")
        message = self._request(request)
        try:
            metadata = self._metadata + tuple(trace_headers().items())
            reply = self._stub.Infer(message, timeout=timeout_s, metadata=metadata)
        except grpc.RpcError as exc:
            error = _rpc_error(self.url, exc)
            if isinstance(error, Dropped):
                self.close()
            raise error from None
        if reply.id != message.id:
            raise ServerError(f"{self.url}: reply for request {reply.id!r}, sent {message.id!r}")
        return _reply(reply)

    def close(self) -> None:
        channel, self._channel, self._stub = self._channel, None, None
        if channel is not None:
            channel.close()

    def _request(self, request: Mapping[str, Any]) -> pb.InferRequest:
        message = pb.InferRequest(id=uuid.uuid4().hex, model=self.model)
        params = message.parameters
        for key, value in request.items():
            if key in PARAMETER_KEYS:
                _set_parameter(params, key, value)
            elif key == self.prompt_key and isinstance(value, str):
                message.prompt = value
            elif isinstance(value, bytes):  # an encoded image (geco_client.images)
                message.encoded_images[key] = value
            elif isinstance(value, str):
                raise InvalidRequest(
                    f"{key!r}: gRPC carries one string, the prompt {self.prompt_key!r}", key=key
                )
            else:
                message.observation[key].CopyFrom(_tensor(key, value))
        return message


def _set_parameter(params: pb.InferParameters, key: str, value: Any) -> None:
    try:
        if key == "max_steps":
            params.max_steps = int(value)
        elif key == "tolerance":
            params.tolerance = float(value)
        elif key == "seed":
            params.seed = int(value)
        elif key == "return_trace":
            params.return_trace = bool(value)
        elif key == "prev_actions":
            params.prev_actions.CopyFrom(_tensor(key, np.asarray(value, dtype=np.float32)))
        elif key == "inference_delay":
            params.inference_delay = int(value)
        else:
            params.timeout_s = float(value)
    except (TypeError, ValueError) as exc:  # protobuf range errors are ValueError
        raise InvalidRequest(f"parameter {key!r}: {exc}", key=key) from None


def _tensor(key: str, value: Any) -> pb.Tensor:
    array = np.asarray(value)
    if array.dtype.kind not in "biuf":
        raise InvalidRequest(f"{key!r}: cannot send an array of dtype {array.dtype}", key=key)
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=little.tobytes())


def _reply(reply: pb.InferResponse) -> dict[str, Any]:
    tensor = reply.actions
    actions = np.frombuffer(tensor.data, dtype=np.dtype(tensor.dtype).newbyteorder("<"))
    out: dict[str, Any] = {
        "actions": actions.reshape(list(tensor.shape)),
        "nfe": reply.nfe,
        "ood_score": reply.ood_score,
        "ood": reply.ood,
        "converged": reply.converged,
        "warm_started": reply.warm_started,
        "model": reply.model,
        "version": reply.version,
        "seed": reply.seed,
        "queue_ms": reply.timing.queue_ms,
        "policy_timing": {"infer_ms": reply.timing.policy_infer_ms},
        "server_timing": {
            "infer_ms": reply.timing.server_infer_ms,
            "queue_ms": reply.timing.queue_ms,
        },
    }
    if reply.residual_norms:
        out["residual_norms"] = list(reply.residual_norms)
    return out


def _rpc_error(url: str, exc: grpc.RpcError) -> ClientError:
    code = exc.code() if hasattr(exc, "code") else grpc.StatusCode.UNKNOWN
    details = (exc.details() if hasattr(exc, "details") else None) or str(code)
    trailers = dict(exc.trailing_metadata() or ()) if hasattr(exc, "trailing_metadata") else {}
    if code == grpc.StatusCode.UNAVAILABLE:
        return Dropped(f"{url}: {details}")
    if code == grpc.StatusCode.DEADLINE_EXCEEDED:
        return RequestTimeout(f"{url}: {details}")
    retry_after = None
    if "retry-after" in trailers:
        try:
            retry_after = float(trailers["retry-after"])
        except ValueError:
            retry_after = None
    key = trailers.get("geco-error-key")
    return error_for(code.name, details, key=key, retry_after_s=retry_after)
