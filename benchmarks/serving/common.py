"""What every section shares: run sizes, latency summaries, interleaved timing, a load generator.

Timing on a shared machine drifts, so variants are never measured one after the other in long
runs: ``interleaved`` lets them take turns in short blocks (rotating who goes first) and
``load`` rounds alternate between servers, so a slow minute hits every variant alike.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

#: ``call(seed)`` runs one request and returns when its answer is decoded.
Call = Callable[[int], object]


@dataclass(frozen=True)
class Profile:
    """How much each section measures; ``QUICK`` is the CI smoke test, ``FULL`` ~10 minutes."""

    name: str
    requests: int  # per variant, state model (section 1)
    image_requests: int  # per variant, image model (section 1)
    block: int  # requests per turn when variants take turns
    warmup: int  # per variant, not measured
    single_requests: int  # one client, openpi-server vs ours (section 2)
    peer_clients: tuple[int, ...]  # concurrent clients, openpi-server vs ours (section 2)
    batching_clients: tuple[int, ...]  # concurrent clients, batching modes (section 3)
    per_client: int  # requests per client in one load round
    rounds: int  # load rounds per (clients, variant), alternating variants
    load_timeout_s: float  # a load round stops by itself after this long
    tasks: int  # Meta-World tasks rolled out to record observations (section 4)
    calls_per_episode: int  # planning calls recorded per rollout
    adaptive_repeats: int  # timed passes over the recorded observations per variant
    one_robot_requests: int  # per variant, one robot: floor, ours per transport, openpi (6)
    wire_requests: int  # per (transport, image encoding, link): raw vs encoded images (7)


QUICK = Profile(
    name="quick", requests=12, image_requests=4, block=4, warmup=2, single_requests=12,
    peer_clients=(4,), batching_clients=(1, 4), per_client=3, rounds=1, load_timeout_s=20.0,
    tasks=1, calls_per_episode=3, adaptive_repeats=1, one_robot_requests=12, wire_requests=2,
)  # fmt: skip
FULL = Profile(
    name="full", requests=500, image_requests=100, block=10, warmup=20, single_requests=300,
    peer_clients=(4, 8, 16, 32), batching_clients=(1, 2, 4, 8, 16, 32), per_client=32,
    rounds=3, load_timeout_s=60.0, tasks=10, calls_per_episode=12, adaptive_repeats=3,
    one_robot_requests=500, wire_requests=40,
)  # fmt: skip


@dataclass(frozen=True)
class LatencySummary:
    """Quantiles and mean of latencies in milliseconds (rounded to the µs). An empty sample
    has ``n`` 0 and NaN figures; its JSON is ``{"n": 0}``."""

    n: int
    p50_ms: float
    p90_ms: float
    p99_ms: float
    mean_ms: float

    def to_json(self) -> dict[str, Any]:
        return asdict(self) if self.n else {"n": 0}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> LatencySummary:
        if not d["n"]:
            return summarize(())
        return cls(d["n"], d["p50_ms"], d["p90_ms"], d["p99_ms"], d["mean_ms"])


def summarize(ms: Sequence[float]) -> LatencySummary:
    """p50/p90/p99/mean of latencies in milliseconds."""
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        nan = float("nan")
        return LatencySummary(0, nan, nan, nan, nan)
    return LatencySummary(
        n=int(a.size),
        p50_ms=round(float(np.percentile(a, 50)), 3),
        p90_ms=round(float(np.percentile(a, 90)), 3),
        p99_ms=round(float(np.percentile(a, 99)), 3),
        mean_ms=round(float(a.mean()), 3),
    )


def ratio(a: float, b: float) -> float:
    return round(a / b, 3) if b else float("nan")


#: A CPU clock: cumulative CPU seconds of some process (``process_cpu_clock``).
Clock = Callable[[], float]


def process_cpu_clock(pid: int) -> Clock:
    """CPU seconds process ``pid`` has used, all its threads, at ns resolution: the kernel's
    per-process CPU clock, read from outside (the id ``clock_getcpuclockid`` would give)."""
    clock_id = ((~pid) << 3) | 2  # MAKE_PROCESS_CPUCLOCK(pid, CPUCLOCK_SCHED), Linux
    return lambda: time.clock_gettime(clock_id)


def this_process_cpu() -> float:
    return time.process_time()


def interleaved(
    calls: Mapping[str, Call],
    requests: int,
    block: int,
    warmup: int,
    cpu: Mapping[str, Mapping[str, Clock]] | None = None,
    cpu_ms: dict[str, dict[str, float]] | None = None,
) -> dict[str, list[float]]:
    """Latency (ms) of ``requests`` calls per variant, variants taking turns in blocks.

    Every variant runs seeds 0 … requests−1, so each does the same work (same NFE per seed).
    ``cpu``: per variant, named CPU clocks (its server's, the client's) read around each of its
    blocks; their totals over the variant's blocks, in ms per request, go into ``cpu_ms``.
    """
    names = list(calls)
    for name in names:
        for i in range(warmup):
            calls[name](10**6 + i)
    ms: dict[str, list[float]] = {n: [] for n in names}
    clocks = cpu or {}
    used = {n: dict.fromkeys(clocks.get(n, {}), 0.0) for n in names}
    turn = 0
    while min(len(v) for v in ms.values()) < requests:
        order = names[turn % len(names) :] + names[: turn % len(names)]
        for name in order:
            mine = clocks.get(name, {})
            before = {k: read() for k, read in mine.items()}
            for _ in range(min(block, requests - len(ms[name]))):
                started = time.perf_counter()
                calls[name](len(ms[name]))
                ms[name].append((time.perf_counter() - started) * 1e3)
            for k, read in mine.items():
                used[name][k] += read() - before[k]
        turn += 1
    if cpu_ms is not None:
        for name in names:
            cpu_ms[name] = {k: round(1e3 * s / len(ms[name]), 4) for k, s in used[name].items()}
    return ms


@dataclass(frozen=True)
class PairedDifference:
    """The median of per-seed differences (ms) and its 95 % interval ``(low, high)``."""

    median_ms: float
    ci95_ms: tuple[float, float]

    def to_json(self) -> dict[str, Any]:
        return {"median_ms": self.median_ms, "ci95_ms": list(self.ci95_ms)}


def paired_median(a: Sequence[float], b: Sequence[float]) -> PairedDifference:
    """Median of the per-seed differences ``a[i] − b[i]`` (ms) and its distribution-free 95 %
    interval (order statistics of the differences). Pairing on the seed takes the compute's
    own variation (NFE per seed) out of the comparison, which a difference of p50s keeps."""
    d = np.sort(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))
    n = d.size
    half = 1.96 * np.sqrt(n) / 2
    lo, hi = max(0, int(np.floor(n / 2 - half))), min(n - 1, int(np.ceil(n / 2 + half)))
    return PairedDifference(
        median_ms=round(float(np.median(d)), 3),
        ci95_ms=(round(float(d[lo]), 3), round(float(d[hi]), 3)),
    )


@dataclass(frozen=True)
class LoadRound:
    """One round of :func:`load`: the requests answered in ``seconds``, each one's latency, and
    the clients' errors (a client stops at its first)."""

    requests: int
    seconds: float
    latencies_ms: list[float]
    errors: list[str]


