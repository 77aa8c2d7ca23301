"""The one-request fast path: a reply sent from the worker thread vs from the loop.

Two measurements, each with its variants taking turns in one run:

- **One robot, one server.** A server of this checkout in which some sessions are not offered
  the worker's send and answer from the event loop, as without the fast path: on WebSocket the
  sessions on ``/ws/{model}`` (``/`` keeps it), on HTTP the requests whose ``Authorization``
  is ``Api-Key loop-path`` (both HTTP clients send a key; the server checks none). One client
  per (transport, path) takes turns in blocks on the same seeds — the stock openpi client,
  and ``geco_client`` over HTTP msgpack — so both paths share the process, the worker and the
  minute; latencies are paired per seed, and the server's CPU is counted per request.
  (Comparing two server processes, as ``one_robot.py --tree`` does, also measures how each
  process happened to be placed: its unchanged transports differ by ±0.2 ms from run to run.)
- **Many robots** (``--robots N``, with ``--base PATH`` a checkout without the fast path):
  N concurrent stock clients, rounds rotating between the same server's two session kinds
  (with and without the fast path, one process), the base's server and openpi-server; the
  fast path must not cost throughput or p99.

``python -m benchmarks.serving.fast_path [--requests N] [--robots 16 --base /tmp/base]``
"""

from __future__ import annotations

import argparse
import contextlib
import runpy
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the server (``SERVE``) imports no more than it runs
    from benchmarks.serving.common import LatencySummary, LoadSummary, PairedDifference

#: Argument that makes this file the server (patched as described above) instead of the bench.
SERVE = "--serve-with-loop-path-variants"
TRANSPORTS = ("websocket", "http")


LOOP_KEY = "loop-path"  # the HTTP requests answered from the loop carry this API key


@dataclass(frozen=True)
class PathFigures:
    """One (transport, reply path): latency and CPU ms per request by clock."""

    latency: LatencySummary
    cpu_ms: dict[str, float]


@dataclass(frozen=True)
class OneRobot:
    """One robot: by ``TRANSPORT/worker`` and ``TRANSPORT/loop``, and per transport the
    paired per-seed difference worker − loop."""

    paths: dict[str, PathFigures]
    worker_minus_loop: dict[str, PairedDifference]


@dataclass(frozen=True)
class ManyRobots:
    """Many robots: each server's merged rounds, and the median of per-round throughput
    ratios by ``"A / B"``."""

    servers: dict[str, LoadSummary]
    per_round_ratio: dict[str, float]


def serve(argv: list[str]) -> None:
    """geco_server.main with the loop's reply for ``/ws/{model}`` and ``Api-Key loop-path``."""
    from geco_server.http import protocol as http_protocol
    from geco_server.http.thread_writes import HTTP_WORKER_SEND
    from geco_server.websocket import protocol

    connect = protocol.LockstepWebSocketProtocol.handle_connect

    def handle_connect(self: protocol.LockstepWebSocketProtocol, event: Any) -> None:
        connect(self, event)
        scope = getattr(self, "scope", None)
        if scope is not None and scope["path"] != "/":
            scope["extensions"].pop(protocol.WORKER_SEND, None)

    headers_complete = http_protocol.WorkerReplyProtocol.on_headers_complete

    def on_headers_complete(self: http_protocol.WorkerReplyProtocol) -> None:
        headers_complete(self)
        if (b"authorization", f"Api-Key {LOOP_KEY}".encode()) in self.headers:
            self.scope.get("extensions", {}).pop(HTTP_WORKER_SEND, None)

    protocol.LockstepWebSocketProtocol.handle_connect = handle_connect  # type: ignore[method-assign]
    http_protocol.WorkerReplyProtocol.on_headers_complete = on_headers_complete  # type: ignore[method-assign]
    sys.argv = ["geco-server", *argv]
    runpy.run_module("geco_server.main", run_name="__main__", alter_sys=True)


@contextlib.contextmanager
def patched_server(repo: Path, work: Path) -> Iterator[tuple[int, int]]:
    """This file's server (see ``serve``) on free loopback ports: (its pid, its HTTP port)."""
    from benchmarks.serving.common import ROOT
    from geco_server.launcher import free_ports, launch, source_env

    http_port, grpc_port = free_ports(2)
    cmd = [
        sys.executable, "-m", "benchmarks.serving.fast_path", SERVE,
        "--model-repository", str(repo),
        "--host", "127.0.0.1", "--http-port", str(http_port), "--grpc-port", str(grpc_port),
        "--threads", "1", "--log-level", "warning", "--log-format", "text",
    ]  # fmt: skip
    log = work / "fast-path-server.log"
    child = launch(cmd, log, http_port=http_port, grpc_port=grpc_port, env=source_env(ROOT))
    try:
        child.wait_ready()
        yield child.pid, http_port
    finally:
        child.stop()


