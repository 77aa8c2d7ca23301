"""Warm starts on every transport: ``prev_actions`` / ``inference_delay`` in, ``warm_started`` out.

A real server with the tiny toy model (horizon 4, action_dim 2, steps_per_call 2). On each of
WebSocket, HTTP JSON, HTTP msgpack, ``geco.v1`` gRPC, OIP REST and OIP gRPC: a cold call is
not warm-started; a warm call's first d actions are exactly ``prev_actions[:d]``; and every
contract rule is refused naming its key.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
import websockets.sync.client
from grpc_support import MODEL, infer_request, oip_param, oip_request, prompt, state, tensor
from server_harness import ServerFactory, ServerProcess, make_repository

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy

HORIZON, DIM, STEPS_PER_CALL = 4, 2, 2


class Refused(Exception):
    """A transport's refusal, with the text it carried (message, key, trailer…)."""


def _ws(server: ServerProcess, params: dict[str, Any]) -> dict[str, Any]:
    with websockets.sync.client.connect(f"{server.ws_url}/ws/{MODEL}", proxy=None) as ws:
        ws.recv(timeout=10)
        ws.send(msgpack_numpy.packb({STATE_KEY: state(0), PROMPT_KEY: prompt(0), **params}))
        reply = ws.recv(timeout=30)
    if isinstance(reply, str):
        raise Refused(reply)
    return dict(msgpack_numpy.unpackb(reply))


def _http_json(server: ServerProcess, params: dict[str, Any]) -> dict[str, Any]:
    body = {STATE_KEY: state(0).tolist(), PROMPT_KEY: prompt(0)}
    body |= {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in params.items()}
    with server.client() as client:
        response = client.post(
            f"/v1/models/{MODEL}/infer",
            content=json.dumps(body),
            headers={"content-type": "application/json"},
        )
    if response.status_code != 200:
        raise Refused(response.text)
    return dict(response.json())


def _http_msgpack(server: ServerProcess, params: dict[str, Any]) -> dict[str, Any]:
    body = msgpack_numpy.packb({STATE_KEY: state(0), PROMPT_KEY: prompt(0), **params})
    with server.client() as client:
        response = client.post(
            f"/v1/models/{MODEL}/infer",
            content=body,
            headers={"content-type": "application/msgpack"},
        )
    if response.status_code != 200:
        raise Refused(response.text)
    return dict(msgpack_numpy.unpackb(response.content))


def _grpc(server: ServerProcess, params: dict[str, Any]) -> dict[str, Any]:
    request = infer_request(0)
    if "prev_actions" in params:
        request.parameters.prev_actions.CopyFrom(tensor(np.asarray(params["prev_actions"])))
    if "inference_delay" in params:
        request.parameters.inference_delay = params["inference_delay"]
    try:
        response = server.policy_stub().Infer(request, timeout=30)
    except grpc.RpcError as exc:
        trailers = dict(exc.trailing_metadata() or ())
        raise Refused(f"{exc.details()} key={trailers.get('geco-error-key')}") from None
    t = response.actions
    actions = np.frombuffer(t.data, dtype=np.dtype(t.dtype).newbyteorder("<")).reshape(t.shape)
    return {"actions": actions, "warm_started": response.warm_started}


def _oip_inputs(params: dict[str, Any]) -> list[dict[str, Any]]:
    inputs = [
        {"name": STATE_KEY, "datatype": "FP32", "shape": [1, 2], "data": state(0).tolist()},
        {"name": PROMPT_KEY, "datatype": "BYTES", "shape": [1], "data": [prompt(0)]},
    ]
    if "prev_actions" in params:
        prev = np.asarray(params["prev_actions"], dtype=np.float32)
        inputs.append(
            {
                "name": "prev_actions",
                "datatype": "FP32",
                "shape": [1, *prev.shape],
                "data": prev.reshape(-1).tolist(),
            }
        )
    return inputs


def _oip_http(server: ServerProcess, params: dict[str, Any]) -> dict[str, Any]:
    body: dict[str, Any] = {"inputs": _oip_inputs(params)}
    if "inference_delay" in params:
        body["parameters"] = {"inference_delay": params["inference_delay"]}
    with server.client() as client:
        response = client.post(f"/v2/models/{MODEL}/infer", content=json.dumps(body))
    if response.status_code != 200:
        raise Refused(response.text)
    outputs = {o["name"]: o for o in response.json()["outputs"]}
    actions = np.asarray(outputs["actions"]["data"], dtype=np.float32)
    return {
        "actions": actions.reshape(outputs["actions"]["shape"])[0],
        "warm_started": outputs["warm_started"]["data"][0],
    }


