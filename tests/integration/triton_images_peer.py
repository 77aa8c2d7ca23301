"""``tritonclient.grpc`` sending a camera model's images as raw UINT8 and as encoded BYTES, in
a process of its own (its protobuf symbols clash with our generated ``inference`` code).

Usage: ``python triton_images_peer.py HOST:PORT MODEL SPEC.json``; SPEC holds ``state``,
``prompt``, ``seed`` and ``images``: per encoding (``raw``, ``png``, ``jpeg``) a map of key →
the raw frame as nested lists, or the encoded bytes as base64. Prints one JSON line: per
encoding the actions, and ``bad``: the error a truncated image gets.
"""

from __future__ import annotations

import base64
import json
import sys
from typing import Any

import numpy as np
import tritonclient.grpc as tg
from tritonclient.utils import InferenceServerException


def _inputs(spec: dict[str, Any], images: dict[str, Any]) -> list[tg.InferInput]:
    state = tg.InferInput("observation/state", [1, len(spec["state"])], "FP32")
    state.set_data_from_numpy(np.asarray([spec["state"]], dtype=np.float32))
    prompt = tg.InferInput("prompt", [1], "BYTES")
    prompt.set_data_from_numpy(np.asarray([spec["prompt"].encode()], dtype=object))
    inputs = [state, prompt]
    for key, value in images.items():
        if isinstance(value, str):  # encoded: one BYTES element
            tensor = tg.InferInput(key, [1], "BYTES")
            tensor.set_data_from_numpy(np.asarray([base64.b64decode(value)], dtype=object))
        else:
            array = np.asarray([value], dtype=np.uint8)
            tensor = tg.InferInput(key, list(array.shape), "UINT8")
            tensor.set_data_from_numpy(array)
        inputs.append(tensor)
    return inputs


def main(target: str, model: str, spec: dict[str, Any]) -> dict[str, Any]:
    client = tg.InferenceServerClient(target)
    out: dict[str, Any] = {}
    for encoding, images in spec["images"].items():
        result = client.infer(model, _inputs(spec, images), parameters={"seed": spec["seed"]})
        out[encoding] = result.as_numpy("actions")[0].tolist()
    cut = {
        k: base64.b64encode(base64.b64decode(v)[:40]).decode()
        for k, v in spec["images"]["png"].items()
    }
    try:
        client.infer(model, _inputs(spec, cut))
    except InferenceServerException as exc:
        out["bad"] = {"status": exc.status(), "message": exc.message()}
    return out


if __name__ == "__main__":
    target, model, spec_path = sys.argv[1:4]
    with open(spec_path) as f:
        print(json.dumps(main(target, model, json.load(f))))