def one_robot(requests: int, work: Path) -> OneRobot:
    from benchmarks.serving import clients
    from benchmarks.serving.common import (
        FULL,
        interleaved,
        paired_median,
        process_cpu_clock,
        summarize,
    )
    from benchmarks.serving.common import this_process_cpu as client_cpu
    from benchmarks.serving.models import observation, served_policy, state_repository

    repo = state_repository(work)
    name, policy = served_policy(repo, "cpu")
    obs = observation(policy)
    with patched_server(repo, work) as (pid, http_port):
        made = {
            "websocket/worker": clients.websocket(http_port, obs),  # "/": the worker's send
            "websocket/loop": clients.websocket(http_port, obs, model=name),  # "/ws/{model}"
            "http/worker": clients.http_geco_client(http_port, name, obs, "worker-path"),
            "http/loop": clients.http_geco_client(http_port, name, obs, LOOP_KEY),
        }
        server_cpu = process_cpu_clock(pid)
        cpu = {k: {"server": server_cpu, "client": client_cpu} for k in made}
        cpu_ms: dict[str, dict[str, float]] = {}
        try:
            ms = interleaved(
                {k: c[0] for k, c in made.items()}, requests, FULL.block, FULL.warmup, cpu, cpu_ms
            )
        finally:
            for _, close in made.values():
                close()
    return OneRobot(
        paths={k: PathFigures(summarize(ms[k]), cpu_ms[k]) for k in made},
        worker_minus_loop={
            t: paired_median(ms[f"{t}/worker"], ms[f"{t}/loop"]) for t in TRANSPORTS
        },
    )


def many_robots(robots: int, base: Path, work: Path, rounds: int) -> ManyRobots:
    """``robots`` concurrent stock clients, rounds rotating between: this file's server with
    the fast path and without it (its two session kinds, one process), a base checkout's
    server, and openpi-server."""
    import numpy as np

    from benchmarks.serving import clients
    from benchmarks.serving.common import FULL, LoadRound, load, merge_rounds
    from benchmarks.serving.models import observation, served_policy, state_repository
    from benchmarks.serving.servers import Launcher

    repo = state_repository(work)
    name, policy = served_policy(repo, "cpu")
    obs = observation(policy)
    with patched_server(repo, work) as (_, port), Launcher(work, 1, "cpu") as launch:
        launch.geco("state-base", repo, "iteration", tree=base)
        launch.openpi("openpi-peer", repo / name)
        theirs_base, peer = launch.wait()
        make = {
            "ours, fast path": lambda: clients.websocket(port, obs),
            "ours, loop path": lambda: clients.websocket(port, obs, model=name),
            "base": lambda: clients.websocket(theirs_base.http_port, obs),
            "openpi": lambda: clients.websocket(peer.http_port, obs),
        }
        names = list(make)
        done: dict[str, list[LoadRound]] = {v: [] for v in names}
        for r in range(rounds):
            for v in names[r % len(names) :] + names[: r % len(names)]:
                done[v].append(load(make[v], robots, FULL.per_client, FULL.load_timeout_s))
    # Round by round, taken side by side: the machine's drift between rounds cancels.
    rate = {v: np.array([d.requests / d.seconds for d in done[v]]) for v in names}
    per_round_ratio = {
        f"{a} / {b}": round(float(np.median(rate[a] / rate[b])), 3)
        for a, b in (("ours, fast path", "ours, loop path"), ("ours, fast path", "base"),
                     ("ours, loop path", "base"), ("ours, fast path", "openpi"))
    }  # fmt: skip
    return ManyRobots({v: merge_rounds(done[v]) for v in names}, per_round_ratio)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == SERVE:
        serve(sys.argv[2:])
        return
    import torch

    from geco_server.runtime.allocator import keep_large_buffers

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=1000, help="per path, one robot")
    parser.add_argument("--robots", type=int, default=0, help="also N concurrent robots")
    parser.add_argument("--base", type=Path, help="a checkout without the fast path (--robots)")
    parser.add_argument("--rounds", type=int, default=6, help="load rounds per server (--robots)")
    args = parser.parse_args()
    if args.robots and not (args.base and (args.base / "server" / "geco_server").is_dir()):
        raise SystemExit("--robots needs --base PATH, a checkout to compare with")
    torch.set_num_threads(1)
    keep_large_buffers()
    with tempfile.TemporaryDirectory(prefix="geco-bench-fast-path-") as work:
        one = one_robot(args.requests, Path(work))
        print("| one robot, one server | p50 ms | p99 ms | server CPU ms/req | client CPU ms/req |")
        print("|---|---:|---:|---:|---:|")
        for t in TRANSPORTS:
            for path in ("worker", "loop"):
                s = one.paths[f"{t}/{path}"]
                print(f"| {t}, reply from the {path} | {s.latency.p50_ms} | "
                      f"{s.latency.p99_ms} | {s.cpu_ms['server']:.3f} | "
                      f"{s.cpu_ms['client']:.3f} |")  # fmt: skip
        print()
        for t in TRANSPORTS:
            d = one.worker_minus_loop[t]
            print(f"{t}: worker − loop, paired per seed: {d.median_ms:+.3f} ms, 95 % "
                  f"[{d.ci95_ms[0]:+.3f}, {d.ci95_ms[1]:+.3f}]")  # fmt: skip
        if args.robots:
            many = many_robots(args.robots, args.base.resolve(), Path(work), args.rounds)
            print(f"\n| {args.robots} robots | req/s | p50 ms | p99 ms |\n|---|---:|---:|---:|")
            for v, m in many.servers.items():
                print(f"| {v} | {m.throughput_rps} | {m.latency.p50_ms} | {m.latency.p99_ms} |")
            print("\nthroughput, the median of per-round ratios:")
            for pair, r in many.per_round_ratio.items():
                print(f"- {pair}: {r}×")


if __name__ == "__main__":
    main()
