#!/usr/bin/env python3
"""What OpenTelemetry tracing costs one robot: p50 latency with tracing off, on at 100 %
sampling, and (``--base``) on a checkout without tracing, side by side in one run.

    .venv/bin/python -m benchmarks.serving.tracing_overhead --base /path/to/base-checkout

Servers of the bundled ``toy-multimodal`` model (``--threads 1``): ``off`` (this checkout, no
``OTEL_*`` variable), ``on`` (this checkout, ``OTEL_TRACES_EXPORTER=otlp``, every call
sampled, exported over OTLP/HTTP to a receiver in this process that counts the spans) and
``base`` (the checkout at ``--base``, e.g. a git worktree of the commit before tracing).
One geco_client robot per transport (HTTP, gRPC, WebSocket) and server, lock-step; the
variants take turns in blocks on the same seeds, so each pair of variants is compared per
seed (median of the differences and its 95 % interval), which takes the compute's own
variation out. Writes ``results/tracing_overhead.json`` and ``.md`` beside this file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import httpx
import numpy as np

import geco_client
from geco_server.launcher import free_ports

ROOT = Path(__file__).resolve().parents[2]

MODEL = "toy-multimodal"
TRANSPORTS = ("http", "grpc", "ws")


class SpanSink:
    """An OTLP/HTTP receiver that answers 200 and counts the bytes and exports it got."""

    def __init__(self) -> None:
        sink = self
        self.exports = 0
        self.bytes = 0

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                sink.bytes += len(self.rfile.read(int(self.headers.get("content-length", "0"))))
                sink.exports += 1
                self.send_response(200)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        (self.port,) = free_ports(1)
        self.server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class Server:
    """``python -m geco_server.main`` of the checkout ``tree`` on free loopback ports."""

    def __init__(self, name: str, tree: Path, env: dict[str, str], log_dir: Path) -> None:
        self.name = name
        self.http_port, self.grpc_port = free_ports(2)
        base = {k: v for k, v in os.environ.items() if not k.startswith(("GECO_", "OTEL_"))}
        paths = [str(tree), str(tree / "server"), str(tree / "client")]
        base["PYTHONPATH"] = os.pathsep.join(paths)
        self.log_path = log_dir / f"{name}.log"
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "geco_server.main", "--model-repository",
                 str(ROOT / "models"), "--host", "127.0.0.1", "--http-port", str(self.http_port),
                 "--grpc-port", str(self.grpc_port), "--threads", "1", "--log-level", "warning",
                 "--log-format", "text"],
                env={**base, **env}, cwd=tree, stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT,
            )  # fmt: skip

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise SystemExit(f"{self.name} exited:\n{self.log_path.read_text()[-3000:]}")
            try:
                url = f"http://127.0.0.1:{self.http_port}/readyz"
                if httpx.get(url, timeout=2, trust_env=False).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)  # the poll interval of a bounded wait
        raise SystemExit(f"{self.name} not ready within {timeout_s} s")

    def url(self, transport: str) -> str:
        if transport == "grpc":
            return f"grpc://127.0.0.1:{self.grpc_port}"
        return f"{transport}://127.0.0.1:{self.http_port}"

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=10)


def observation(seed: int) -> dict[str, Any]:
    angle = 2 * np.pi * (seed % 3) / 3
    state = np.array([np.cos(angle), np.sin(angle)], dtype=np.float32)
    return {"observation/state": state, "prompt": f"go to target {seed % 3}", "seed": seed}


def interleaved(
    calls: dict[str, Callable[[int], object]], requests: int, block: int, warmup: int
) -> dict[str, list[float]]:
    """Latency (ms) of seeds 0 … requests−1 for every variant, variants taking turns in
    blocks, the order rotating each turn."""
    names = list(calls)
    for name in names:
        for i in range(warmup):
            calls[name](10**6 + i)
    ms: dict[str, list[float]] = {n: [] for n in names}
    turn = 0
    while min(len(v) for v in ms.values()) < requests:
        for name in names[turn % len(names) :] + names[: turn % len(names)]:
            for _ in range(min(block, requests - len(ms[name]))):
                started = time.perf_counter()
                calls[name](len(ms[name]))
                ms[name].append((time.perf_counter() - started) * 1e3)
        turn += 1
    return ms


@dataclass(frozen=True)
class Paired:
    """Median of per-seed differences (ms) and its 95 % interval ``[lo, hi]``."""

    median_ms: float
    ci95_ms: list[float]


@dataclass(frozen=True)
class TransportRow:
    """One transport: each server's p50 (ms, keyed by variant), on − off and, with ``--base``,
    off − base, paired per seed. The JSON row holds the p50s under the variants' names."""

    p50_ms: dict[str, float]
    on_minus_off: Paired
    off_minus_base: Paired | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {**self.p50_ms, "on_minus_off": asdict(self.on_minus_off)}
        if self.off_minus_base is not None:
            out["off_minus_base"] = asdict(self.off_minus_base)
        return out


