"""Section 1: one client per transport against the policy called in-process.

Per model, the in-process ``policy.infer`` (the floor: Σ NFE field passes + one encoding +
normalisation) and every transport take turns in blocks on the same observation and seeds; the
added time and the ratio to in-process are reported per transport.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from benchmarks.serving import clients
from benchmarks.serving.common import LatencySummary, Profile, interleaved, ratio, summarize
from benchmarks.serving.servers import Started
from geco.policy import GeCOPolicy


@dataclass(frozen=True)
class TransportRow:
    """One transport's latency and how it compares with the in-process floor (p50, p99)."""

    latency: LatencySummary
    ratio_p50: float
    ratio_p99: float
    added_p50_ms: float

    def to_json(self) -> dict[str, Any]:
        return {
            **self.latency.to_json(),
            "ratio_p50": self.ratio_p50,
            "ratio_p99": self.ratio_p99,
            "added_p50_ms": self.added_p50_ms,
        }


@dataclass(frozen=True)
class OverheadSection:
    """Section 1 for one model: the floor and one row per transport (``clients.TRANSPORTS``
    order; in the JSON each is a key beside ``in_process``)."""

    model: str
    requests: int
    in_process: LatencySummary
    transports: dict[str, TransportRow]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": self.model,
            "requests": self.requests,
            "in_process": self.in_process.to_json(),
        }
        return out | {name: row.to_json() for name, row in self.transports.items()}


def measure(
    profile: Profile,
    server: Started,
    model: str,
    policy: GeCOPolicy,
    obs: dict[str, Any],
    requests: int,
) -> OverheadSection:
    made = {"in_process": clients.in_process(policy, obs)}
    for name in clients.TRANSPORTS:
        made[name] = clients.transport(name, server.http_port, server.grpc_port, model, obs)
    try:
        calls = {k: c[0] for k, c in made.items()}
        ms = interleaved(calls, requests, profile.block, profile.warmup)
    finally:
        for _, close in made.values():
            close()
    floor = summarize(ms["in_process"])
    rows = {}
    for name in clients.TRANSPORTS:
        s = summarize(ms[name])
        rows[name] = TransportRow(
            latency=s,
            ratio_p50=ratio(s.p50_ms, floor.p50_ms),
            ratio_p99=ratio(s.p99_ms, floor.p99_ms),
            added_p50_ms=round(s.p50_ms - floor.p50_ms, 3),
        )
    return OverheadSection(model=model, requests=requests, in_process=floor, transports=rows)