def _oip_grpc(server: ServerProcess, params: dict[str, Any]) -> dict[str, Any]:
    request = oip_request(0)
    if "prev_actions" in params:
        prev = np.asarray(params["prev_actions"], dtype=np.float32)
        request.inputs.add(name="prev_actions", datatype="FP32", shape=[1, *prev.shape])
        request.raw_input_contents.append(prev.astype("<f4").tobytes())
    if "inference_delay" in params:
        request.parameters["inference_delay"].CopyFrom(oip_param(params["inference_delay"]))
    try:
        response = server.oip_stub().ModelInfer(request, timeout=30)
    except grpc.RpcError as exc:
        raise Refused(exc.details()) from None
    raw = dict(zip([o.name for o in response.outputs], response.raw_output_contents, strict=True))
    return {
        "actions": np.frombuffer(raw["actions"], dtype="<f4").reshape(HORIZON, DIM),
        "warm_started": bool(np.frombuffer(raw["warm_started"], dtype=np.bool_)[0]),
    }


TRANSPORTS: dict[str, Callable[[ServerProcess, dict[str, Any]], dict[str, Any]]] = {
    "websocket": _ws,
    "http_json": _http_json,
    "http_msgpack": _http_msgpack,
    "grpc": _grpc,
    "oip_http": _oip_http,
    "oip_grpc": _oip_grpc,
}


@pytest.fixture(scope="module")
def server(module_server_factory: ServerFactory) -> ServerProcess:
    return module_server_factory()


@pytest.mark.parametrize("transport", list(TRANSPORTS))
def test_the_first_d_actions_are_exactly_prev_actions(
    server: ServerProcess, transport: str
) -> None:
    call = TRANSPORTS[transport]
    cold = call(server, {"seed": 3} if transport.startswith(("websocket", "http")) else {})
    assert cold["warm_started"] is False or cold["warm_started"] == 0
    prev = np.asarray(cold["actions"], dtype=np.float32)[STEPS_PER_CALL:] + np.float32(0.01)
    delay = STEPS_PER_CALL
    warm = call(server, {"prev_actions": prev, "inference_delay": delay})
    assert bool(warm["warm_started"])
    actions = np.asarray(warm["actions"], dtype=np.float32)
    assert actions.shape == (HORIZON, DIM)
    np.testing.assert_array_equal(actions[:delay], prev[:delay])  # bit for bit


BAD = {
    "vector": ({"prev_actions": np.zeros(DIM, np.float32)}, "prev_actions"),
    "dim": ({"prev_actions": np.zeros((2, DIM + 1), np.float32)}, "prev_actions"),
    "longer_than_horizon": (
        {"prev_actions": np.zeros((HORIZON + 1, DIM), np.float32)},
        "prev_actions",
    ),
    "non_finite": ({"prev_actions": np.full((2, DIM), np.inf, np.float32)}, "prev_actions"),
    "delay_over_n": (
        {"prev_actions": np.zeros((1, DIM), np.float32), "inference_delay": 2},
        "inference_delay",
    ),
    "delay_over_steps_per_call": (
        {"prev_actions": np.zeros((4, DIM), np.float32), "inference_delay": 3},
        "inference_delay",
    ),
    "delay_without_prev": ({"inference_delay": 1}, "inference_delay"),
}


@pytest.mark.parametrize("case", list(BAD))
@pytest.mark.parametrize("transport", list(TRANSPORTS))
def test_contract_violations_are_refused_naming_the_key(
    server: ServerProcess, transport: str, case: str
) -> None:
    params, key = BAD[case]
    if transport.startswith("oip") and case == "vector":
        pytest.skip("OIP sends prev_actions as [B, n, D]: a vector is an [n, D] input there")
    with pytest.raises(Refused) as refused:
        TRANSPORTS[transport](server, params)
    assert key in str(refused.value), refused.value


def test_grpc_error_key_trailer_names_prev_actions(server: ServerProcess) -> None:
    request = infer_request(0)
    request.parameters.prev_actions.CopyFrom(tensor(np.zeros((2, DIM + 1), np.float32)))
    with pytest.raises(grpc.RpcError) as refused:
        server.policy_stub().Infer(request, timeout=30)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(refused.value.trailing_metadata())["geco-error-key"] == "prev_actions"


def test_a_warm_call_takes_the_checkpoints_warm_budget(
    server_factory: ServerFactory, tiny_checkpoint: Path, tmp_path: Path
) -> None:
    """``sampler.warm_start.max_steps`` is what the server runs for a warm call that sets no
    ``max_steps``; cold calls keep ``sampler.max_steps``, and the request's own wins."""
    repo = make_repository(tmp_path, tiny_checkpoint, MODEL)
    config_file = repo / MODEL / "config.json"
    cfg = json.loads(config_file.read_text())
    cfg["sampler"]["warm_start"] |= {"max_steps": 1, "tolerance": 0.0}
    cfg["sampler"]["tolerance"] = 0.0
    config_file.write_text(json.dumps(cfg))
    server = server_factory(repository=repo)
    prev = np.zeros((HORIZON - STEPS_PER_CALL, DIM), np.float32)
    warm = _http_msgpack(server, {"prev_actions": prev, "seed": 1})
    asked = _http_msgpack(server, {"prev_actions": prev, "seed": 1, "max_steps": 3})
    cold = _http_msgpack(server, {"seed": 1})
    assert bool(warm["warm_started"]) and warm["nfe"] == 1
    assert asked["nfe"] == 3
    assert not cold["warm_started"] and cold["nfe"] == cfg["sampler"]["max_steps"]
