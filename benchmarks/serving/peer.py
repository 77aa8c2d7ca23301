"""Section 2: the same policy behind openpi-server's WebSocket server vs behind ours.

Both are driven by the stock ``openpi_client.WebsocketClientPolicy``: one client (the two
servers taking turns in blocks), then N concurrent clients, rounds alternating between the two.
"""

from __future__ import annotations

from typing import Any

from benchmarks.serving import clients
from benchmarks.serving.common import (
    LoadRound,
    Profile,
    interleaved,
    load,
    merge_rounds,
    summarize,
)
from benchmarks.serving.servers import Started

VARIANTS = ("openpi_server", "geco_serve")


def measure(
    profile: Profile, ours: Started, theirs: Started, obs: dict[str, Any]
) -> dict[str, Any]:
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
    out: dict[str, Any] = {"one_client": {v: summarize(ms[v]) for v in VARIANTS}}
    concurrent: dict[str, dict[str, Any]] = {}
    for n in profile.peer_clients:
        rounds: dict[str, list[LoadRound]] = {v: [] for v in VARIANTS}
        for r in range(profile.rounds):
            order = VARIANTS if r % 2 == 0 else VARIANTS[::-1]
            for v in order:
                rounds[v].append(
                    load(
                        lambda v=v: clients.websocket(ports[v], obs),
                        n,
                        profile.per_client,
                        profile.load_timeout_s,
                    )
                )
        concurrent[str(n)] = {v: merge_rounds(rounds[v]) for v in VARIANTS}
        ours_n, theirs_n = concurrent[str(n)]["geco_serve"], concurrent[str(n)]["openpi_server"]
        concurrent[str(n)]["throughput_ratio"] = round(
            ours_n["throughput_rps"] / max(theirs_n["throughput_rps"], 1e-9), 2
        )
    out["concurrent"] = concurrent
    return out
