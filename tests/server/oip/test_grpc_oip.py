"""The Open Inference Protocol against the real server: the real ``tritonclient.http`` (in
this process) and ``tritonclient.grpc`` (in a subprocess: its protobuf symbols clash with our
``inference`` code), our own OIP stubs for what tritonclient cannot send (malformed tensors),
and REST bodies by hand."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.http as th
from grpc_support import (
    ACTION_DIM,
    CALL_TIMEOUT_S,
    HORIZON,
    MODEL,
    ServerProcess,
    native_http_infer,
    oip_outputs,
    oip_request,
    prompt,
    server_env,
    state,
)
from tritonclient.utils import InferenceServerException

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb

OUTPUTS = ["actions", "nfe", "ood_score", "ood", "converged", "warm_started"]


def _triton_inputs(label: int, binary: bool = True) -> list[th.InferInput]:
    s = th.InferInput(STATE_KEY, [1, 2], "FP32")
    s.set_data_from_numpy(state(label)[None], binary_data=binary)
    p = th.InferInput(PROMPT_KEY, [1], "BYTES")
    p.set_data_from_numpy(np.asarray([prompt(label).encode()], dtype=object), binary_data=binary)
    return [s, p]


def _assert_equal_to_native(result: Any, native: dict[str, Any]) -> None:
    actions = result.as_numpy("actions")
    assert actions.dtype == np.float32 and actions.shape == (1, HORIZON, ACTION_DIM)
    np.testing.assert_array_equal(actions[0], np.asarray(native["actions"], dtype=np.float32))
    assert result.as_numpy("nfe").tolist() == [native["nfe"]]
    assert result.as_numpy("ood").tolist() == [native["ood"]]
    assert result.as_numpy("converged").tolist() == [native["converged"]]
    assert result.as_numpy("ood_score")[0] == pytest.approx(native["ood_score"], rel=1e-6)


# --- tritonclient.http ----------------------------------------------------------------------


def test_tritonclient_http_health_and_metadata(server: ServerProcess) -> None:
    client = th.InferenceServerClient(server.http_target)
    try:
        assert client.is_server_live() and client.is_server_ready()
        assert client.is_model_ready(MODEL)
        assert not client.is_model_ready("no-such-model")
        meta = client.get_server_metadata()
        assert "binary_tensor_data" in meta["extensions"]
        model = client.get_model_metadata(MODEL)
        assert model["name"] == MODEL and model["versions"]
        inputs = {i["name"]: i for i in model["inputs"]}
        assert inputs[STATE_KEY] == {"name": STATE_KEY, "datatype": "FP32", "shape": [-1, 2]}
        assert inputs[PROMPT_KEY]["datatype"] == "BYTES"
        outputs = {o["name"]: o for o in model["outputs"]}
        assert outputs["actions"]["shape"] == [-1, HORIZON, ACTION_DIM]
        assert set(OUTPUTS) <= set(outputs)
        assert model["properties"]["replanning_mode"] == "cold"
        assert model["properties"]["replanning_steps_per_call"] == "2"
        config = client.get_model_config(MODEL)
        assert config["max_batch_size"] >= 1 and config["input"][0]["name"] == STATE_KEY
    finally:
        client.close()
    with server.http() as http:
        assert http.get("/v2/health/live").json() == {"live": True}
        assert http.get("/v2/health/ready").json() == {"ready": True}
        assert http.get(f"/v2/models/{MODEL}/ready").json() == {"name": MODEL, "ready": True}
        missing = http.get("/v2/models/no-such-model")
        assert missing.status_code == 404 and isinstance(missing.json()["error"], str)


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
def test_tritonclient_http_infer_equals_the_http_api(server: ServerProcess, binary: bool) -> None:
    client = th.InferenceServerClient(server.http_target)
    try:
        for label in range(3):
            outputs = (
                None if binary else [th.InferRequestedOutput(n, binary_data=False) for n in OUTPUTS]
            )
            result = client.infer(
                MODEL,
                _triton_inputs(label, binary),
                outputs=outputs,
                request_id=f"http-{label}",
                parameters={"seed": 40 + label},
            )
            assert result.get_response()["id"] == f"http-{label}"
            assert result.get_response()["parameters"]["seed"] == 40 + label
            _assert_equal_to_native(result, native_http_infer(server, label, seed=40 + label))
    finally:
        client.close()


def test_tritonclient_http_parameters_and_errors(server: ServerProcess) -> None:
    client = th.InferenceServerClient(server.http_target)
    try:
        result = client.infer(
            MODEL,
            _triton_inputs(0),
            parameters={"seed": 1, "max_steps": 3, "tolerance": 0.0, "return_trace": True},
            timeout=10_000_000,  # Triton's timeout parameter, in microseconds
        )
        assert result.as_numpy("nfe").tolist() == [3]
        assert result.as_numpy("residual_norms").shape == (1, 3)
        with pytest.raises(InferenceServerException) as info:
            client.infer(MODEL, _triton_inputs(0), parameters={"max_stepz": 3})
        assert info.value.status() == "400" and "max_stepz" in info.value.message()
        bad = th.InferInput(STATE_KEY, [1, 2], "FP64")
        bad.set_data_from_numpy(np.zeros((1, 2)))
        with pytest.raises(InferenceServerException) as info:
            client.infer(MODEL, [bad, _triton_inputs(0)[1]])
        assert info.value.status() == "400" and "FP32" in info.value.message()
        with pytest.raises(InferenceServerException) as info:
            client.infer("no-such-model", _triton_inputs(0))
        assert info.value.status() == "404"
    finally:
        client.close()


def test_http_binary_bodies_by_hand(server: ServerProcess) -> None:
    """Malformed binary bodies: 400 with ``{"error": "<message>"}``, and the server serves on."""
    raw_state = state(0).astype("<f4").tobytes()
    text = prompt(0).encode()
    raw_prompt = len(text).to_bytes(4, "little") + text

    def body(state_size: int, shape: list[int], extra: bytes = b"") -> tuple[bytes, str]:
        header = {
            "inputs": [
                {
                    "name": STATE_KEY,
                    "datatype": "FP32",
                    "shape": shape,
                    "parameters": {"binary_data_size": state_size},
                },
                {
                    "name": PROMPT_KEY,
                    "datatype": "BYTES",
                    "shape": [1],
                    "parameters": {"binary_data_size": len(raw_prompt)},
                },
            ],
            "parameters": {"binary_data_output": True, "seed": 5},
        }
        head = json.dumps(header).encode()
        return head + raw_state[:state_size] + raw_prompt + extra, str(len(head))

    url = f"/v2/models/{MODEL}/infer"
    with server.http() as http:
        content, length = body(8, [1, 2])
        good = http.post(url, content=content, headers={"Inference-Header-Content-Length": length})
        assert good.status_code == 200, good.text
        head_len = int(good.headers["inference-header-content-length"])
        head = json.loads(good.content[:head_len])
        assert [o["name"] for o in head["outputs"]] == OUTPUTS
        actions = np.frombuffer(good.content[head_len : head_len + HORIZON * ACTION_DIM * 4], "<f4")
        native = native_http_infer(server, 0, seed=5)
        np.testing.assert_array_equal(actions, np.asarray(native["actions"], np.float32).ravel())
        cases = {
            "short state bytes": body(7, [1, 2]),
            "shape claiming billions": body(8, [1, 2_000_000_000]),
            "bytes belonging to no input": body(8, [1, 2], extra=b"\0\0"),
        }
        for name, (content, length) in cases.items():
            bad = http.post(
                url, content=content, headers={"Inference-Header-Content-Length": length}
            )
            assert bad.status_code == 400, (name, bad.text)
            assert isinstance(bad.json()["error"], str), name
        header_past_body = http.post(
            url, content=b"{}", headers={"Inference-Header-Content-Length": "99"}
        )
        assert header_past_body.status_code == 400
        json_body = {
            "id": "j1",
            "inputs": [
                {"name": STATE_KEY, "datatype": "FP32", "shape": [2], "data": state(0).tolist()},
                {"name": PROMPT_KEY, "datatype": "BYTES", "shape": [], "data": [prompt(0)]},
            ],
            "parameters": {"seed": 5},
        }
        plain = http.post(url, json=json_body)
        assert plain.status_code == 200, plain.text
        answer = plain.json()
        assert answer["id"] == "j1"
        actions = {o["name"]: o for o in answer["outputs"]}["actions"]
        assert actions["shape"] == [1, HORIZON, ACTION_DIM]
        np.testing.assert_array_equal(
            np.asarray(actions["data"], np.float32),
            np.asarray(native["actions"], np.float32).ravel(),
        )
        assert http.post(url, content=b"not json").status_code == 400


# --- our own OIP gRPC stubs -----------------------------------------------------------------


def _malformed() -> dict[str, oip_pb.ModelInferRequest]:
    raw_state = state(0).astype("<f4").tobytes()
    text = prompt(0).encode()
    raw_prompt = len(text).to_bytes(4, "little") + text
    p = (PROMPT_KEY, "BYTES", [1], raw_prompt)
    return {
        "byte length mismatch": oip_request(inputs=[(STATE_KEY, "FP32", [1, 2], raw_state[:7]), p]),
        "unknown input name": oip_request(
            inputs=[
                (STATE_KEY, "FP32", [1, 2], raw_state),
                ("observation/wrist", "FP32", [1, 2], raw_state),
                p,
            ]
        ),
        "wrong datatype": oip_request(
            inputs=[(STATE_KEY, "FP64", [1, 2], np.zeros(2).tobytes()), p]
        ),
        "shape claiming billions": oip_request(
            inputs=[(STATE_KEY, "FP32", [1, 2_000_000_000], raw_state), p]
        ),
        "billions of rows": oip_request(
            inputs=[(STATE_KEY, "FP32", [4_000_000_000, 2], raw_state), p]
        ),
        "BYTES element past the data": oip_request(
            inputs=[
                (STATE_KEY, "FP32", [1, 2], raw_state),
                (PROMPT_KEY, "BYTES", [1], b"\xff\0\0\0ab"),
            ]
        ),
        "BYTES count claiming billions": oip_request(
            inputs=[
                (STATE_KEY, "FP32", [1, 2], raw_state),
                (PROMPT_KEY, "BYTES", [3_000_000_000], raw_prompt),
            ]
        ),
        "unknown parameter": oip_request(0, max_stepz=3),
        "timeout not in microseconds": oip_request(0, timeout=0.5),
    }


def test_oip_grpc_malformed_tensors_are_invalid_argument_while_others_are_served(
    server: ServerProcess,
) -> None:
    stub = server.oip_stub()
    good_stub = server.oip_stub()
    stop = threading.Event()
    served: list[bool] = []

    def good_client() -> None:
        while not stop.is_set() and len(served) < 500:
            response = good_stub.ModelInfer(oip_request(1, seed=1), timeout=CALL_TIMEOUT_S)
            served.append(oip_outputs(response)["actions"].shape == (1, HORIZON, ACTION_DIM))

    thread = threading.Thread(target=good_client)
    thread.start()
    try:
        for name, request in _malformed().items():
            with pytest.raises(grpc.RpcError) as info:
                stub.ModelInfer(request, timeout=CALL_TIMEOUT_S)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (
                name,
                info.value.details(),
            )
    finally:
        stop.set()
        thread.join(timeout=30)
    assert served and all(served)


def test_oip_grpc_batch_and_typed_contents(server: ServerProcess) -> None:
    stub = server.oip_stub()
    states = np.stack([state(i) for i in range(3)]).astype("<f4")
    texts = [prompt(i).encode() for i in range(3)]
    raw_prompts = b"".join(len(t).to_bytes(4, "little") + t for t in texts)
    request = oip_request(
        inputs=[
            (STATE_KEY, "FP32", [3, 2], states.tobytes()),
            (PROMPT_KEY, "BYTES", [3], raw_prompts),
        ],
        seed=10,
    )
    outputs = oip_outputs(stub.ModelInfer(request, timeout=CALL_TIMEOUT_S))
    assert outputs["actions"].shape == (3, HORIZON, ACTION_DIM)
    assert outputs["nfe"].shape == outputs["ood"].shape == (3,)
    for i in range(3):  # row i runs with seed + i
        native = native_http_infer(server, i, seed=10 + i)
        np.testing.assert_allclose(outputs["actions"][i], native["actions"], atol=1e-5)
    typed = oip_pb.ModelInferRequest(model_name=MODEL)
    typed.inputs.add(name=STATE_KEY, datatype="FP32", shape=[1, 2]).contents.fp32_contents.extend(
        state(2).tolist()
    )
    typed.inputs.add(name=PROMPT_KEY, datatype="BYTES", shape=[1]).contents.bytes_contents.append(
        texts[2]
    )
    typed.parameters["seed"].int64_param = 12
    typed.outputs.add(name="nfe")
    typed.outputs.add(name="actions")
    response = stub.ModelInfer(typed, timeout=CALL_TIMEOUT_S)
    assert [o.name for o in response.outputs] == ["nfe", "actions"]
    native = native_http_infer(server, 2, seed=12)
    np.testing.assert_array_equal(oip_outputs(response)["actions"][0], native["actions"])


def test_oip_grpc_probes_and_unknown_model(server: ServerProcess) -> None:
    stub = server.oip_stub()
    assert stub.ServerLive(oip_pb.ServerLiveRequest(), timeout=5).live
    assert stub.ServerReady(oip_pb.ServerReadyRequest(), timeout=5).ready
    assert stub.ModelReady(oip_pb.ModelReadyRequest(name=MODEL), timeout=5).ready
    with pytest.raises(grpc.RpcError) as info:
        stub.ModelReady(oip_pb.ModelReadyRequest(name=MODEL, version="99"), timeout=5)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND
    request = oip_request(0)
    request.model_name = "no-such-model"
    with pytest.raises(grpc.RpcError) as info:
        stub.ModelInfer(request, timeout=5)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND


# --- tritonclient.grpc, in its own process --------------------------------------------------


def run_triton_grpc_peer(server: ServerProcess, tmp_path: Path, label: int, seed: int) -> Any:
    spec = {"state": state(label).tolist(), "prompt": prompt(label), "seed": seed}
    if server.api_key:
        spec["api_key"] = server.api_key
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(json.dumps(spec))
    peer = Path(__file__).with_name("triton_grpc_peer.py")
    done = subprocess.run(
        [sys.executable, str(peer), server.grpc_target, MODEL, str(spec_path)],
        capture_output=True,
        text=True,
        timeout=60,
        env=server_env(),
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_tritonclient_grpc_health_metadata_infer_stream(
    server: ServerProcess, tmp_path: Path
) -> None:
    out = run_triton_grpc_peer(server, tmp_path, label=1, seed=21)
    assert out["live"] and out["ready"] and out["model_ready"]
    assert "binary_tensor_data" in out["server_metadata"]["extensions"]
    outputs = {o["name"]: o for o in out["model_metadata"]["outputs"]}
    assert outputs["actions"]["shape"] == ["-1", str(HORIZON), str(ACTION_DIM)]
    assert out["model_config"]["config"]["name"] == MODEL
    native = native_http_infer(server, 1, seed=21)
    infer = out["infer"]
    assert infer["id"] == "triton-1" and infer["actions_dtype"] == "float32"
    np.testing.assert_array_equal(np.asarray(infer["actions"], np.float32)[0], native["actions"])
    assert infer["nfe"] == [native["nfe"]] and infer["ood"] == [native["ood"]]
    assert infer["converged"] == [native["converged"]]
    assert infer["ood_score"][0] == pytest.approx(native["ood_score"], rel=1e-6)
    assert out["unknown_model"] == "StatusCode.NOT_FOUND"
    assert out["wrong_datatype"][0] == "StatusCode.INVALID_ARGUMENT"
    assert [s["id"] for s in out["stream"]] == ["s0", "s1", "s2", "s3"]
    for answer in out["stream"]:
        np.testing.assert_allclose(np.asarray(answer["actions"])[0], native["actions"], atol=1e-5)


def test_http_oip_error_bodies_are_strings(server: ServerProcess) -> None:
    with httpx.Client(base_url=server.base_url, timeout=10) as http:
        response = http.post(f"/v2/models/{MODEL}/infer", json={"inputs": []})
    assert response.status_code == 400
    assert set(response.json()) == {"error"} and isinstance(response.json()["error"], str)
