"""The real ``tritonclient.grpc`` against a running server, in a process of its own.

``tritonclient.grpc`` and our generated ``inference`` code declare the same protobuf symbols
(``inference.ServerLiveRequest`` …) and cannot be imported into one process, so the tests
run this script as a subprocess and read the JSON it prints.

Usage: ``python triton_grpc_peer.py HOST:PORT MODEL SPEC.json`` where SPEC holds ``state``
(a list), ``prompt``, ``seed`` and optionally ``api_key``.
"""

from __future__ import annotations

import json
import queue
import sys
from typing import Any

import numpy as np
import tritonclient.grpc as tg
from tritonclient.utils import InferenceServerException


def _inputs(state: list[float], prompt: str) -> list[tg.InferInput]:
    s = tg.InferInput("observation/state", [1, len(state)], "FP32")
    s.set_data_from_numpy(np.asarray([state], dtype=np.float32))
    p = tg.InferInput("prompt", [1], "BYTES")
    p.set_data_from_numpy(np.asarray([prompt.encode()], dtype=object))
    return [s, p]


def _result(result: tg.InferResult) -> dict[str, Any]:
    return {
        "id": result.get_response().id,
        "actions": result.as_numpy("actions").tolist(),
        "nfe": result.as_numpy("nfe").tolist(),
        "ood_score": result.as_numpy("ood_score").tolist(),
        "ood": result.as_numpy("ood").tolist(),
        "converged": result.as_numpy("converged").tolist(),
        "actions_dtype": str(result.as_numpy("actions").dtype),
    }


def main(target: str, model: str, spec: dict[str, Any]) -> dict[str, Any]:
    headers = {"authorization": f"Api-Key {spec['api_key']}"} if spec.get("api_key") else None
    client = tg.InferenceServerClient(target)
    out: dict[str, Any] = {
        "live": client.is_server_live(),
        "ready": client.is_server_ready(),
        "model_ready": client.is_model_ready(model),
        "server_metadata": client.get_server_metadata(as_json=True, headers=headers),
        "model_metadata": client.get_model_metadata(model, as_json=True, headers=headers),
        "model_config": client.get_model_config(model, as_json=True, headers=headers),
    }
    inputs = _inputs(spec["state"], spec["prompt"])
    result = client.infer(
        model,
        inputs,
        request_id="triton-1",
        parameters={"seed": spec["seed"]},
        priority=1,
        timeout=10_000_000,
        headers=headers,
        client_timeout=30,
    )
    out["infer"] = _result(result)
    try:
        client.infer("no-such-model", inputs, headers=headers, client_timeout=30)
        out["unknown_model"] = "accepted"
    except InferenceServerException as exc:
        out["unknown_model"] = exc.status()
    bad = tg.InferInput("observation/state", [1, 2], "FP64")
    bad.set_data_from_numpy(np.zeros((1, 2), np.float64))
    try:
        client.infer(model, [bad, inputs[1]], headers=headers, client_timeout=30)
        out["wrong_datatype"] = "accepted"
    except InferenceServerException as exc:
        out["wrong_datatype"] = [exc.status(), exc.message()]

    answers: queue.Queue[Any] = queue.Queue()
    client.start_stream(lambda result, error: answers.put((result, error)), headers=headers)
    for step in range(4):
        client.async_stream_infer(
            model, inputs, request_id=f"s{step}", parameters={"seed": spec["seed"]}
        )
    stream = []
    for _ in range(4):
        result, error = answers.get(timeout=30)
        stream.append({"error": str(error)} if error else _result(result))
    client.stop_stream()
    out["stream"] = stream
    client.close()
    return out


if __name__ == "__main__":
    with open(sys.argv[3]) as f:
        print(json.dumps(main(sys.argv[1], sys.argv[2], json.load(f))))
