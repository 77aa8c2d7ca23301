"""Section 2: the same policy behind openpi-server's WebSocket server vs behind ours.

Both are driven by the stock ``openpi_client.WebsocketClientPolicy``: one client (the two
servers taking turns in blocks), then N concurrent clients, rounds alternating between the two.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from benchmarks.serving import clients
from benchmarks.serving.common import (
    LatencySummary,
    LoadRound,
    LoadSummary,
    Profile,
    interleaved,
    load,
    merge_rounds,
    summarize,
)
from benchmarks.serving.servers import Started

VARIANTS = ("openpi_server", "geco_serve")


@dataclass(frozen=True)
class Concurrent:
    """N concurrent clients: each server's merged rounds (``VARIANTS``; in the JSON each is a
    key beside the ratio) and our throughput over openpi-server's."""

    servers: dict[str, LoadSummary]
    throughput_ratio: float

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {v: s.to_json() for v, s in self.servers.items()}
        return out | {"throughput_ratio": self.throughput_ratio}


@dataclass(frozen=True)
class PeerSection:
    """Section 2: one client per server (``VARIANTS``), then by number of concurrent clients."""

    one_client: dict[str, LatencySummary]
    concurrent: dict[int, Concurrent]

    def to_json(self) -> dict[str, Any]:
        return {
            "one_client": {v: s.to_json() for v, s in self.one_client.items()},
            "concurrent": {str(n): c.to_json() for n, c in self.concurrent.items()},
        }


def measure(profile: Profile, ours: Started, theirs: Started, obs: dict[str, Any]) -> PeerSection:
    ports = {"openpi_server": theirs.http_port, "geco_serve": ours.http_port}
    single = {v: clients.websocket(ports[v], obs) for v in VARIANTS}
    try:
        ms = interleaved(
            {v: c[0] for v, c in single.items()},
            profile.single_requests,
            profile.block,
            profile.warmup,
        )
    finally:
        for _, close in single.values():
            close()
    concurrent: dict[int, Concurrent] = {}
    for n in profile.peer_clients:
        rounds: dict[str, list[LoadRound]] = {v: [] for v in VARIANTS}
        for r in range(profile.rounds):
            order = VARIANTS if r % 2 == 0 else VARIANTS[::-1]
            for v in order:
                rounds[v].append(
                    load(
                        functools.partial(clients.websocket, ports[v], obs),
                        n,
                        profile.per_client,
                        profile.load_timeout_s,
                    )
                )
        merged = {v: merge_rounds(rounds[v]) for v in VARIANTS}
        ours_n, theirs_n = merged["geco_serve"], merged["openpi_server"]
        concurrent[n] = Concurrent(
            servers=merged,
            throughput_ratio=round(ours_n.throughput_rps / max(theirs_n.throughput_rps, 1e-9), 2),
        )
    return PeerSection(one_client={v: summarize(ms[v]) for v in VARIANTS}, concurrent=concurrent)
