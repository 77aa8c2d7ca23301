"""One WebSocket client vs the policy in-process, and 16 clients with batching on vs off.

Starts the real server (``python -m geco_server.main``) on a free loopback port for each
batching mode, drives it with the stock openpi client, and writes JSON and a markdown table.
Usage: ``python benchmarks/serving/ws_latency.py [--model-repository models] [--requests 300]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from geco.policy import GeCOPolicy, InferenceRequest
from geco_server.repository import load_repository, neutral_observation

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(repository: str, batching: str, threads: int) -> tuple[subprocess.Popen[bytes], int]:
    port = _free_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "server"), str(ROOT / "client")])
    cmd = [
        sys.executable,
        "-m",
        "geco_server.main",
        "--model-repository",
        repository,
        "--http-port",
        str(port),
        "--grpc-port",
        str(_free_port()),
        "--batching",
        batching,
        "--threads",
        str(threads),
        "--log-level",
        "warning",
    ]
    proc = subprocess.Popen(cmd, env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc, port
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server did not become ready")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)


def _percentiles(ms: list[float]) -> dict[str, float]:
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
    }


def _client_loop(port: int, obs: dict, n: int, out: list[float], seed0: int) -> None:
    client = WebsocketClientPolicy(host="127.0.0.1", port=port)
    for i in range(n):
        start = time.perf_counter()
        client.infer({**obs, "seed": seed0 + i})
        out.append((time.perf_counter() - start) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model-repository", default=str(ROOT / "models"))
    parser.add_argument("--requests", type=int, default=300)
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--out", default=str(ROOT / "benchmarks/serving/results"))
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads, in-process and in the server"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repo = load_repository(args.model_repository)
    name = repo.default
    policy: GeCOPolicy = repo.policies[name]
    obs = neutral_observation(policy.cfg)

    in_process = []
    for i in range(args.requests):
        start = time.perf_counter()
        policy.infer([InferenceRequest(obs, seed=i)])
        in_process.append((time.perf_counter() - start) * 1e3)

    results: dict[str, object] = {
        "model": name,
        "requests": args.requests,
        "in_process": _percentiles(in_process),
    }
    for batching in ("iteration", "none"):
        proc, port = _start(args.model_repository, batching, args.threads)
        try:
            if batching == "iteration":
                single: list[float] = []
                _client_loop(port, obs, args.requests, single, 0)
                results["websocket_one_client"] = _percentiles(single)
            per_client = max(1, args.requests // args.clients) * 2
            latencies: list[float] = []
            threads = [
                threading.Thread(
                    target=_client_loop, args=(port, obs, per_client, latencies, 1000 * c)
                )
                for c in range(args.clients)
            ]
            start = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            seconds = time.perf_counter() - start
            results[f"clients_{args.clients}_{batching}"] = {
                "throughput_rps": round(len(latencies) / seconds, 1),
                **_percentiles(latencies),
            }
        finally:
            _stop(proc)
    one, local = results["websocket_one_client"], results["in_process"]
    results["ratio_p50"] = round(one["p50_ms"] / local["p50_ms"], 2)  # type: ignore[index]
    results["ratio_p99"] = round(one["p99_ms"] / local["p99_ms"], 2)  # type: ignore[index]
    on = results[f"clients_{args.clients}_iteration"]
    off = results[f"clients_{args.clients}_none"]
    results["batching_speedup"] = round(on["throughput_rps"] / off["throughput_rps"], 2)  # type: ignore[index]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ws_latency.json").write_text(json.dumps(results, indent=2) + "\n")
    rows = [
        "| measurement | p50 ms | p99 ms | throughput req/s |",
        "|---|---:|---:|---:|",
        f"| in-process policy.infer | {local['p50_ms']} | {local['p99_ms']} | |",  # type: ignore[index]
        f"| WebSocket, 1 client | {one['p50_ms']} | {one['p99_ms']} | |",  # type: ignore[index]
        f"| WebSocket, {args.clients} clients, iteration batching | {on['p50_ms']} | {on['p99_ms']} | {on['throughput_rps']} |",  # type: ignore[index]  # noqa: E501
        f"| WebSocket, {args.clients} clients, batching off | {off['p50_ms']} | {off['p99_ms']} | {off['throughput_rps']} |",  # type: ignore[index]  # noqa: E501
    ]
    (out / "ws_latency.md").write_text("\n".join(rows) + "\n")
    print(json.dumps(results, indent=2))
    print("\n".join(rows))


if __name__ == "__main__":
    main()
