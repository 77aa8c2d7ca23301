"""What the gRPC tests share: request builders and readers for our ``geco.v1`` service and the
Open Inference Protocol. The server subprocess (ports, channels, stubs, TLS, API key) is
``tests/server_harness.py``'s, re-exported here.

This module imports our ``inference`` protobuf code, so it must never share a process with
``tritonclient.grpc`` (both declare ``inference.ServerLiveRequest`` …): the tritonclient.grpc
checks run in a subprocess, ``triton_grpc_peer.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from server_harness import (  # noqa: F401  (re-exported: the gRPC tests import them here)
    CALL_TIMEOUT_S,
    LONG_STEPS,
    ServerFactory,
    ServerProcess,
    make_certificate,
    metric_value,
    server_env,
    wait_for,
)

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb

ROOT = Path(__file__).resolve().parents[2]
MODEL = "toy"
NUM_LABELS = 3
HORIZON, ACTION_DIM = 4, 2
API_KEY = "test-key-0123456789"


# --- requests -----------------------------------------------------------------------------


def state(label: int = 0) -> np.ndarray:
    return label_state(label % NUM_LABELS, NUM_LABELS).astype(np.float32)


def prompt(label: int = 0) -> str:
    return f"go to target {label % NUM_LABELS}"


def tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=array.tobytes())


def infer_request(label: int = 0, *, request_id: str = "", **params: Any) -> pb.InferRequest:
    return pb.InferRequest(
        id=request_id,
        model=MODEL,
        observation={STATE_KEY: tensor(state(label))},
        prompt=prompt(label),
        parameters=pb.InferParameters(**params),
    )


def actions_of(response: pb.InferResponse) -> np.ndarray:
    t = response.actions
    return np.frombuffer(t.data, dtype=np.dtype(t.dtype).newbyteorder("<")).reshape(t.shape)


def native_http_infer(server: ServerProcess, label: int, **params: Any) -> dict[str, Any]:
    """The native HTTP API's answer (``POST /v1/models/toy/infer``, JSON)."""
    body = {STATE_KEY: state(label).tolist(), PROMPT_KEY: prompt(label), **params}
    headers = {"Authorization": f"Api-Key {server.api_key}"} if server.api_key else {}
    with server.http() as client:
        response = client.post(f"/v1/models/{MODEL}/infer", json=body, headers=headers)
    response.raise_for_status()
    return response.json()


def oip_param(value: Any) -> oip_pb.InferParameter:
    if isinstance(value, bool):
        return oip_pb.InferParameter(bool_param=value)
    if isinstance(value, int):
        return oip_pb.InferParameter(int64_param=value)
    if isinstance(value, float):
        return oip_pb.InferParameter(double_param=value)
    return oip_pb.InferParameter(string_param=value)


def oip_request(
    label: int = 0,
    *,
    inputs: Sequence[tuple[str, str, Sequence[int], bytes]] | None = None,
    **params: Any,
) -> oip_pb.ModelInferRequest:
    """A ModelInferRequest with raw inputs: the good observation of ``label`` by default."""
    if inputs is None:
        text = prompt(label).encode()
        inputs = [
            (STATE_KEY, "FP32", [1, 2], state(label).astype("<f4").tobytes()),
            (PROMPT_KEY, "BYTES", [1], len(text).to_bytes(4, "little") + text),
        ]
    request = oip_pb.ModelInferRequest(model_name=MODEL, id=f"req-{label}")
    for name, datatype, shape, data in inputs:
        request.inputs.add(name=name, datatype=datatype, shape=list(shape))
        request.raw_input_contents.append(data)
    for key, value in params.items():
        request.parameters[key].CopyFrom(oip_param(value))
    return request


def oip_outputs(response: oip_pb.ModelInferResponse) -> dict[str, np.ndarray]:
    dtypes = {"FP32": "<f4", "INT32": "<i4", "BOOL": np.bool_}
    return {
        out.name: np.frombuffer(raw, dtype=dtypes[out.datatype]).reshape(out.shape)
        for out, raw in zip(response.outputs, response.raw_output_contents, strict=True)
    }


def code_of(call: Any) -> grpc.StatusCode:
    """The status code of a call that must fail (``call`` raises ``grpc.RpcError``)."""
    try:
        call()
    except grpc.RpcError as exc:
        return exc.code()
    raise AssertionError("the call succeeded")
