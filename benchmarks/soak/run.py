"""Soak and overload: many clients on every transport against the real server, bounded in time.

    python -m benchmarks.soak.run                 # 32 clients x 120 s, then a 128-client burst
    python -m benchmarks.soak.run --quick         # CI: 32 clients x 12 s, a 6 s burst

Starts ``python -m geco_server.main`` on free loopback ports, then three phases:

1. **soak**: ``--clients`` closed-loop clients, round-robin over WebSocket, native HTTP,
   native gRPC, OIP REST and OIP gRPC, for ``--duration`` seconds. Every request must be
   answered with its own id, or refused with backpressure; none lost, none 5xx.
2. **overload**: ``--burst-clients`` clients (well above what ``--max-queue-size`` holds) for
   ``--burst-duration`` seconds: the server must shed (503 / RESOURCE_EXHAUSTED) fast.
3. **recovery**: a few clients for a few seconds right after: every request answered.

Reports per phase requests sent / answered / refused / lost / wrong-id / 5xx, p50/p99
latency of answered and of refused requests, the peak ``geco_queue_depth`` seen on
``/metrics``, and the server's RSS (``/proc/<pid>/status`` VmRSS) at the start and end of the
soak. Writes ``soak.json`` and ``soak.md`` to ``--out``; exits 1 if a check fails.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import re
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from benchmarks.soak.transports import CLIENTS, TRANSPORTS, Target, describe
from geco_server.launcher import Child, LaunchError, free_ports, launch, server_command, source_env

ROOT = Path(__file__).resolve().parents[2]
OUTCOMES = ("ok", "refused", "lost", "wrong_id", "error_5xx", "invalid")


# --- the server ---------------------------------------------------------------------------


def start_server(args: argparse.Namespace, log_path: Path) -> Child:
    """The server on ``--model-repository``, on free loopback ports, ready."""
    http_port, grpc_port = free_ports(2)
    flags = [
        "--max-queue-size", str(args.max_queue_size), "--threads", "1",
        "--log-format", "text", "--log-level", "warning",
    ]  # fmt: skip
    if args.max_batch_size is not None:
        flags += ["--max-batch-size", str(args.max_batch_size)]
    command = server_command(args.model_repository, http_port, grpc_port, flags)
    env = source_env(ROOT)
    child = launch(command, log_path, http_port=http_port, grpc_port=grpc_port, env=env, cwd=ROOT)
    try:
        child.wait_ready(120)
    except LaunchError as exc:
        child.stop()
        raise SystemExit(f"server {exc.why}; see {log_path}") from None
    return child


def rss_mib(pid: int) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", text).group(1)) / 1024  # type: ignore[union-attr]


def queue_depth(client: httpx.Client) -> float:
    text = client.get("/metrics").text
    values = [float(v) for v in re.findall(r"^geco_queue_depth\{[^}]*\} (\S+)$", text, re.M)]
    return sum(values)


# --- a phase ------------------------------------------------------------------------------


@dataclass(frozen=True)
class PhaseResult:
    """One phase's counts per outcome (``OUTCOMES``), latency quantiles (ms; ``None`` with no
    sample), per-transport counts, and the peak queue depth sampled while it ran."""

    phase: str
    clients: int
    duration_s: float
    sent: int
    ok: int
    refused: int
    lost: int
    wrong_id: int
    error_5xx: int
    invalid: int
    stuck_clients: int
    throughput_rps: float
    ok_p50_ms: float | None
    ok_p99_ms: float | None
    refused_p50_ms: float | None
    refused_p99_ms: float | None
    by_transport: dict[str, dict[str, int]]
    refused_p99_ms_by_transport: dict[str, float | None]
    queue_depth_max: float | None = None


@dataclass(frozen=True)
class Rss:
    """The server's RSS (MiB) over the soak: at its start and end, the peak sample, the samples."""

    start: float
    end: float
    peak: float
    growth: float
    samples: list[float]


