"""Section 6: one robot — the in-process floor, ours per transport and openpi-server, in one run.

The deployment most users have is one robot and one policy server, so this section puts every
way of asking for one action chunk side by side on the same observation and seeds, taking
turns in blocks (``common.interleaved``): ``policy.infer`` in-process, ours over WebSocket
(stock openpi client), HTTP msgpack (through our own client, what a robot runs, and through
httpx, a generic one) and gRPC unary, and the same policy behind openpi-server (same client).
One client is lock-step, so its throughput is requests / Σ latency.

Part of ``run.py``; on its own (two servers, about a minute):
``python -m benchmarks.serving.one_robot [--requests N] [--out FILE.json]`` prints the table and
its target rows (:func:`one_robot_targets`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.serving import clients
from benchmarks.serving.common import (
    Clock,
    LatencySummary,
    PairedDifference,
    Profile,
    interleaved,
    paired_median,
    process_cpu_clock,
    ratio,
    summarize,
    this_process_cpu,
)
from benchmarks.serving.servers import Started
from geco.policy import GeCOPolicy

#: The variants, in the order they take turns; ``in_process`` is the floor.
VARIANTS = (
    "in_process",
    "websocket",
    "openpi_server",
    "http_geco_client",
    "grpc_unary",
    "http_msgpack",
)


#: The transports measured on a server of another checkout too (``--tree``).
TREE_VARIANTS = ("websocket", "http_geco_client", "grpc_unary")


@dataclass(frozen=True)
class PathRow:
    """One way of asking for a chunk: latency, lock-step throughput, CPU ms per request by
    clock (``server``, ``client``); every path but the floor also its difference from the floor
    (p50, paired per seed, CPU), a ``--tree`` path its paired difference from this checkout's.
    Absent: ``None``, left out of the JSON."""

    latency: LatencySummary
    throughput_rps: float
    cpu_ms: dict[str, float]
    added_p50_ms: float | None = None
    added_paired: PairedDifference | None = None
    added_cpu_ms: float | None = None
    vs_this_checkout: PairedDifference | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            **self.latency.to_json(),
            "throughput_rps": self.throughput_rps,
            "cpu_ms": self.cpu_ms,
        }
        if self.added_p50_ms is not None:
            out["added_p50_ms"] = self.added_p50_ms
        if self.added_paired is not None:
            out["added_paired"] = self.added_paired.to_json()
        if self.added_cpu_ms is not None:
            out["added_cpu_ms"] = self.added_cpu_ms
        if self.vs_this_checkout is not None:
            out["vs_this_checkout"] = self.vs_this_checkout.to_json()
        return out


@dataclass(frozen=True)
class VersusOpenpi:
    """Ours over WebSocket against openpi-server: ratios (ours / theirs) and the paired
    per-seed difference (ours − theirs)."""

    throughput_ratio: float
    p50_ratio: float
    p99_ratio: float
    paired: PairedDifference

    def to_json(self) -> dict[str, Any]:
        return {
            "throughput_ratio": self.throughput_ratio,
            "p50_ratio": self.p50_ratio,
            "p99_ratio": self.p99_ratio,
            "paired": self.paired.to_json(),
        }


@dataclass(frozen=True)
class OneRobotSection:
    """Section 6: a row per path (``VARIANTS``, then ``TRANSPORT@TREE``; in the JSON each is
    a key beside ``model``) and ours against openpi-server."""

    model: str
    requests: int
    paths: dict[str, PathRow]
    websocket_vs_openpi: VersusOpenpi

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"model": self.model, "requests": self.requests}
        out |= {name: row.to_json() for name, row in self.paths.items()}
        out["websocket_vs_openpi"] = self.websocket_vs_openpi.to_json()
        return out


def measure(
    profile: Profile,
    ours: Started,
    theirs: Started,
    model: str,
    policy: GeCOPolicy,
    obs: dict[str, Any],
    trees: dict[str, Started] | None = None,
) -> OneRobotSection:
    """The section; ``trees``: servers of other checkouts, whose transports take turns too
    (``websocket@NAME`` …), so a change is measured against its base in one run."""
    made = {
        "in_process": clients.in_process(policy, obs),
        "websocket": clients.websocket(ours.http_port, obs),
        "openpi_server": clients.websocket(theirs.http_port, obs),
        "http_msgpack": clients.http_msgpack(ours.http_port, model, obs),
        "http_geco_client": clients.http_geco_client(ours.http_port, model, obs),
        "grpc_unary": clients.grpc_unary(ours.grpc_port, model, obs),
    }
    names = list(VARIANTS)
    server_of = {n: ours for n in VARIANTS[1:]} | {"openpi_server": theirs}
    for tree, server in (trees or {}).items():
        made[f"websocket@{tree}"] = clients.websocket(server.http_port, obs)
        made[f"http_geco_client@{tree}"] = clients.http_geco_client(server.http_port, model, obs)
        made[f"grpc_unary@{tree}"] = clients.grpc_unary(server.grpc_port, model, obs)
        names += [f"{t}@{tree}" for t in TREE_VARIANTS]
        server_of |= {f"{t}@{tree}": server for t in TREE_VARIANTS}
    # CPU used per request: the server's process (all its threads) and this one (the client;
    # for the floor, the compute too), each read around the variant's own blocks only.
    cpu: dict[str, dict[str, Clock]] = {"in_process": {"client": this_process_cpu}}
    for name, server in server_of.items():
        cpu[name] = {"server": process_cpu_clock(server.pid), "client": this_process_cpu}
    cpu_ms: dict[str, dict[str, float]] = {}
    try:
        calls = {k: made[k][0] for k in names}
        ms = interleaved(
            calls, profile.one_robot_requests, profile.block, profile.warmup, cpu, cpu_ms
        )
    finally:
        for _, close in made.values():
            close()
    rows = {
        name: PathRow(
            latency=summarize(ms[name]),
            throughput_rps=round(1e3 * len(ms[name]) / sum(ms[name]), 1),
            cpu_ms=cpu_ms[name],
        )
        for name in names
    }
    floor, peer = rows["in_process"], rows["openpi_server"]
    for name in names[1:]:
        row = rows[name]
        rows[name] = dataclasses.replace(
            row,
            added_p50_ms=round(row.latency.p50_ms - floor.latency.p50_ms, 3),
            added_paired=paired_median(ms[name], ms["in_process"]),
            added_cpu_ms=round(sum(row.cpu_ms.values()) - floor.cpu_ms["client"], 3),
        )
    for tree in trees or {}:
        for t in TREE_VARIANTS:
            key = f"{t}@{tree}"
            rows[key] = dataclasses.replace(
                rows[key], vs_this_checkout=paired_median(ms[key], ms[t])
            )
    ws = rows["websocket"]
    versus = VersusOpenpi(
        throughput_ratio=ratio(ws.throughput_rps, peer.throughput_rps),
        p50_ratio=ratio(ws.latency.p50_ms, peer.latency.p50_ms),
        p99_ratio=ratio(ws.latency.p99_ms, peer.latency.p99_ms),
        paired=paired_median(ms["websocket"], ms["openpi_server"]),
    )
    return OneRobotSection(
        model=model, requests=profile.one_robot_requests, paths=rows, websocket_vs_openpi=versus
    )


# --- the section's targets and markdown (RESULTS.md, section 6) ------------------------

# One robot: ours over WebSocket vs openpi-server, added p50 per transport.
TARGET_ONE_ROBOT_THROUGHPUT = 1.0  # our req/s / openpi-server's, WebSocket, stock client
#: The added-p50 targets. HTTP's is measured through our own client (the robot's);
#: the httpx row beside it shows what a generic client adds on its side.
TARGET_ONE_ROBOT_ADDED_MS = {"websocket": 0.3, "grpc_unary": 0.5, "http_geco_client": 1.0}


def one_robot_targets(section: OneRobotSection) -> list[tuple[str, bool, str]]:
    """The one-robot rows: throughput and p99 against openpi-server, added p50s."""
    paths = section.paths
    ws, peer, floor = paths["websocket"], paths["openpi_server"], paths["in_process"]
    speed = section.websocket_vs_openpi.throughput_ratio
    out = [
        (
            f"1 robot, WebSocket throughput ≥ {TARGET_ONE_ROBOT_THROUGHPUT} × openpi-server",
            speed >= TARGET_ONE_ROBOT_THROUGHPUT,
            f"{speed}× ({ws.throughput_rps} vs {peer.throughput_rps} req/s)",
        ),
        (
            "1 robot, WebSocket p99 ≤ openpi-server's",
            ws.latency.p99_ms <= peer.latency.p99_ms,
            f"{ws.latency.p99_ms} vs {peer.latency.p99_ms} ms",
        ),
    ]
    for t, limit in TARGET_ONE_ROBOT_ADDED_MS.items():
        row = paths[t]
        a = row.added_p50_ms
        out.append(
            (
                f"1 robot, {t} added p50 ≤ {limit} ms over in-process",
                a is not None and a <= limit,
                f"+{a} ms ({row.latency.p50_ms} vs {floor.latency.p50_ms} ms)",
            )
        )
    return out


ONE_ROBOT_LABELS = {
    **clients.LABELS,
    "openpi_server": "openpi-server 0.1.0 (same policy, same client)",
}


def one_robot_section(section: OneRobotSection) -> list[str]:
    """Section 6's table and its note, as markdown lines."""
    lines = [
        "",
        f"## 6. One robot: the floor, every transport and openpi-server (`{section.model}`)",
        "",
        "| path | req/s | p50 ms | p99 ms | added p50 ms | added, paired per seed [95 %] ms "
        "| CPU ms / request: server + client | added CPU ms |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    names = ("in_process", "websocket", "openpi_server", "http_geco_client", "http_msgpack",
             "grpc_unary")  # fmt: skip
    for name in (n for n in names if n in section.paths):
        row = section.paths[name]
        added = "" if row.added_p50_ms is None else row.added_p50_ms
        cpu = row.cpu_ms
        used = f"{cpu.get('server', 0):.3f} + {cpu['client']:.3f}" if cpu else ""
        added_cpu = "" if row.added_cpu_ms is None else row.added_cpu_ms
        lines.append(
            f"| {ONE_ROBOT_LABELS[name]} | {row.throughput_rps} | {row.latency.p50_ms} | "
            f"{row.latency.p99_ms} | {added} | {paired_cell(row.added_paired)} | {used} | "
            f"{added_cpu} |"
        )
    vs = section.websocket_vs_openpi
    lines += [
        "",
        f"{section.requests} requests per path, one lock-step client each, taking turns in "
        f"blocks on the same seeds (req/s = requests / Σ latency). Paired: the median of the "
        f"per-seed differences from the floor, so the compute's own variation cancels. CPU: the "
        f"server's process (every thread) and the benchmark's (the client; the floor's compute), "
        f"over each path's own blocks. Ours over WebSocket vs openpi-server: throughput "
        f"{vs.throughput_ratio}×, p50 {vs.p50_ratio}×, p99 {vs.p99_ratio}×, paired per seed "
        f"{paired_cell(vs.paired)} ms.",
    ]
    return lines


