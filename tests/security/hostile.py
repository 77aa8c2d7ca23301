"""Hostile clients for ``test_decode_cost.py``, in a process of their own.

``python hostile.py ATTACK HTTP_PORT GRPC_PORT MODEL THREADS`` builds ATTACK's payload once
(bodies shaped to be expensive to decode, yet within ``--max-request-bytes``), starts THREADS
senders that send it in a loop, prints ``ready`` once the first answer came back, and stops
when its stdin closes (or after ``DEADLINE_S``); then prints one JSON line: the answers'
latencies (ms), their outcomes and the first answer's text. Kept apart from the test process
so the attackers' own CPU and GIL are not the good client's.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from typing import Any

import msgpack

STATE, PROMPT = "observation/state", "prompt"
DEADLINE_S = 60.0
ATTACKS = (
    "http_msgpack",
    "http_json",
    "websocket",
    "websocket_in_band",
    "oip_json",
    "oip_binary",
    "grpc",
    "oip_grpc",
)


def payload(attack: str, model: str, grpc_bytes: int) -> Any:
    numbers = b"[" + b"0," * (1_000_000 - 1) + b"0]"  # 2 MB: a million numbers
    if attack in ("http_msgpack", "websocket"):
        return msgpack.packb({f"k{i:06d}": i for i in range(150_000)})  # 2 MB: 150 000 keys
    if attack == "websocket_in_band":  # under the frame limit, past the map limit
        return msgpack.packb({f"k{i:04d}": i for i in range(1000)})
    if attack == "http_json":
        return b'{"' + STATE.encode() + b'": ' + numbers + b', "prompt": "go to target 0"}'
    if attack == "oip_json":
        return (
            b'{"inputs": [{"name": "' + STATE.encode() + b'", "datatype": "FP32", '
            b'"shape": [1, 2], "data": ' + numbers + b'}, {"name": "prompt", '
            b'"datatype": "BYTES", "shape": [1], "data": ["go to target 0"]}]}'
        )
    if attack == "oip_binary":
        state, prompt = b"\0" * 8, (14).to_bytes(4, "little") + b"go to target 0"
        header = json.dumps({
            "inputs": [
                {"name": STATE, "datatype": "FP32", "shape": [1, 2],
                 "parameters": {"binary_data_size": len(state)}},
                {"name": PROMPT, "datatype": "BYTES", "shape": [1],
                 "parameters": {"binary_data_size": len(prompt)}},
            ],
            "outputs": [{"name": "actions"}] * 200_000,  # 4 MB of header
        }).encode()  # fmt: skip
        return header, header + state + prompt
    if attack == "grpc":  # as many tiny observation entries as the receive limit lets in
        from geco_client.proto.geco.v1 import policy_pb2 as pb

        message = pb.InferRequest(model=model, prompt="go to target 0")
        for i in range((grpc_bytes - 256) // 12):
            message.observation[f"{i:06d}"].dtype = ""
        return message.SerializeToString()
    if attack == "oip_grpc":  # as many empty inputs as the receive limit lets in
        from geco_client.proto.inference import grpc_inference_pb2 as ipb

        message = ipb.ModelInferRequest(model_name=model)
        message.inputs.extend(
            [ipb.ModelInferRequest.InferInputTensor()] * ((grpc_bytes - 256) // 2)
        )
        return message.SerializeToString()
    raise ValueError(attack)


def main() -> None:
    attack, http, grpc_port, model, threads, grpc_bytes = sys.argv[1:7]
    logging.getLogger("websockets").setLevel(logging.CRITICAL)  # closed peers are expected
    body = payload(attack, model, int(grpc_bytes))
    stop = threading.Event()
    ready = threading.Event()
    lock = threading.Lock()
    latencies: list[float] = []
    outcomes: dict[str, int] = {}
    first: list[str] = []

    def record(started: float, outcome: str, text: str = "") -> None:
        with lock:
            latencies.append((time.perf_counter() - started) * 1e3)
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            if not first and text:  # the first refusal that says why (a WebSocket may be
                first.append(text[:300])  # dropped without a close frame: no reason to read)
        if not ready.is_set():
            ready.set()
            print("ready", flush=True)

    def http_sender(path: str, content: bytes, headers: dict[str, str]) -> None:
        import httpx

        base = f"http://127.0.0.1:{http}"
        with httpx.Client(base_url=base, timeout=30, trust_env=False) as client:
            while not stop.is_set():
                started = time.perf_counter()
                try:
                    response = client.post(path, content=content, headers=headers)
                    record(started, str(response.status_code), response.text)
                except httpx.HTTPError as exc:
                    record(started, type(exc).__name__)

    def ws_sender() -> None:
        import websockets.exceptions
        import websockets.sync.client

        url = f"ws://127.0.0.1:{http}/ws/{model}"
        while not stop.is_set():
            with websockets.sync.client.connect(
                url, max_size=None, proxy=None, compression=None
            ) as ws:
                ws.recv(timeout=30)
                while not stop.is_set():
                    started = time.perf_counter()
                    try:
                        ws.send(body)
                        reply = ws.recv(timeout=30)
                    except websockets.exceptions.ConnectionClosed as exc:
                        code = exc.rcvd.code if exc.rcvd is not None else 0
                        record(started, f"close {code}", exc.rcvd.reason if exc.rcvd else "")
                        break
                    record(started, "text" if isinstance(reply, str) else "binary", str(reply))

    def grpc_sender(method: str) -> None:
        import grpc

        options = [("grpc.max_send_message_length", -1)]
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}", options=options) as channel:
            call = channel.unary_unary(
                method, request_serializer=lambda b: b, response_deserializer=lambda b: b
            )
            while not stop.is_set():
                started = time.perf_counter()
                try:
                    call(body, timeout=30)
                    record(started, "OK")
                except grpc.RpcError as exc:
                    record(started, exc.code().name, exc.details() or "")

    infer, oip = f"/v1/models/{model}/infer", f"/v2/models/{model}/infer"
    senders = {
        "http_msgpack": lambda: http_sender(infer, body, {"content-type": "application/msgpack"}),
        "http_json": lambda: http_sender(infer, body, {"content-type": "application/json"}),
        "websocket": ws_sender,
        "websocket_in_band": ws_sender,
        "oip_json": lambda: http_sender(oip, body, {}),
        "oip_binary": lambda: http_sender(
            oip, body[1], {"inference-header-content-length": str(len(body[0]))}
        ),
        "grpc": lambda: grpc_sender("/geco.v1.PolicyService/Infer"),
        "oip_grpc": lambda: grpc_sender("/inference.GRPCInferenceService/ModelInfer"),
    }
    workers = [threading.Thread(target=senders[attack], daemon=True) for _ in range(int(threads))]
    for worker in workers:
        worker.start()
    watcher = threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True)
    watcher.start()
    stop.wait(DEADLINE_S)
    stop.set()
    for worker in workers:
        worker.join(timeout=30)
    print(json.dumps({"latencies": latencies, "outcomes": outcomes, "first": first[:1]}))


if __name__ == "__main__":
    main()