@dataclass(frozen=True)
class SoakReport:
    """What ``soak.json`` holds (``to_json``); ``failed``: the checks that did not pass."""

    mode: str
    model: str
    max_queue_size: int
    phases: dict[str, PhaseResult]
    rss_mib: Rss
    server_exit_code: int | None
    failed: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class Phase:
    """``clients`` threads, round-robin over the transports, sending until ``duration_s``."""

    def __init__(self, name: str, target: Target, clients: int, duration_s: float) -> None:
        self.name, self.target, self.clients, self.duration_s = name, target, clients, duration_s
        self.counts: Counter[str] = Counter()
        self.by_transport: dict[str, Counter[str]] = {t: Counter() for t in TRANSPORTS}
        self.latency: dict[str, list[float]] = {"ok": [], "refused": []}
        self.refused_by_transport: dict[str, list[float]] = {t: [] for t in TRANSPORTS}
        self.lock = threading.Lock()
        self.ids = itertools.count(1)

    def _client(self, index: int, stop_at: float) -> None:
        transport = TRANSPORTS[index % len(TRANSPORTS)]
        client = CLIENTS[transport](self.target)
        try:
            while time.monotonic() < stop_at:
                request_id = index * 10_000_000 + next(self.ids)
                started = time.perf_counter()
                outcome = client.send(request_id)
                elapsed = time.perf_counter() - started
                with self.lock:
                    self.counts[outcome] += 1
                    self.by_transport[transport][outcome] += 1
                    if outcome in self.latency:
                        self.latency[outcome].append(elapsed)
                    if outcome == "refused":
                        self.refused_by_transport[transport].append(elapsed)
                if outcome == "refused":
                    time.sleep(0.005)  # a polite client backs off a little
        finally:
            client.close()

    def run(self) -> PhaseResult:
        stop_at = time.monotonic() + self.duration_s
        threads = [
            threading.Thread(target=self._client, args=(i, stop_at), daemon=True)
            for i in range(self.clients)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(self.duration_s + 2 * self.target.timeout_s + 10)
        stuck = sum(t.is_alive() for t in threads)
        return self.summary(stuck)

    def summary(self, stuck: int) -> PhaseResult:
        sent = sum(self.counts.values())

        def pct(values: list[float], q: float) -> float | None:
            return round(float(np.percentile(values, q)) * 1e3, 2) if values else None

        return PhaseResult(
            phase=self.name,
            clients=self.clients,
            duration_s=self.duration_s,
            sent=sent,
            ok=self.counts["ok"],
            refused=self.counts["refused"],
            lost=self.counts["lost"],
            wrong_id=self.counts["wrong_id"],
            error_5xx=self.counts["error_5xx"],
            invalid=self.counts["invalid"],
            stuck_clients=stuck,
            throughput_rps=round(self.counts["ok"] / self.duration_s, 1),
            ok_p50_ms=pct(self.latency["ok"], 50),
            ok_p99_ms=pct(self.latency["ok"], 99),
            refused_p50_ms=pct(self.latency["refused"], 50),
            refused_p99_ms=pct(self.latency["refused"], 99),
            by_transport={t: dict(c) for t, c in self.by_transport.items()},
            refused_p99_ms_by_transport={
                t: pct(v, 99) for t, v in self.refused_by_transport.items() if v
            },
        )


def sample_while(
    phase: Phase, http_port: int, pid: int
) -> tuple[PhaseResult, dict[str, list[float]]]:
    """Run ``phase`` while sampling queue depth and RSS every 0.5 s."""
    samples: dict[str, list[float]] = {"queue_depth": [], "rss_mib": []}
    done = threading.Event()

    def sample() -> None:
        base = f"http://127.0.0.1:{http_port}"
        with httpx.Client(base_url=base, timeout=5, trust_env=False) as c:
            while not done.wait(0.5):
                with contextlib.suppress(httpx.HTTPError):
                    samples["queue_depth"].append(queue_depth(c))
                samples["rss_mib"].append(round(rss_mib(pid), 1))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    result = phase.run()
    done.set()
    sampler.join(10)
    return replace(result, queue_depth_max=max(samples["queue_depth"], default=None)), samples


# --- checks and report --------------------------------------------------------------------


def checks(report: SoakReport, args: argparse.Namespace) -> list[str]:
    soak, burst, recovery = (report.phases[k] for k in ("soak", "overload", "recovery"))
    failed = []
    for phase in (soak, burst, recovery):
        for bad, count in (
            ("lost", phase.lost), ("wrong_id", phase.wrong_id), ("error_5xx", phase.error_5xx),
            ("invalid", phase.invalid), ("stuck_clients", phase.stuck_clients),
        ):  # fmt: skip
            if count:
                failed.append(f"{phase.phase}: {count} {bad}")
    if soak.ok == 0:
        failed.append("soak: nothing answered")
    if burst.refused == 0:
        failed.append("overload: the server never shed load")
    if burst.refused_p99_ms is not None and burst.refused_p99_ms > 1000:
        failed.append(f"overload: refusals are slow (p99 {burst.refused_p99_ms} ms)")
    if recovery.ok != recovery.sent:
        failed.append(f"recovery: {recovery.sent - recovery.ok} requests not answered")
    growth = report.rss_mib.growth
    if growth > args.max_rss_growth_mib:
        failed.append(f"soak: RSS grew {growth} MiB (> {args.max_rss_growth_mib})")
    return failed


def markdown(report: SoakReport) -> str:
    cols = ["phase", "clients", "duration_s", "sent", *OUTCOMES, "throughput_rps",
            "ok_p50_ms", "ok_p99_ms", "refused_p99_ms", "queue_depth_max"]  # fmt: skip
    rows = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for phase in report.phases.values():
        row = asdict(phase)
        rows.append("| " + " | ".join(str(row[c]) for c in cols) + " |")
    rss = report.rss_mib
    return "\n".join([
        f"# Soak and overload ({report.mode}, model `{report.model}`)", "",
        f"Server: `--max-queue-size {report.max_queue_size}`, one torch thread; clients "
        f"round-robin over {', '.join(TRANSPORTS)}.", "", *rows, "",
        f"RSS during the soak: start {rss.start} MiB, end {rss.end} MiB, "
        f"peak {rss.peak} MiB (growth {rss.growth} MiB).", "",
        "Checks: " + ("all passed" if not report.failed else "; ".join(report.failed)), "",
    ])  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model-repository", default=str(ROOT / "models"))
    parser.add_argument("--model", default=None, help="model to drive (default: the server's)")
    parser.add_argument("--quick", action="store_true", help="CI mode: 12 s soak, 6 s burst")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--duration", type=float, default=120.0)
    parser.add_argument("--burst-clients", type=int, default=128)
    parser.add_argument("--burst-duration", type=float, default=20.0)
    parser.add_argument("--recovery-duration", type=float, default=5.0)
    parser.add_argument("--max-queue-size", type=int, default=48)
    parser.add_argument(
        "--max-batch-size", type=int, default=None, help="the server's (default: its own)"
    )
    parser.add_argument("--max-rss-growth-mib", type=float, default=64.0)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "soak" / "results")
    args = parser.parse_args(argv)
    if args.quick:
        args.duration, args.burst_duration, args.recovery_duration = 12.0, 6.0, 3.0
        args.burst_clients = min(args.burst_clients, 96)
    args.out.mkdir(parents=True, exist_ok=True)
    server = start_server(args, args.out / "server.log")
    process, http_port, grpc_port = server.process, server.http_port, server.grpc_port
    try:
        target = describe("127.0.0.1", http_port, grpc_port, args.model)
        Phase("warm-up", target, len(TRANSPORTS), 2.0).run()  # connections, allocator pools
        rss_start = rss_mib(process.pid)
        soak, samples = sample_while(
            Phase("soak", target, args.clients, args.duration), http_port, process.pid
        )
        rss_end = rss_mib(process.pid)
        burst, _ = sample_while(
            Phase("overload", target, args.burst_clients, args.burst_duration),
            http_port, process.pid,
        )  # fmt: skip
        recovery, _ = sample_while(
            Phase("recovery", target, len(TRANSPORTS), args.recovery_duration),
            http_port, process.pid,
        )  # fmt: skip
    finally:
        exit_code = server.stop(60)
    report = SoakReport(
        mode="quick" if args.quick else "full",
        model=target.model,
        max_queue_size=args.max_queue_size,
        phases={"soak": soak, "overload": burst, "recovery": recovery},
        rss_mib=Rss(
            start=round(rss_start, 1),
            end=round(rss_end, 1),
            peak=max(samples["rss_mib"], default=rss_end),
            growth=round(rss_end - rss_start, 1),
            samples=samples["rss_mib"],
        ),
        server_exit_code=exit_code,
    )
    failed = checks(report, args)
    if exit_code != 0:
        failed.append(f"server exited {exit_code} after SIGTERM")
    report = replace(report, failed=failed)
    (args.out / "soak.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    (args.out / "soak.md").write_text(markdown(report))
    print(markdown(report))
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