def load(
    make_client: Callable[[], tuple[Call, Callable[[], None]]],
    clients: int,
    per_client: int,
    timeout_s: float,
    seed0: int = 0,
) -> LoadRound:
    """``clients`` threads, each with its own connection, each sending ``per_client`` requests
    lock-step (or until ``timeout_s``); throughput over the whole round and latency quantiles.

    Connections are opened before the clock starts; a barrier releases every client at once.
    """
    made = [make_client() for _ in range(clients)]
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors: list[str] = []
    barrier = threading.Barrier(clients + 1)
    deadline = [0.0]

    def work(c: int) -> None:
        call = made[c][0]
        barrier.wait()
        for i in range(per_client):
            if time.perf_counter() > deadline[0]:
                break
            started = time.perf_counter()
            try:
                call(seed0 + 1000 * c + i)
            except Exception as exc:  # counted, not raised: one failure must not hang the round
                errors.append(f"{type(exc).__name__}: {exc}"[:200])
                break
            latencies[c].append((time.perf_counter() - started) * 1e3)

    threads = [threading.Thread(target=work, args=(c,), daemon=True) for c in range(clients)]
    for t in threads:
        t.start()
    deadline[0] = time.perf_counter() + timeout_s
    started = time.perf_counter()
    barrier.wait()
    for t in threads:
        t.join(timeout_s + 30)
    seconds = time.perf_counter() - started
    for _, close in made:
        close()
    flat = [x for per in latencies for x in per]
    return LoadRound(requests=len(flat), seconds=seconds, latencies_ms=flat, errors=errors)


@dataclass(frozen=True)
class LoadSummary:
    """Rounds of :func:`load` merged: throughput, latency over every request, and the first
    five errors (left out of the JSON when there are none)."""

    throughput_rps: float
    latency: LatencySummary
    errors: list[str]

    def to_json(self) -> dict[str, Any]:
        out = {"throughput_rps": self.throughput_rps, **self.latency.to_json()}
        if self.errors:
            out["errors"] = self.errors
        return out


def merge_rounds(rounds: Sequence[LoadRound]) -> LoadSummary:
    """Throughput = all requests / all seconds of the rounds; quantiles over all latencies."""
    requests = sum(r.requests for r in rounds)
    seconds = sum(r.seconds for r in rounds)
    flat = [x for r in rounds for x in r.latencies_ms]
    errors = [e for r in rounds for e in r.errors]
    return LoadSummary(
        throughput_rps=round(requests / seconds, 1) if seconds else 0.0,
        latency=summarize(flat),
        errors=errors[:5],
    )