@dataclass(frozen=True)
class TracingResults:
    """What ``tracing_overhead.json`` holds (``to_json``)."""

    command: str
    requests: int
    rows: dict[str, TransportRow]
    otlp_exports: int
    otlp_bytes: int

    def to_json(self) -> dict[str, Any]:
        return {
            "command": self.command,
            "requests": self.requests,
            "rows": {t: r.to_json() for t, r in self.rows.items()},
            "otlp_exports": self.otlp_exports,
            "otlp_bytes": self.otlp_bytes,
        }


def paired(a: list[float], b: list[float]) -> Paired:
    """Median of the per-seed differences a − b (ms) and its distribution-free 95 % interval."""
    d = np.sort(np.asarray(a) - np.asarray(b))
    n = d.size
    half = 1.96 * np.sqrt(n) / 2
    lo, hi = max(0, int(np.floor(n / 2 - half))), min(n - 1, int(np.ceil(n / 2 + half)))
    return Paired(median_ms=round(float(np.median(d)), 4),
                  ci95_ms=[round(float(d[lo]), 4), round(float(d[hi]), 4)])  # fmt: skip


def _infer_with(policy: Any) -> Callable[[int], object]:
    """``call(seed)``: one request of ``policy`` (a ``geco_client`` policy)."""
    return lambda seed: policy.infer(observation(seed))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", type=Path, help="a checkout without tracing (today's code)")
    parser.add_argument("--requests", type=int, default=400, help="per variant")
    parser.add_argument("--block", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--output", type=Path, default=Path(__file__).resolve().parent / "results")
    args = parser.parse_args(argv)
    command = "python -m benchmarks.serving.tracing_overhead " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    sink = SpanSink()
    on_env = {
        "OTEL_TRACES_EXPORTER": "otlp",
        "OTEL_EXPORTER_OTLP_PROTOCOL": "http/protobuf",
        "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT": f"http://127.0.0.1:{sink.port}/v1/traces",
        "OTEL_TRACES_SAMPLER": "always_on",
        "OTEL_SERVICE_NAME": "geco-serve-bench",
    }
    variants = {"off": (ROOT, {}), "on": (ROOT, on_env)}
    if args.base is not None:
        variants = {"base": (args.base.resolve(), {}), **variants}
    with tempfile.TemporaryDirectory(prefix="geco-tracing-bench-") as tmp:
        servers = {n: Server(n, tree, env, Path(tmp)) for n, (tree, env) in variants.items()}
        policies = []
        try:
            for server in servers.values():
                server.wait_ready()
            calls: dict[str, Callable[[int], object]] = {}
            for transport in TRANSPORTS:
                for name, server in servers.items():
                    policy = geco_client.connect(server.url(transport), model=MODEL, timeout=30)
                    policies.append(policy)
                    calls[f"{transport}@{name}"] = _infer_with(policy)
            ms = interleaved(calls, args.requests, args.block, args.warmup)
        finally:
            for policy in policies:
                policy.close()
            for server in servers.values():
                server.stop()  # the "on" server exports what it still holds
    sink.close()

    rows: dict[str, TransportRow] = {}
    lines = [
        f"`{command}` — one geco_client robot per transport and server, {args.requests} "
        "requests each on the same seeds, variants taking turns; the machine was shared "
        "(other work on its 2 cores), so read the paired columns",
        "",
        "| transport | " + " | ".join(f"p50 {n} ms" for n in servers)
        + (" | off − base, paired ms (95 % CI)" if "base" in servers else "")
        + " | on − off, paired ms (95 % CI) |",
        "|---|" + "---:|" * (len(servers) + (2 if "base" in servers else 1)),
    ]  # fmt: skip
    for transport in TRANSPORTS:
        p50 = {n: round(float(np.percentile(ms[f"{transport}@{n}"], 50)), 3) for n in servers}
        row = TransportRow(
            p50_ms=p50,
            on_minus_off=paired(ms[f"{transport}@on"], ms[f"{transport}@off"]),
            off_minus_base=(
                paired(ms[f"{transport}@off"], ms[f"{transport}@base"])
                if "base" in servers
                else None
            ),
        )
        cells = [f"{p50[n]:.3f}" for n in servers]
        if row.off_minus_base is not None:
            cells.append(_cell(row.off_minus_base))
        cells.append(_cell(row.on_minus_off))
        rows[transport] = row
        lines.append(f"| {transport} | " + " | ".join(cells) + " |")
    out = TracingResults(
        command=command,
        requests=args.requests,
        rows=rows,
        otlp_exports=sink.exports,
        otlp_bytes=sink.bytes,
    )
    lines += ["", f"The `on` server exported {sink.bytes} bytes of spans in {sink.exports} "
              "OTLP/HTTP requests."]  # fmt: skip
    text = "\n".join(lines)
    print(text)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "tracing_overhead.md").write_text(text + "\n")
    (args.output / "tracing_overhead.json").write_text(json.dumps(out.to_json(), indent=2) + "\n")
    return 0


def _cell(p: Paired) -> str:
    lo, hi = p.ci95_ms
    return f"{p.median_ms:+.3f} ({lo:+.3f} … {hi:+.3f})"


if __name__ == "__main__":
    sys.exit(main())
