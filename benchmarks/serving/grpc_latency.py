"""One client, one observation: latency of unary gRPC, streaming gRPC and WebSocket, side by side.

Starts the real server (``python -m geco_server.main``) on free loopback ports, then measures
from one client, on the same observation with seeds 0, 1, …: ``geco.v1.PolicyService/Infer``
(one persistent channel), ``StreamInfer`` (one stream, lock-step: send, wait, send), the Open
Inference Protocol's ``ModelInfer`` (our stub, raw tensors) and the stock openpi WebSocket
client. The transports take turns in blocks of ``--block`` requests, so a drift of the machine
(a shared 2-core box) hits them alike; the in-process ``policy.infer``, taking its turns too,
is the floor. Server and floor use ``--threads`` torch threads (1: the client needs the other
core). The server's own time (``server_timing.infer_ms``) is recorded beside each transport,
so the transport's share shows.

Writes ``results/grpc_latency.json`` and ``results/grpc_latency.md`` and prints the table.
Usage: ``python benchmarks/serving/grpc_latency.py [--model-repository models] [--requests 300]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import queue
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from geco.policy import InferenceRequest
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc as oip_grpc
from geco_server.repository import load_repository, neutral_observation

ROOT = Path(__file__).resolve().parents[2]
TRANSPORTS = ("in_process", "grpc_unary", "grpc_stream", "oip_grpc", "websocket")
LABELS = {
    "in_process": "in-process policy.infer (floor)",
    "grpc_unary": "gRPC unary (PolicyService/Infer)",
    "grpc_stream": "gRPC stream (PolicyService/StreamInfer, lock-step)",
    "oip_grpc": "gRPC Open Inference Protocol (ModelInfer)",
    "websocket": "WebSocket (stock openpi client)",
}


def _free_ports(n: int) -> list[int]:
    with contextlib.ExitStack() as stack:
        ports = []
        for _ in range(n):
            s = stack.enter_context(socket.socket())
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        return ports


@contextlib.contextmanager
def _server(repository: str, threads: int) -> Iterator[tuple[int, int]]:
    http_port, grpc_port = _free_ports(2)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "server"), str(ROOT / "client")])
    cmd = [
        sys.executable, "-m", "geco_server.main", "--model-repository", repository,
        "--host", "127.0.0.1", "--http-port", str(http_port), "--grpc-port", str(grpc_port),
        "--log-level", "warning", "--threads", str(threads),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                url = f"http://127.0.0.1:{http_port}/readyz"
                if httpx.get(url, timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("server did not become ready")
            time.sleep(0.1)
        yield http_port, grpc_port
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()


def _tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=array.tobytes())


class _Clients:
    """One client per transport; ``call[t](seed) -> server infer_ms``."""

    def __init__(
        self, policy: Any, model: str, obs: dict[str, Any], http_port: int, grpc_port: int
    ) -> None:
        self.policy = policy
        arrays = {k: np.asarray(v) for k, v in obs.items() if not isinstance(v, str)}
        prompts = [v for v in obs.values() if isinstance(v, str)]
        self.model, self.obs = model, obs
        self.channel = grpc.insecure_channel(f"127.0.0.1:{grpc_port}")
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.oip = oip_grpc.GRPCInferenceServiceStub(self.channel)
        self.base = pb.InferRequest(
            model=model, observation={k: _tensor(a) for k, a in arrays.items()}
        )
        if prompts:
            self.base.prompt = prompts[0]
        self.oip_base = oip_pb.ModelInferRequest(model_name=model)
        for key, value in obs.items():
            if isinstance(value, str):
                raw = len(value.encode()).to_bytes(4, "little") + value.encode()
                self.oip_base.inputs.add(name=key, datatype="BYTES", shape=[1])
            else:
                a = np.asarray(value)
                dtype = {"float32": "FP32", "uint8": "UINT8"}[a.dtype.name]
                raw = np.ascontiguousarray(a).tobytes()
                self.oip_base.inputs.add(name=key, datatype=dtype, shape=[1, *a.shape])
            self.oip_base.raw_input_contents.append(raw)
        self.requests: queue.Queue[pb.InferRequest | None] = queue.Queue()
        self.stream = self.stub.StreamInfer(iter(self.requests.get, None))
        self.ws = WebsocketClientPolicy(host="127.0.0.1", port=http_port)
        self.call: dict[str, Callable[[int], float]] = {
            "in_process": self._in_process,
            "grpc_unary": self._unary,
            "grpc_stream": self._streamed,
            "oip_grpc": self._oip,
            "websocket": self._websocket,
        }

    def _in_process(self, seed: int) -> float:
        started = time.perf_counter()
        self.policy.infer([InferenceRequest(self.obs, seed=seed)])
        return (time.perf_counter() - started) * 1e3

    def _request(self, seed: int) -> pb.InferRequest:
        request = pb.InferRequest()
        request.CopyFrom(self.base)
        request.parameters.seed = seed
        return request

    def _unary(self, seed: int) -> float:
        return self.stub.Infer(self._request(seed), timeout=30).timing.server_infer_ms

    def _streamed(self, seed: int) -> float:
        self.requests.put(self._request(seed))
        answer = next(self.stream)
        return answer.response.timing.server_infer_ms

    def _oip(self, seed: int) -> float:
        request = oip_pb.ModelInferRequest()
        request.CopyFrom(self.oip_base)
        request.parameters["seed"].int64_param = seed
        answer = self.oip.ModelInfer(request, timeout=30)
        return answer.parameters["server_infer_ms"].double_param

    def _websocket(self, seed: int) -> float:
        return float(self.ws.infer({**self.obs, "seed": seed})["server_timing"]["infer_ms"])

    def close(self) -> None:
        self.requests.put(None)
        self.ws._ws.close()
        self.channel.close()


def _summary(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 3),
        "p90_ms": round(float(np.percentile(a, 90)), 3),
        "p99_ms": round(float(np.percentile(a, 99)), 3),
        "mean_ms": round(float(a.mean()), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model-repository", default=str(ROOT / "models"))
    parser.add_argument("--model", default="toy-multimodal")
    parser.add_argument("--requests", type=int, default=300, help="per transport")
    parser.add_argument("--block", type=int, default=10, help="requests per turn")
    parser.add_argument("--warmup", type=int, default=20, help="per transport, not measured")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, server and floor")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/serving/results"))
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    repo = load_repository(args.model_repository)
    policy = repo.policies[args.model]
    obs = neutral_observation(policy.cfg)

    client_ms: dict[str, list[float]] = {t: [] for t in TRANSPORTS}
    server_ms: dict[str, list[float]] = {t: [] for t in TRANSPORTS}
    with _server(args.model_repository, args.threads) as (http_port, grpc_port):
        clients = _Clients(policy, args.model, obs, http_port, grpc_port)
        try:
            for transport in TRANSPORTS:
                for i in range(args.warmup):
                    clients.call[transport](10**6 + i)
            turn = 0
            while min(len(v) for v in client_ms.values()) < args.requests:
                order = TRANSPORTS[turn % len(TRANSPORTS) :] + TRANSPORTS[: turn % len(TRANSPORTS)]
                for transport in order:
                    for _ in range(min(args.block, args.requests - len(client_ms[transport]))):
                        started = time.perf_counter()
                        # every transport runs seeds 0 … requests-1: the same work
                        server = clients.call[transport](len(client_ms[transport]))
                        client_ms[transport].append((time.perf_counter() - started) * 1e3)
                        server_ms[transport].append(server)
                turn += 1
        finally:
            clients.close()

    results: dict[str, Any] = {
        "model": args.model,
        "requests_per_transport": args.requests,
        "block": args.block,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "torch_threads": args.threads,
    }
    for transport in TRANSPORTS:
        if transport == "in_process":
            results[transport] = _summary(client_ms[transport])
            continue
        results[transport] = {
            **_summary(client_ms[transport]),
            "server_p50_ms": round(float(np.percentile(server_ms[transport], 50)), 3),
        }
    rows = [
        "| transport (one client, same observation) | p50 ms | p90 ms | p99 ms | server p50 ms |",
        "|---|---:|---:|---:|---:|",
    ]
    for transport in TRANSPORTS:
        r = results[transport]
        rows.append(
            f"| {LABELS[transport]} | {r['p50_ms']} | {r['p90_ms']} | {r['p99_ms']} | "
            f"{r.get('server_p50_ms', '')} |"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "grpc_latency.json").write_text(json.dumps(results, indent=2) + "\n")
    note = (
        f"\n{args.requests} requests per transport on `{args.model}`, taking turns in blocks "
        f"of {args.block}; server p50 is the server's own `server_timing.infer_ms`.\n"
    )
    (out / "grpc_latency.md").write_text("\n".join(rows) + "\n" + note)
    print(json.dumps(results, indent=2))
    print("\n".join(rows))


if __name__ == "__main__":
    main()