def paired_cell(p: PairedDifference | None) -> str:
    """``median [low, high]`` in signed ms; empty where there is no paired figure."""
    if p is None:
        return ""
    lo, hi = p.ci95_ms
    return f"{p.median_ms:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def main() -> None:
    import torch

    from benchmarks.serving.common import FULL
    from benchmarks.serving.models import observation, served_policy, state_repository
    from benchmarks.serving.servers import Launcher
    from geco_server.runtime.allocator import keep_large_buffers

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=FULL.one_robot_requests)
    parser.add_argument("--out", help="also write the section's figures here (JSON)")
    parser.add_argument(
        "--tree", action="append", default=[], metavar="NAME=PATH",
        help="also a server of the checkout at PATH (e.g. a git worktree of the base commit), "
        "its WebSocket, HTTP and gRPC taking turns with ours",
    )  # fmt: skip
    args = parser.parse_args()
    trees = dict(_tree(t) for t in args.tree)
    torch.set_num_threads(1)  # as the servers run (--threads 1)
    keep_large_buffers()
    profile = dataclasses.replace(FULL, one_robot_requests=args.requests)
    with tempfile.TemporaryDirectory(prefix="geco-bench-one-robot-") as work:
        repo = state_repository(Path(work))
        name, policy = served_policy(repo, "cpu")
        with Launcher(Path(work), 1, "cpu") as launch:
            launch.geco("state-iteration", repo, "iteration")
            launch.openpi("openpi-peer", repo / name)
            for tree, path in trees.items():
                tree_repo = state_repository(Path(work), path)
                launch.geco(f"state-{tree}", tree_repo, "iteration", tree=path)
            ours, theirs, *others = launch.wait()
            section = measure(profile, ours, theirs, name, policy, observation(policy),
                              dict(zip(trees, others, strict=True)))  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(section.to_json(), indent=2) + "\n")
    print("\n".join(one_robot_section(section)))
    if trees:
        print("\n| transport | " + " | ".join(["this checkout", *trees]) + " |")
        print("|---|" + "---:|" * (len(trees) + 1))
        for t in TREE_VARIANTS:
            cells = [section.paths[t]] + [section.paths[f"{t}@{tree}"] for tree in trees]
            figures = " | ".join(f"{c.latency.p50_ms} (+{c.added_p50_ms})" for c in cells)
            print(f"| {t} p50 ms (added) | {figures} |")
            shifts = " | ".join(
                paired_cell(section.paths[f"{t}@{tree}"].vs_this_checkout) for tree in trees
            )
            print(f"| {t}, paired per seed: other − this | | {shifts} |")
    print("\n| target | met | measured |\n|---|---|---|")
    for target, met, figures in one_robot_targets(section):
        print(f"| {target} | {'yes' if met else '**no**'} | {figures} |")


def _tree(text: str) -> tuple[str, Path]:
    name, _, path = text.partition("=")
    if not name or not path or not Path(path, "server", "geco_server").is_dir():
        raise SystemExit(f"--tree takes NAME=PATH of a checkout, got {text!r}")
    return name, Path(path).resolve()


if __name__ == "__main__":
    main()
